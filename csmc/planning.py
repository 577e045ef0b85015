"""The leader's global path: occupancy grid from the scenario map, inflated, shortest path, smoothed."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import interpolate, sparse
from scipy.sparse import csgraph

from csmc.scenario import MapSpec, Scenario
from csmc.worldmap import WorldMap

Point = tuple[float, float]

MAX_CELLS = 1_200_000  # grid cells; planning peaks at ~600 bytes a cell (measured): 50 m x 50 m at 5 cm is 1.0 M
# 8-connected moves (row, col).
MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


class PlanningError(ValueError):
    """No path: the start or goal is blocked or outside the map, or the goal cannot be reached."""


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """Cell centres origin + (col, row) * resolution over the map bounds; row is y, col is x.

    `clearance` is each centre's signed distance to the nearest obstacle (m); a cell is
    occupied when its clearance is below `inflation`, the formation footprint it was built for.
    """

    origin: Point
    resolution: float
    clearance: np.ndarray
    inflation: float

    @property
    def occupied(self) -> np.ndarray:
        return self.clearance < self.inflation

    @property
    def shape(self) -> tuple[int, int]:
        return self.clearance.shape

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells containing points (K, 2); may lie outside the grid."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        rows = np.floor((p[:, 1] - self.origin[1]) / self.resolution + 0.5).astype(int)
        return rows, np.floor((p[:, 0] - self.origin[0]) / self.resolution + 0.5).astype(int)

    def cell(self, p: Point) -> tuple[int, int]:
        """The (row, col) of the cell containing p; may lie outside the grid."""
        rows, cols = self.cells(np.array([p]))
        return int(rows[0]), int(cols[0])

    def centre(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World (x, y) of cell centres (K, 2)."""
        return np.column_stack((self.origin[0] + cols * self.resolution, self.origin[1] + rows * self.resolution))

    def inside(self, rc: tuple[int, int]) -> bool:
        return 0 <= rc[0] < self.shape[0] and 0 <= rc[1] < self.shape[1]


def footprint_radius(scenario: Scenario) -> float:
    """The formation's footprint at its smallest scale: s_min R + the robot's footprint radius."""
    return scenario.scaling.s_min * scenario.build_formation().nominal_radius + scenario.robot.footprint_radius


def occupancy_grid(spec: MapSpec, inflation: float, resolution: float = 0.05) -> OccupancyGrid:
    """Rasterise the map's signed distances (csmc.worldmap) at cell centres over its bounds."""
    if not (math.isfinite(resolution) and resolution > 0):
        raise PlanningError(f"planning: expected a cell size > 0 m, got {resolution!r}")
    if not (math.isfinite(inflation) and inflation >= 0):
        raise PlanningError(f"planning: expected an inflation radius >= 0 m, got {inflation!r}")
    (x0, y0), (x1, y1) = spec.bounds
    # cells up to the first centre at or past the far bound, so every point within the bounds has its cell
    nx = int(math.ceil((x1 - x0) / resolution - 1e-9)) + 1
    ny = int(math.ceil((y1 - y0) / resolution - 1e-9)) + 1
    if nx * ny > MAX_CELLS:
        raise PlanningError(
            f"planning: map.bounds {[list(b) for b in spec.bounds]} at {resolution:g} m cells is {nx * ny:,} cells; "
            f"expected at most {MAX_CELLS:,} (planning takes about 600 bytes a cell): give "
            "leader.waypoints instead of planning, or smaller bounds"
        )
    gx, gy = np.meshgrid(x0 + resolution * np.arange(nx), y0 + resolution * np.arange(ny))
    clearance = WorldMap(spec).distance(np.stack((gx, gy), axis=-1))
    return OccupancyGrid((x0, y0), resolution, clearance, inflation)


def _graph(grid: OccupancyGrid, soft: float, weight: float) -> sparse.csr_matrix:
    """8-connected free cells, no corner cutting; edge cost = length x (1 + weight x closeness to walls)."""
    if not (math.isfinite(soft) and math.isfinite(weight) and weight >= 0):  # a cost below 0 hung Dijkstra
        raise PlanningError(
            f"planning: expected a wall weight >= 0 and a finite soft margin, got weight {weight!r} and soft distance "
            f"(inflation + soft margin) {soft!r} m"
        )
    ny, nx = grid.shape
    free = ~grid.occupied
    closeness = np.clip((soft - grid.clearance) / max(soft - grid.inflation, 1e-9), 0.0, 1.0)
    cost = 1.0 + weight * closeness
    idx = np.arange(ny * nx).reshape(ny, nx)
    src, dst, w = [], [], []
    for dr, dc in MOVES:
        r0, r1 = max(0, -dr), ny - max(0, dr)
        c0, c1 = max(0, -dc), nx - max(0, dc)
        a = (slice(r0, r1), slice(c0, c1))
        b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        ok = free[a] & free[b]
        if dr and dc:
            ok &= free[r0 + dr : r1 + dr, c0:c1] & free[r0:r1, c0 + dc : c1 + dc]
        src.append(idx[a][ok])
        dst.append(idx[b][ok])
        w.append(math.hypot(dr, dc) * grid.resolution * 0.5 * (cost[a][ok] + cost[b][ok]))
    n = ny * nx
    return sparse.csr_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))


def _check_endpoint(grid: OccupancyGrid, name: str, p: Point, bounds: tuple[Point, Point]) -> tuple[int, int]:
    rc = grid.cell(p)
    if not grid.inside(rc):
        raise PlanningError(f"planning: the {name} {list(p)} lies outside the map bounds {list(map(list, bounds))}")
    d = float(grid.clearance[rc])
    if d < 0:
        raise PlanningError(f"planning: the {name} {list(p)} lies inside an obstacle (signed distance {d:.3f} m)")
    if d < grid.inflation:
        raise PlanningError(
            f"planning: the {name} {list(p)} is blocked: {d:.3f} m from the nearest obstacle, but the formation "
            f"needs {grid.inflation:.3f} m (s_min R + robot footprint radius); move it further from obstacles"
        )
    return rc


def grid_path(grid: OccupancyGrid, start: Point, goal: Point, bounds: tuple[Point, Point], **cost: float) -> np.ndarray:
    """Shortest 8-connected path (K, 2) of cell centres from start to goal (Dijkstra, scipy.sparse.csgraph)."""
    s = _check_endpoint(grid, "start", start, bounds)
    g = _check_endpoint(grid, "goal", goal, bounds)
    ny, nx = grid.shape
    si, gi = s[0] * nx + s[1], g[0] * nx + g[1]
    _, pred = csgraph.dijkstra(_graph(grid, **cost), indices=si, return_predecessors=True, min_only=False)
    if gi != si and pred[gi] < 0:
        raise PlanningError(
            f"planning: the goal {list(goal)} cannot be reached from the start {list(start)}: no obstacle-free path "
            f"for a formation footprint of {grid.inflation:.3f} m at {grid.resolution} m cells"
        )
    chain = [gi]
    while chain[-1] != si:
        chain.append(int(pred[chain[-1]]))
    cells = np.array(chain[::-1])
    return grid.centre(cells // nx, cells % nx)


def _clearance_along(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray) -> float:
    """The smallest clearance at cells sampled every half cell along the segment a-b."""
    n = max(2, int(math.ceil(np.hypot(*(b - a)) / (0.5 * grid.resolution))) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    rows, cols = grid.cells(a + t * (b - a))
    return float(grid.clearance[np.clip(rows, 0, grid.shape[0] - 1), np.clip(cols, 0, grid.shape[1] - 1)].min())


def _corners(path: np.ndarray) -> np.ndarray:
    """Keep the end points and the cells where the grid path changes direction."""
    if len(path) < 3:
        return path
    d = np.diff(path, axis=0)
    turn = np.abs(d[1:, 0] * d[:-1, 1] - d[1:, 1] * d[:-1, 0]) > 1e-12
    return np.vstack((path[:1], path[1:-1][turn], path[-1:]))


def shortcut(grid: OccupancyGrid, path: np.ndarray, soft: float) -> np.ndarray:
    """Greedy line-of-sight shortcutting that never lowers the path's clearance (capped at `soft`) locally."""
    path = _corners(path)
    clear = np.array([min(_clearance_along(grid, path[k], path[k + 1]), soft) for k in range(len(path) - 1)])
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = i + 1
        for k in range(i + 2, len(path)):
            need = min(float(clear[i:k].min()), soft) - 0.5 * grid.resolution
            if _clearance_along(grid, path[i], path[k]) < max(need, grid.inflation):
                break
            j = k
        out.append(path[j])
        i = j
    return np.array(out)


def _resample(path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ~`spacing` m along the polyline, and their arc lengths."""
    u = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    s = np.linspace(0.0, u[-1], max(2, int(math.ceil(u[-1] / spacing)) + 1))
    return np.column_stack((np.interp(s, u, path[:, 0]), np.interp(s, u, path[:, 1]))), s


def _is_clear(grid: OccupancyGrid, pts: np.ndarray) -> bool:
    rows, cols = grid.cells(pts)
    inside = (rows >= 0) & (cols >= 0) & (rows < grid.shape[0]) & (cols < grid.shape[1])
    return bool(inside.all() and (grid.clearance[rows, cols] >= grid.inflation).all())


def spline(grid: OccupancyGrid, path: np.ndarray, spacing: float, tolerance: float = 0.2) -> np.ndarray:
    """A cubic smoothing B-spline within ~`tolerance` m of the polyline, sampled every `spacing` m.

    The tolerance halves until the spline stays in free space; after five tries the polyline is kept.
    """
    if len(path) < 3:
        return path
    dense, u = _resample(path, min(spacing, 0.1))
    at = np.linspace(0.0, u[-1], max(3, int(math.ceil(u[-1] / spacing)) + 1))
    for _ in range(5):
        tck, _ = interpolate.splprep(dense.T, u=u, s=len(dense) * tolerance**2, k=3)
        out = np.column_stack(interpolate.splev(at, tck))
        out[0], out[-1] = path[0], path[-1]
        if _is_clear(grid, out):
            return out
        tolerance /= 2
    return path


def plan_path(
    spec: MapSpec,
    start: Point,
    goal: Point,
    inflation: float,
    resolution: float = 0.05,
    soft_margin: float = 0.3,
    wall_weight: float = 2.0,
    smooth: bool = True,
    spline_spacing: float | None = None,
    spline_tolerance: float = 0.2,
) -> list[Point]:
    """Waypoints from start to goal for csmc.leader.PathLeader, clear of obstacles by `inflation` m.

    Cells closer than `inflation + soft_margin` to an obstacle cost up to (1 + wall_weight) times
    more, so the path keeps to the middle of passages. With `smooth`, line-of-sight
    shortcutting; with `spline_spacing`, a smoothing cubic spline within `spline_tolerance` of
    it, resampled at that spacing and kept only where it stays clear. The first and last
    waypoints are exactly start and goal.
    """
    grid = occupancy_grid(spec, inflation, resolution)
    soft = inflation + soft_margin
    path = grid_path(grid, start, goal, spec.bounds, soft=soft, weight=wall_weight)
    if len(path) == 1:
        return [tuple(map(float, start)), tuple(map(float, goal))]
    path[0], path[-1] = start, goal
    if smooth:
        path = shortcut(grid, path, soft)
        if spline_spacing is not None:
            path = spline(grid, path, spline_spacing, spline_tolerance)
    return [(float(x), float(y)) for x, y in path]


def plan_for_scenario(scenario: Scenario, resolution: float = 0.05, **options: float | bool | None) -> list[Point]:
    """The leader's path to scenario.leader.goal on its map, inflated by footprint_radius(scenario)."""
    ls = scenario.leader
    if ls.goal is None:
        raise PlanningError(f"{scenario.source}: expected leader.goal to plan a path to")
    if scenario.map is None:
        raise PlanningError(f"{scenario.source}: expected a map to plan on (or give leader.waypoints)")
    start = (ls.start[0], ls.start[1])
    try:
        return plan_path(scenario.map, start, tuple(ls.goal), footprint_radius(scenario), resolution, **options)
    except PlanningError as exc:
        raise PlanningError(f"{scenario.source}: {exc}") from None


def path_clearance(spec: MapSpec, path: Sequence[Point], step: float = 0.02) -> float:
    """The smallest obstacle distance (m) along a polyline, sampled every `step` m."""
    pts = np.asarray(path, dtype=float)
    samples = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, int(math.ceil(np.hypot(*(b - a)) / step)))
        samples.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return float(WorldMap(spec).distance(np.vstack(samples)).min())
