"""The scenario's map in PyBullet: a ground plane, walls, boxes and cylinders; the collision groups."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pybullet as p

from csmc.scenario import MapSpec
from csmc.worldmap import StartBlockedError

OBSTACLE_HEIGHT = 0.5  # m, above the LiDAR plane (0.2 m) and the robots
# A cylinder is a circumscribed prism: its faces touch the true circle at their midpoints and never cut inside it,
# and its corners lie r (1 / cos(pi / n) - 1) beyond it: 0.2 % of the radius at the fewest sides, more sides for
# a cylinder over 0.47 m in radius, so that the corners stay within PRISM_TOLERANCE of the circle
CYLINDER_SIDES = 48
MAX_CYLINDER_SIDES = 4096
PRISM_TOLERANCE = 1e-3  # m
OBSTACLE_RGBA = (0.55, 0.57, 0.62, 1.0)  # in the window: grey against the checkered ground

# Collision filter groups. Rollers touch only the ground; robot bodies (the footprint bumper and
# the LiDAR housing) touch each other and obstacles; hubs carry no shape. Bullet's ray tests
# belong to group 1 (DefaultFilter), so RAY in a mask makes a body visible to the LiDAR.
RAY, GROUND, ROLLER, BODY, OBSTACLE = 1, 2, 4, 8, 16
MASKS = {GROUND: ROLLER | RAY, ROLLER: GROUND, BODY: BODY | OBSTACLE | RAY, OBSTACLE: BODY | RAY}
LIDAR_SEES = GROUND | BODY | OBSTACLE


class StartPoseError(StartBlockedError):
    """Collision shapes that overlap after placement, which the footprint discs did not show."""


@dataclass(frozen=True)
class Obstacle:
    """One obstacle of the map: its PyBullet body and the scenario key it came from."""

    body: int
    key: str


def prism(polygon: Sequence[tuple[float, float]], height: float) -> tuple[list[list[float]], list[int]]:
    """Vertices and outward-wound triangles of a closed prism over a convex CCW polygon, z from -h/2 to h/2."""
    n, h = len(polygon), height / 2
    verts = [[x, y, -h] for x, y in polygon] + [[x, y, h] for x, y in polygon]
    tris = []
    for i in range(n):
        k = (i + 1) % n
        tris += [i, k, n + k, i, n + k, n + i]  # side
    for i in range(1, n - 1):
        tris += [0, i + 1, i, n, n + i, n + i + 1]  # bottom (facing down), top (facing up)
    return verts, tris


def _static(
    cid: int, polygon: Sequence[tuple[float, float]], x: float, y: float, yaw: float, visual: dict[str, object]
) -> int:
    """A fixed obstacle as a static triangle mesh: rays test its BVH, twice as fast as a convex box.

    `visual` is its createVisualShape arguments (a box or a cylinder): a mesh made only for collision
    has none, and the window would not show it.
    """
    verts, tris = prism(polygon, OBSTACLE_HEIGHT)
    shape = p.createCollisionShape(
        p.GEOM_MESH, vertices=verts, indices=tris, flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid
    )
    body = p.createMultiBody(
        baseMass=0,
        baseCollisionShapeIndex=shape,
        baseVisualShapeIndex=p.createVisualShape(rgbaColor=OBSTACLE_RGBA, physicsClientId=cid, **visual),
        basePosition=(x, y, OBSTACLE_HEIGHT / 2),
        baseOrientation=p.getQuaternionFromEuler((0, 0, yaw)),
        physicsClientId=cid,
    )
    p.setCollisionFilterGroupMask(body, -1, OBSTACLE, MASKS[OBSTACLE], physicsClientId=cid)
    return body


def _static_box(cid: int, hx: float, hy: float, x: float, y: float, yaw: float) -> int:
    """A wall or a box: a rectangle of half-extents hx, hy, drawn as a box of the same size."""
    rectangle = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    visual = {"shapeType": p.GEOM_BOX, "halfExtents": (hx, hy, OBSTACLE_HEIGHT / 2)}
    return _static(cid, rectangle, x, y, yaw, visual)


def _corners(sides: int) -> float:
    """How many radii from the centre a circumscribed prism of this many sides has its corners."""
    return 1.0 / math.cos(math.pi / sides)


def cylinder_sides(radius: float, key: str) -> int:
    """The prism's sides for a cylinder: CYLINDER_SIDES, or the fewest with corners within PRISM_TOLERANCE."""
    widest = 2.0 * math.asin(math.sqrt(PRISM_TOLERANCE / (2.0 * (radius + PRISM_TOLERANCE))))  # cos = r / (r + tol)
    needed = math.ceil(math.pi / widest)
    if needed > MAX_CYLINDER_SIDES:
        biggest = PRISM_TOLERANCE / (_corners(MAX_CYLINDER_SIDES) - 1.0)
        raise ValueError(
            f"{key}: radius {radius:g} m: expected at most {math.floor(biggest)} m under pybullet, which builds a"
            f" cylinder as a prism of at most {MAX_CYLINDER_SIDES} sides within {PRISM_TOLERANCE * 1e3:g} mm of the"
            " circle; model a larger curve as walls"
        )
    return max(CYLINDER_SIDES, needed)


def mesh_overshoot(spec: MapSpec | None) -> float:
    """How far (m) the built obstacles reach beyond the map's exact shapes: the corners of the cylinders' prisms."""
    cylinders = enumerate(spec.cylinders) if spec is not None else ()
    return max(
        (c.radius * (_corners(cylinder_sides(c.radius, f"map.cylinders[{i}]")) - 1.0) for i, c in cylinders),
        default=0.0,
    )


def build(cid: int, spec: MapSpec | None) -> tuple[int, list[Obstacle]]:
    """Create the ground plane and the map's obstacles; returns the plane's body and the obstacles."""
    plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
    p.setCollisionFilterGroupMask(plane, -1, GROUND, MASKS[GROUND], physicsClientId=cid)
    p.changeDynamics(plane, -1, lateralFriction=1.0, physicsClientId=cid)  # the rollers set the pair's value
    obstacles: list[Obstacle] = []
    if spec is None:
        return plane, obstacles
    for i, w in enumerate(spec.walls):
        (x0, y0), (x1, y1) = w.start, w.to
        hx, hy = math.hypot(x1 - x0, y1 - y0) / 2, w.thickness / 2
        body = _static_box(cid, hx, hy, (x0 + x1) / 2, (y0 + y1) / 2, math.atan2(y1 - y0, x1 - x0))
        obstacles.append(Obstacle(body, f"map.walls[{i}]"))
    for i, b in enumerate(spec.boxes):
        body = _static_box(cid, b.size[0] / 2, b.size[1] / 2, b.center[0], b.center[1], math.radians(b.yaw))
        obstacles.append(Obstacle(body, f"map.boxes[{i}]"))
    for i, c in enumerate(spec.cylinders):
        n = cylinder_sides(c.radius, f"map.cylinders[{i}]")
        r = c.radius * _corners(n)
        poly = [(r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)) for k in range(n)]
        visual = {"shapeType": p.GEOM_CYLINDER, "radius": c.radius, "length": OBSTACLE_HEIGHT}  # the true circle
        obstacles.append(Obstacle(_static(cid, poly, c.center[0], c.center[1], 0.0, visual), f"map.cylinders[{i}]"))
    return plane, obstacles
