"""LiDAR fusion in the virtual leader's frame (paper IV-C.1): project, merge, filter, re-scan."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from csmc.termination import import_held
from csmc.types import LaserScan, Pose2D

o3d = import_held("open3d")  # its import turned a Ctrl-C into an ImportError

FUSED_FRAME = "leader"
IDENTITY = Pose2D()


@dataclass(frozen=True, slots=True)
class FusionConfig:
    """Filter and re-scan parameters; lengths in m, the sensor offset in the robot's base frame.

    `max_range` crops the fused cloud around the leader. Statistical outlier removal drops a point whose mean
    distance to its `outlier_neighbors` nearest points (itself one of them, as open3d counts) exceeds the cloud's
    mean by `outlier_std_ratio` standard deviations (0 neighbours turns it off; 1, the point alone, is refused).
    Points within `footprint_radius + self_margin` of any formation robot are that robot, not an obstacle.
    """

    n_bins: int = 360
    max_range: float = 8.0
    outlier_neighbors: int = 6
    outlier_std_ratio: float = 3.0
    voxel_size: float | None = None
    footprint_radius: float = 0.15
    self_margin: float = 0.05
    sensor_offset: Pose2D = IDENTITY

    def __post_init__(self) -> None:
        if isinstance(self.n_bins, bool) or not isinstance(self.n_bins, numbers.Integral) or self.n_bins < 1:
            raise ValueError(f"FusionConfig.n_bins: expected a whole number >= 1 of angular bins, got {self.n_bins!r}")
        for key in ("max_range", "footprint_radius", "self_margin", "outlier_std_ratio"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"FusionConfig.{key}: expected a finite number >= 0, got {v!r}")
        if self.outlier_neighbors < 0 or self.outlier_neighbors == 1:
            raise ValueError(
                "FusionConfig.outlier_neighbors: expected 0 (no outlier removal) or at least 2 (open3d counts the "
                f"point itself, so 1 would drop every point), got {self.outlier_neighbors}"
            )
        if self.voxel_size is not None and not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"FusionConfig.voxel_size: expected None or a positive length, got {self.voxel_size!r}")
        if not self.sensor_offset.is_finite():
            raise ValueError(f"FusionConfig.sensor_offset: expected a finite pose, got {self.sensor_offset}")


@dataclass(frozen=True, slots=True, eq=False)
class FusedScan:
    """The fused scan, its filtered cloud (M, 2) and each robot's returns (Fig. 2), all in the leader frame."""

    scan: LaserScan
    points: np.ndarray
    robot_points: tuple[np.ndarray, ...]


def _relative(pose: Pose2D, leader: Pose2D) -> tuple[float, float, float]:
    """The pose expressed in the leader's frame: Rot(-theta_l) (p - p_l), theta - theta_l."""
    c, s = math.cos(leader.theta), math.sin(leader.theta)
    dx, dy = pose.x - leader.x, pose.y - leader.y
    return c * dx + s * dy, -s * dx + c * dy, pose.theta - leader.theta


def to_parent(points: np.ndarray, frame: Pose2D) -> np.ndarray:
    """Points (K, 2) given in `frame` expressed in its parent: Rot(theta) p + (x, y)."""
    c, s = math.cos(frame.theta), math.sin(frame.theta)
    return points @ np.array([[c, s], [-s, c]]) + (frame.x, frame.y)


def compose(parent: Pose2D, child: Pose2D) -> Pose2D:
    """The pose of `child` (given in `parent`'s frame) in `parent`'s parent: parent * child in SE(2)."""
    c, s = math.cos(parent.theta), math.sin(parent.theta)
    return Pose2D(
        parent.x + c * child.x - s * child.y, parent.y + s * child.x + c * child.y, parent.theta + child.theta
    )


@lru_cache(maxsize=16)
def _beam_directions(angle_min: float, angle_increment: float, n: int) -> np.ndarray:
    """Unit vectors (n, 2) of a scan's beams; every scan of a sensor shares them."""
    a = angle_min + angle_increment * np.arange(n)
    return np.column_stack((np.cos(a), np.sin(a)))


def scan_points(scan: LaserScan) -> np.ndarray:
    """The returns (K, 2) in the sensor frame (LaserScan.returns: REP-117)."""
    keep, r = scan.returns()
    return _beam_directions(scan.angle_min, scan.angle_increment, len(r))[keep] * r[keep, None]


def project_scans(
    scans: Sequence[LaserScan | None],
    poses: Sequence[Pose2D],
    leader: Pose2D,
    sensor_offset: Pose2D = IDENTITY,
) -> list[np.ndarray]:
    """Each robot's returns (K_i, 2) in the leader frame, from poses sampled at the scans' tick.

    A robot whose pose is not finite (its localisation lost, a blown-up simulation) cannot place
    its returns: it contributes none, and the others' still fuse.
    A leader pose that is not finite is refused: every return would drop out, and the scan would read open space.
    """
    if len(scans) != len(poses):
        raise ValueError(f"fusion: expected one pose per scan, got {len(scans)} scans and {len(poses)} poses")
    if not leader.is_finite():
        raise ValueError(f"fusion: expected a finite leader pose, got {leader}")
    out = []
    for scan, pose in zip(scans, poses, strict=True):
        if scan is None or not pose.is_finite():
            out.append(np.empty((0, 2)))
            continue
        out.append(to_parent(scan_points(scan), compose(Pose2D(*_relative(pose, leader)), sensor_offset)))
    return out


def off_robots(points: np.ndarray, robots: np.ndarray, radius: float) -> np.ndarray:
    """Mask of the points (K, 2) farther than `radius` from every formation robot (M, 2)."""
    if len(points) == 0 or len(robots) == 0:
        return np.ones(len(points), dtype=bool)
    dx = points[:, :1] - robots[:, 0]
    dy = points[:, 1:2] - robots[:, 1]
    return (dx * dx + dy * dy > radius * radius).all(axis=1)


def remove_robots(points: np.ndarray, robots: np.ndarray, radius: float) -> np.ndarray:
    """Drop the points within `radius` of any formation robot; followers see each other."""
    return points[off_robots(points, robots, radius)]


def filter_cloud(clouds: Sequence[np.ndarray], config: FusionConfig) -> np.ndarray:
    """Merge the robots' clouds and crop them around the leader (array masks), then remove outliers and
    down-sample in open3d, on the one merged planar cloud (z = 0)."""
    pts = np.concatenate([np.asarray(c, dtype=float).reshape(-1, 2) for c in clouds]) if clouds else np.empty((0, 2))
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= config.max_range]
    sor = config.outlier_neighbors > 0 and len(pts) > config.outlier_neighbors
    if not sor and config.voxel_size is None:
        return pts
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack((pts, np.zeros(len(pts))))))
    if sor:
        cloud, _ = cloud.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std_ratio)
    if config.voxel_size is not None:
        cloud = cloud.voxel_down_sample(config.voxel_size)
    return np.asarray(cloud.points)[:, :2].copy()


def bin_index(angles: np.ndarray, n_bins: int) -> np.ndarray:
    """Angular bin of each angle: bin k covers [-pi + k inc, -pi + (k+1) inc); +pi is -pi (bin 0)."""
    inc = 2.0 * math.pi / n_bins
    k = np.floor((np.asarray(angles, dtype=float) + math.pi) / inc).astype(np.int64)
    return np.mod(k, n_bins)


def synthesize_scan(points: np.ndarray, stamp: float, n_bins: int, range_max: float) -> LaserScan:
    """Nearest point per angular bin; bins cover [-pi, pi) exactly, beam angles at bin centres, empty = +inf."""
    inc = 2.0 * math.pi / n_bins
    ranges = np.full(n_bins, np.inf)
    if len(points):
        r = np.hypot(points[:, 0], points[:, 1])
        keep = r <= range_max
        np.minimum.at(ranges, bin_index(np.arctan2(points[keep, 1], points[keep, 0]), n_bins), r[keep])
    return LaserScan(stamp, FUSED_FRAME, -math.pi + inc / 2, inc, 0.0, range_max, ranges)


def fuse_scans(
    scans: Sequence[LaserScan | None],
    poses: Sequence[Pose2D],
    leader: Pose2D,
    stamp: float,
    config: FusionConfig = FusionConfig(),
) -> FusedScan:
    """One LaserScan in the leader frame from every robot's scan and its pose at the same tick (IV-C.1).

    `poses` are all the formation's robots (a robot without a fresh scan passes None), so
    each robot's body is removed from every other robot's returns.
    """
    robot_points = tuple(project_scans(scans, poses, leader, config.sensor_offset))
    robots = np.array([_relative(p, leader)[:2] for p in poses if p.is_finite()], dtype=float).reshape(-1, 2)
    radius = config.footprint_radius + config.self_margin
    points = filter_cloud([remove_robots(np.concatenate(robot_points), robots, radius)], config)
    return FusedScan(synthesize_scan(points, stamp, config.n_bins, config.max_range), points, robot_points)
