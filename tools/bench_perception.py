"""Perception benchmarks (issue 4): fusion of 3 x 360 beams, planning on 24 m x 8 m at 5 cm, scaling modes.

`python tools/bench.py perception`. The fusion figure is end to end (project, remove the
robots, open3d merge/crop/outlier removal, re-scan) with its cost split; the planning figure
is grid + search + smoothing. The scaling figures drive an ideal formation (followers exactly
on their slots) along three courses and compare Eq. 28 over all directions with the sector
option: mean s and the smallest follower-body clearance.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from csmc.formation import Formation, make_shape
from csmc.leader import PathLeader
from csmc.perception.fusion import FusionConfig, filter_cloud, fuse_scans, project_scans, remove_robots, synthesize_scan
from csmc.perception.scaling import AdaptiveScaling, ScalingConfig
from csmc.planning import grid_path, occupancy_grid, plan_path
from csmc.scenario import MapSpec
from csmc.types import LaserScan, Pose2D
from csmc.worldmap import WorldMap, synthetic_scan

FOOTPRINT = 0.15
RADIUS = 0.6


def formation_scans(spec: dict, poses: list[Pose2D]) -> list[LaserScan]:
    """Each robot's scan with the other robots in the world as discs."""
    out = []
    for i, p in enumerate(poses):
        others = [{"center": [q.x, q.y], "radius": FOOTPRINT} for j, q in enumerate(poses) if j != i]
        world = WorldMap(MapSpec.model_validate({**spec, "cylinders": spec.get("cylinders", []) + others}))
        out.append(synthetic_scan(world, p))
    return out


def _ms(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Median and 95th percentile wall time of fn in ms."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return statistics.median(times), times[int(0.95 * (len(times) - 1))]


ROOM = {
    "bounds": [[-5, -5], [5, 5]],
    "walls": [
        {"from": [-4, 0.8], "to": [4, 0.8]},
        {"from": [-4, -0.8], "to": [4, -0.8]},
        {"from": [4, -3], "to": [4, 3]},
    ],
    "cylinders": [{"center": [2.0, 0.3], "radius": 0.1}],
}


def fusion_figures(repeat: int = 300) -> dict[str, dict]:
    leader = Pose2D(0.0, 0.0, 0.0)
    poses = [Pose2D(0.6 * math.cos(p), 0.6 * math.sin(p), 0.0) for p in (0.0, 2.0944, -2.0944)]
    scans = formation_scans(ROOM, poses)
    cfg = FusionConfig()
    robots = np.array([[p.x, p.y] for p in poses])
    pts = project_scans(scans, poses, leader)
    clouds = [remove_robots(p, robots, cfg.footprint_radius + cfg.self_margin) for p in pts]
    merged = filter_cloud(clouds, cfg)
    no_sor = FusionConfig(outlier_neighbors=0)
    total, p95 = _ms(lambda: fuse_scans(scans, poses, leader, 0.0, cfg), repeat)
    every = np.concatenate(pts)
    stages = {
        "project": _ms(lambda: project_scans(scans, poses, leader), repeat)[0],
        "remove_robots": _ms(lambda: remove_robots(every, robots, cfg.footprint_radius + cfg.self_margin), repeat)[0],
        "merge_crop": _ms(lambda: filter_cloud(clouds, no_sor), repeat)[0],
        "open3d_filter": _ms(lambda: filter_cloud(clouds, cfg), repeat)[0],
        "synthesize": _ms(lambda: synthesize_scan(merged, 0.0, 360, 8.0), repeat)[0],
    }
    split = ", ".join(f"{k} {v:.3f}" for k, v in stages.items())
    sor = outlier_removal_figures(filter_cloud(clouds, no_sor), cfg, repeat)
    return {
        "fusion_3x360_ms": {
            "value": total,
            "unit": "ms",
            "target": "<= 3",
            "note": f"median of {repeat}; p95 {p95:.3f} ms; stages (ms, median): {split}; "
            f"open3d_filter = merge + crop + statistical outlier removal ({cfg.outlier_neighbors} neighbours)",
        },
        "fusion_outlier_removal_ms": {
            "value": sor["legacy"],
            "unit": "ms",
            "note": f"open3d's legacy remove_statistical_outlier alone, the call fusion makes, on the cropped cloud of "
            f"{sor['points']} points (median of {repeat}); the same removal in this run with open3d's tensor API "
            f"{sor['tensor']:.3f} ms ({sor['tensor'] / sor['legacy']:.2f}x) and with scipy's cKDTree build and query "
            f"{sor['kdtree']:.3f} ms ({sor['kdtree'] / sor['legacy']:.2f}x)",
        },
    }


def outlier_removal_figures(cloud: np.ndarray, cfg: FusionConfig, repeat: int) -> dict[str, float]:
    """Median ms of the statistical outlier removal three ways, each timed alone on the same points."""
    k, ratio = cfg.outlier_neighbors, cfg.outlier_std_ratio
    xyz = np.column_stack((cloud, np.zeros(len(cloud))))
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))

    def kdtree() -> np.ndarray:
        """open3d's rule: k neighbours counting the point itself, sample std, kept strictly inside, never at 0."""
        d, _ = cKDTree(cloud).query(cloud, k)
        mean = d.mean(axis=1)
        return np.flatnonzero((mean > 0) & (mean < mean.mean() + ratio * mean.std(ddof=1)))

    _, kept = legacy.remove_statistical_outlier(k, ratio)
    if not np.array_equal(kdtree(), kept):
        raise RuntimeError("the cKDTree filter keeps other points than open3d's: its timing would compare unlike work")
    return {
        "points": len(cloud),
        "legacy": _ms(lambda: legacy.remove_statistical_outlier(k, ratio), repeat)[0],
        "tensor": _ms(lambda: tensor.remove_statistical_outliers(k, ratio), repeat)[0],
        "kdtree": _ms(kdtree, repeat)[0],
    }


BIG = MapSpec.model_validate(
    {
        "bounds": [[-2, -4], [22, 4]],
        "walls": [
            {"from": [0, 1.0], "to": [14, 1.0]},
            {"from": [0, -1.0], "to": [12, -1.0]},
            {"from": [14, 1.0], "to": [14, -3.8]},
            {"from": [12, -1.0], "to": [12, -3.8]},
        ],
        "boxes": [{"center": [17.5, 0.0], "size": [1.0, 2.0], "yaw": 20.0}],
        "cylinders": [{"center": [19.0, -2.0], "radius": 0.3}, {"center": [16.0, 2.5], "radius": 0.4}],
    }
)


def planning_figures(repeat: int = 7) -> dict[str, dict]:
    start, goal, inflation = (0.0, 0.0), (20.5, -2.5), 0.51
    total = _ms(lambda: plan_path(BIG, start, goal, inflation), repeat)[0] / 1e3
    grid_s = _ms(lambda: occupancy_grid(BIG, inflation), repeat)[0] / 1e3
    grid = occupancy_grid(BIG, inflation)
    search_s = _ms(lambda: grid_path(grid, start, goal, BIG.bounds, soft=inflation + 0.3, weight=2.0), repeat)[0] / 1e3
    spline_s = _ms(lambda: plan_path(BIG, start, goal, inflation, spline_spacing=0.1), repeat)[0] / 1e3
    return {
        "planning_24x8m_5cm_s": {
            "value": total,
            "unit": "s",
            "target": "<= 0.5",
            "note": f"{grid.shape[1]} x {grid.shape[0]} cells, median of {repeat}; grid {grid_s:.3f} s, "
            f"Dijkstra {search_s:.3f} s, shortcutting the rest; with the spline option {spline_s:.3f} s",
        }
    }


# Courses for the scaling comparison: map and the leader's centre-line path.
COURSES = {
    "corridor_1.4m": (
        {
            "bounds": [[-2, -4], [16, 4]],
            "walls": [{"from": [3, 0.75], "to": [11, 0.75]}, {"from": [3, -0.75], "to": [11, -0.75]}],
        },
        [(0.0, 0.0), (14.0, 0.0)],
    ),
    "turn_1.6m": (
        {
            "bounds": [[-2, -9], [12, 4]],
            "walls": [
                {"from": [2, 0.85], "to": [8.85, 0.85]},
                {"from": [8.85, 0.85], "to": [8.85, -7]},
                {"from": [2, -0.85], "to": [7.15, -0.85]},
                {"from": [7.15, -0.85], "to": [7.15, -7]},
            ],
        },
        [(0.0, 0.0), (8.0, 0.0), (8.0, -8.0)],
    ),
    "posts_gate_1.3m": (
        {
            "bounds": [[-2, -4], [14, 4]],
            "cylinders": [{"center": [x, y], "radius": 0.1} for x in (4, 8) for y in (-0.75, 0.75)],
        },
        [(0.0, 0.0), (12.0, 0.0)],
    ),
}


def drive(course: str, mode: str, speed: float = 0.4, dt: float = 0.02, lidar_every: int = 5) -> tuple[float, float]:
    """Mean s and the smallest follower-body clearance (m) of an ideal triangle along a course."""
    spec, path = COURSES[course]
    world = WorldMap(MapSpec.model_validate(spec))
    formation = Formation(make_shape("triangle", 3, RADIUS))
    cfg = ScalingConfig(footprint_radius=FOOTPRINT, mode=mode)
    scaling = AdaptiveScaling(cfg, formation.nominal_radius)
    offsets = formation.shape.offsets
    leader = PathLeader(path, Pose2D(*path[0], 0.0), speed, math.radians(60), 0.5, 0.1)
    s, s_dot, scales, clearance = cfg.s_max, 0.0, [], math.inf
    for k in range(int(200 / dt)):
        state = leader.state(k * dt, s, s_dot)
        slots = [q for q, _ in formation.desired(state, k * dt)]
        clearance = min(clearance, float(world.distance(np.array([[q.x, q.y] for q in slots])).min()) - FOOTPRINT)
        scan = None
        if k % lidar_every == 0:
            scan = fuse_scans(formation_scans(spec, slots), slots, state.pose, k * dt).scan
        s, s_dot = scaling.update(scan, dt, offsets)
        scales.append(s)
        if leader.reached:
            break
        leader.advance(dt)
    return float(np.mean(scales)), clearance


def scaling_figures() -> dict[str, dict]:
    out = {}
    for course in COURSES:
        for mode in ("all", "sector"):
            mean_s, clearance = drive(course, mode)
            out[f"scaling_{course}_{mode}_min_clearance_m"] = {
                "value": clearance,
                "unit": "m",
                "note": f"ideal slot tracking, d_safety 0.25 m, footprint 0.15 m; mean s {mean_s:.3f}",
            }
    return out


def run() -> dict[str, dict]:
    return {**fusion_figures(), **planning_figures(), **scaling_figures()}
