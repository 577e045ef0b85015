"""Wheel geometry from the robot's URDF (yourdfpy): one source of truth for the sim and the hardware."""

from __future__ import annotations

import contextlib
import functools
import math
import site
import sys
import sysconfig
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csmc.kinematics import WHEELS, MecanumGeometry
from csmc.termination import import_held
from csmc.types import Pose2D

URDF_NAME = "mecanum.urdf"
LIDAR_LINK = "lidar_link"  # the scan centre's frame
SHARE_DIR = "csmc-formation"  # the distribution's name: <prefix>/share/csmc-formation/urdf/


def urdf_locations() -> tuple[Path, ...]:
    """Where the robot description can be: the source tree's urdf/ (pip install -e .), then the
    copy a wheel installs under <data>/share (pyproject.toml's data-files), for a venv or system
    install (sys.prefix, the install scheme's data path) and a `pip install --user`."""
    roots = dict.fromkeys((sys.prefix, sysconfig.get_path("data"), site.getuserbase()))
    return (
        Path(__file__).resolve().parent.parent / "urdf" / URDF_NAME,
        *(Path(root) / "share" / SHARE_DIR / "urdf" / URDF_NAME for root in roots),
    )


def default_urdf_path() -> Path:
    """The packaged robot: the first of urdf_locations() that exists."""
    paths = urdf_locations()
    for path in paths:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"the robot description urdf/{URDF_NAME} is missing; expected it at {' or '.join(map(str, paths))} "
        "(install from a source checkout or its wheel, or pass urdf_path)"
    )


@dataclass(frozen=True)
class WheelHull:
    """A wheel's roller hull seen from its hub: radius below the axle over one turn of the wheel."""

    angles: np.ndarray
    radius: np.ndarray

    @property
    def effective_radius(self) -> float:
        """Mean contact radius over a turn: what the hub's angle turns into distance rolled."""
        return float(self.radius.mean())

    @property
    def ripple(self) -> float:
        """Peak-to-peak out-of-roundness (m): the base height ripple a rigid ground would show."""
        return float(self.radius.max() - self.radius.min())


def _origin(joint) -> np.ndarray:
    return np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)


CAPSULE_TOL = 1e-6  # m: how far a cap's centre may sit from its cylinder's end (URDFs round to 1e-6 or finer)


def _capsule(link) -> tuple[np.ndarray, np.ndarray, float]:
    """A roller's capsule (segment ends and radius, in the link frame) from its collision elements.

    A roller is written as one cylinder (its segment) and a sphere centred on each of its ends,
    the capsule's exact decomposition; any other set of shapes is some other solid.
    """
    cylinders, spheres = [], []
    for c in link.collisions:
        tf = np.eye(4) if c.origin is None else np.asarray(c.origin, dtype=float)
        g = c.geometry
        if g.cylinder is not None:
            half = g.cylinder.length / 2
            cylinders.append(((tf @ (0, 0, half, 1))[:3], (tf @ (0, 0, -half, 1))[:3], g.cylinder.radius))
        elif g.sphere is not None:
            spheres.append(((tf @ (0, 0, 0, 1))[:3], g.sphere.radius))
        else:
            raise ValueError(f"roller link {link.name!r}: expected cylinder and sphere collisions (a capsule)")
    if len(cylinders) != 1 or len(spheres) != 2:
        raise ValueError(
            f"roller link {link.name!r}: expected a cylinder (the capsule's segment) and a sphere at each end, "
            f"got {len(cylinders)} cylinder(s) and {len(spheres)} sphere(s)"
        )
    (a, b, r), (c0, r0), (c1, r1) = cylinders[0], *spheres
    radii = [r, r0, r1]
    if max(radii) - min(radii) > 1e-9:
        raise ValueError(f"roller link {link.name!r}: expected a capsule of one radius, got radii {radii}")
    off = min(
        max(np.linalg.norm(c0 - a), np.linalg.norm(c1 - b)),
        max(np.linalg.norm(c0 - b), np.linalg.norm(c1 - a)),
    )
    if off > CAPSULE_TOL:
        raise ValueError(
            f"roller link {link.name!r}: expected a sphere centred on each end of the cylinder (a capsule), "
            f"got a sphere {off:.3g} m off its end"
        )
    return a, b, r


CONTACT_ROLLER = {"fl": -1, "fr": 1, "rl": 1, "rr": -1}  # sign of x * y of the ground roller's axis: (1, -1) or (1, 1)


def _check_contact_roller(wheel: str, segments: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """The lowest roller's axis (hub angle 0, base_link's axes) must lie as the IK assumes, or the robot strays."""
    a, b = min(segments, key=lambda ab: ab[0][2] + ab[1][2])
    d = (b - a)[:2] / max(float(np.linalg.norm((b - a)[:2])), 1e-12)
    want = CONTACT_ROLLER[wheel]
    if not d[0] * d[1] * want > 0.25:  # 0.5 at 45 degrees; a plain wheel's roller gives 0
        expected = "(1, -1)" if want < 0 else "(1, 1)"
        raise ValueError(
            f"wheel_{wheel}_joint: expected its ground-contact roller's axis along {expected} in the x-y plane "
            f"(the Mecanum pattern the IK assumes), got {np.round(d, 3).tolist()}"
        )


def _hulls(robot) -> dict[str, WheelHull]:
    joints = {j.name: j for j in robot.joints}
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    links = {link.name: link for link in robot.links}
    phi = np.radians(np.arange(0.0, 360.0, 0.05))
    out = {}
    for w in WHEELS:
        hub_joint = joints[f"wheel_{w}_joint"]
        axis = np.asarray(hub_joint.axis, dtype=float)
        if not np.allclose(axis, (0, 1, 0)):  # -y would turn every wheel speed's sign
            raise ValueError(f"wheel_{w}_joint: expected the hub axis along +y (0 1 0), got {axis.tolist()}")
        turn = _origin(hub_joint)[:3, :3]
        if not np.allclose(turn[:, 1], (0, 1, 0), atol=1e-9):  # the IK's wheel speeds, and the hull below
            raise ValueError(
                f"wheel_{w}_joint: expected an origin turned about y only (rpy 0 p 0), so the hub turns about "
                f"base_link's +y; its axis points along {np.round(turn[:, 1], 6).tolist()} there"
            )
        segs = []
        for rj in children.get(hub_joint.child, []):
            a, b, r = _capsule(links[rj.child])
            tf = _origin(rj)
            segs.append(((tf @ np.append(a, 1.0))[:3], (tf @ np.append(b, 1.0))[:3], r))
        if len(segs) < 2:
            raise ValueError(f"wheel_{w}_joint: expected passive rollers on the hub link, found {len(segs)}")
        _check_contact_roller(w, [(turn @ a, turn @ b) for a, b, _ in segs])
        depth = np.full_like(phi, -np.inf)
        c, s = np.cos(phi), np.sin(phi)
        for lo, hi, r in segs:
            for p in (lo, hi):
                # z of the point after turning the hub by phi about y, negated: depth below the axle
                depth = np.maximum(depth, p[0] * s - p[2] * c + r)
        out[w] = WheelHull(phi, depth)
    return out


@functools.lru_cache(maxsize=8)
def _load(path: str, _mtime_ns: int):
    """The yourdfpy model, parsed once per file version (yourdfpy takes most of a second)."""
    yourdfpy = import_held("yourdfpy")  # trimesh's imports swallowed a Ctrl-C, and the robot drove on

    expected = "expected a URDF robot description (XML with a <robot> of links and joints)"
    try:
        robot = yourdfpy.URDF.load(path, build_scene_graph=False, load_meshes=False).robot
    except (SyntaxError, TypeError, AttributeError, KeyError, IndexError, ValueError) as exc:  # lxml's, yourdfpy's
        raise ValueError(f"not a readable URDF ({type(exc).__name__}: {exc}); {expected}") from exc
    if robot is None or not robot.links:
        raise ValueError(f"no links in it; {expected}")
    for j in robot.joints:
        for what, v in (("origin", j.origin), ("axis", j.axis)):
            if v is not None and not np.isfinite(v).all():
                raise ValueError(f"joint {j.name}: its {what} holds a NaN or an infinity; expected finite numbers")
    return robot


@functools.lru_cache(maxsize=8)
def _cached_hulls(path: str, _mtime_ns: int) -> dict[str, WheelHull]:
    """_hulls of one file version, sampled once for the touch height and the geometry alike."""
    return _hulls(_load(path, _mtime_ns))


@contextlib.contextmanager
def _parsed(urdf_path: str | Path | None) -> Iterator[tuple[str, int]]:
    """The description's cache key (path, version); a description the kinematics would misread is an error
    naming the file."""
    path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
    if not path.is_file():
        what = "a directory" if path.is_dir() else "no such robot description"
        raise FileNotFoundError(f"{path}: {what}; expected a URDF file")
    try:
        yield str(path.resolve()), path.stat().st_mtime_ns
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def wheel_hulls(urdf_path: str | Path | None = None) -> dict[str, WheelHull]:
    """The roller hull of each wheel (FL, FR, RL, RR), sampled at 0.05 degree steps of the hub angle."""
    with _parsed(urdf_path) as key:
        return dict(_cached_hulls(*key))


def touch_height(urdf_path: str | Path | None = None) -> float:
    """Height of base_link's origin (m) where the lowest roller just touches level ground: hull radius less hub z."""
    with _parsed(urdf_path) as key:
        hub_z = float(_hub_origins(_load(*key))[0, 2])
        return max(float(h.radius.max()) for h in _cached_hulls(*key).values()) - hub_z


def _hub_origins(robot) -> np.ndarray:
    """The hubs' positions on base_link (FL, FR, RL, RR), all at one height, where the kinematics read them."""
    joints = {j.name: j for j in robot.joints}
    missing = [f"wheel_{w}_joint" for w in WHEELS if f"wheel_{w}_joint" not in joints]
    if missing:
        raise ValueError(f"expected hub joints {', '.join(missing)}")
    for w in WHEELS:
        parent = joints[f"wheel_{w}_joint"].parent
        if parent != "base_link":
            raise ValueError(f"wheel_{w}_joint: expected its parent link to be base_link, got {parent!r}")
    xyz = np.array([_origin(joints[f"wheel_{w}_joint"])[:3, 3] for w in WHEELS])
    if np.ptp(xyz[:, 2]) > 1e-6:
        raise ValueError(f"hub joints: expected all four hubs at one height on base_link, got z {xyz[:, 2].tolist()}")
    return xyz


def lidar_mount(urdf_path: str | Path | None = None) -> Pose2D:
    """Planar pose of lidar_link on base_link through the fixed joints between them: where fusion places scans."""
    with _parsed(urdf_path) as key:
        by_child = {j.child: j for j in _load(*key).joints}
        tf, link = np.eye(4), LIDAR_LINK
        while link != "base_link":
            joint = by_child.get(link)
            if joint is None:
                raise ValueError(f"expected {LIDAR_LINK} below base_link, but {link!r} has no parent joint")
            if joint.type != "fixed":
                raise ValueError(
                    f"expected {LIDAR_LINK} fixed to base_link (fixed joints only), but joint {joint.name!r} "
                    f"between them is {joint.type}"
                )
            tf = _origin(joint) @ tf
            link = joint.parent
        return Pose2D(float(tf[0, 3]), float(tf[1, 3]), math.atan2(tf[1, 0], tf[0, 0]))


def load_geometry(urdf_path: str | Path | None = None) -> MecanumGeometry:
    """Wheel radius (effective rolling radius of the roller hull), lx and ly from the URDF's hub joints."""
    with _parsed(urdf_path) as key:
        xy = _hub_origins(_load(*key))[:, :2]
        signs = np.sign(xy)
        if not np.array_equal(signs, [[1, 1], [1, -1], [-1, 1], [-1, -1]]):
            raise ValueError(
                f"hub joints: expected FL, FR, RL, RR at (+x +y), (+x -y), (-x +y), (-x -y), got {xy.tolist()}"
            )
        lx, ly = np.abs(xy[:, 0]), np.abs(xy[:, 1])
        if np.ptp(lx) > 1e-6 or np.ptp(ly) > 1e-6:
            raise ValueError(f"hub joints: expected a symmetric base (equal |x| and |y|), got {xy.tolist()}")
        radii = [h.effective_radius for h in _cached_hulls(*key).values()]
        if max(radii) - min(radii) > 1e-6:
            raise ValueError(f"wheels: expected equal rolling radii, got {radii}")
        r = float(np.mean(radii))
        if not math.isfinite(r) or r <= 0:
            raise ValueError(f"wheels: expected a positive rolling radius, got {r}")
        return MecanumGeometry(wheel_radius=r, lx=float(lx.mean()), ly=float(ly.mean()))
