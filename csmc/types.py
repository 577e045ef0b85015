"""Value types every module exchanges: poses, twists, scans, robot and leader states (REP-103)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi], the convention of DESIGN.md."""
    w = math.remainder(a, math.tau)
    return math.pi if w == -math.pi else w


@dataclass(frozen=True, slots=True)
class Pose2D:
    """World-frame pose (x, y, theta) in m and rad."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)

    def is_finite(self) -> bool:
        return math.isfinite(self.x) and math.isfinite(self.y) and math.isfinite(self.theta)


@dataclass(frozen=True, slots=True)
class Twist2D:
    """Body-frame twist (vx, vy, omega) in m/s and rad/s."""

    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.omega)

    def is_finite(self) -> bool:
        return math.isfinite(self.vx) and math.isfinite(self.vy) and math.isfinite(self.omega)


@dataclass(frozen=True, slots=True, eq=False)
class LaserScan:
    """A planar scan as in sensor_msgs/LaserScan; REP-117: +inf is no return, NaN is invalid."""

    stamp: float
    frame: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray = field(repr=False)

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))

    def returns(self) -> tuple[np.ndarray, np.ndarray]:
        """(mask of the beams with a return, ranges): finite and within [range_min, range_max].

        A -inf beam (REP-117: too close to measure) counts as a return at range_min, since the
        surface is no farther; +inf (nothing) and NaN (invalid) are no return.
        """
        r = np.asarray(self.ranges, dtype=float)
        r = np.where(r == -np.inf, self.range_min, r)
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max), r


@dataclass(frozen=True)
class LidarSpec:
    """A planar LiDAR: beam count, range limits (m) and Gaussian range noise std dev (m) over 360 degrees."""

    beams: int = 360
    range_min: float = 0.12
    range_max: float = 8.0
    noise: float = 0.01

    def __post_init__(self) -> None:
        if not (isinstance(self.beams, int) and not isinstance(self.beams, bool) and self.beams >= 1):
            raise ValueError(f"lidar beams: expected a whole number >= 1, got {self.beams!r}")
        if not (0 < self.range_min < self.range_max and math.isfinite(self.range_max)):
            raise ValueError(
                f"lidar range: expected 0 < range_min < range_max < inf, got {self.range_min}, {self.range_max}"
            )
        if not (self.noise >= 0 and math.isfinite(self.noise)):
            raise ValueError(f"lidar noise: expected a std dev >= 0 in m, got {self.noise}")

    @property
    def angle_min(self) -> float:
        return -math.pi

    @property
    def angle_increment(self) -> float:
        return 2.0 * math.pi / self.beams

    def with_noise(self, ranges: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Seeded Gaussian noise on the returns, clipped into [range_min, range_max]; REP-117 infinities stay."""
        if not self.noise:
            return ranges
        noisy = np.clip(ranges + rng.normal(0.0, self.noise, len(ranges)), self.range_min, self.range_max)
        return np.where(np.isfinite(ranges), noisy, ranges)


@dataclass(frozen=True, slots=True)
class RobotState:
    """What Robot.read() returns: ground truth or the robot's own estimate, and its sensors.

    `pose` and `twist` are the best the backend has (ground truth in simulation, the fused
    odometry estimate on hardware); `odometry` and `odometry_twist` are the wheel encoders' own
    estimate where the backend keeps one apart. `fault` names a latched fault or a stale link,
    None when healthy.
    """

    name: str
    stamp: float
    pose: Pose2D
    twist: Twist2D
    scan: LaserScan | None = None
    odometry: Pose2D | None = None
    fault: str | None = None
    odometry_twist: Twist2D | None = None


@dataclass(frozen=True, slots=True)
class LeaderState:
    """The virtual leader's broadcast: pose, body-frame velocity v_l (Eq. 2-4), scale s and s_dot."""

    stamp: float
    pose: Pose2D
    velocity: Twist2D
    scale: float = 1.0
    scale_rate: float = 0.0
