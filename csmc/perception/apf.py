"""Repulsive adjustment by artificial potential fields under scaling (paper IV-C.3), follower and leader."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from csmc.controllers.base import CommandLimits
from csmc.perception.fusion import IDENTITY, scan_points, to_parent
from csmc.types import LaserScan, Pose2D, Twist2D


@dataclass(frozen=True, slots=True)
class RepulsionConfig:
    """A repulsive field acting on clearances d < d_safe (m): |f| = gain (1/d^2 - 1/d_safe^2), capped.

    Clearance is the range minus `body_radius`, floored at `d_floor` so f stays finite on
    contact; `max_force` (m/s) caps |f|; `sensor_offset` is the LiDAR pose in the body frame.
    """

    d_safe: float = 0.3
    gain: float = 0.003
    body_radius: float = 0.15
    d_floor: float = 0.02
    max_force: float = 0.6
    sensor_offset: Pose2D = IDENTITY

    def __post_init__(self) -> None:
        for key in ("d_safe", "gain", "d_floor", "max_force"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{type(self).__name__}.{key}: expected a positive finite number, got {v!r}")
        if not (math.isfinite(self.body_radius) and self.body_radius >= 0):
            raise ValueError(f"{type(self).__name__}.body_radius: expected a length >= 0 m, got {self.body_radius!r}")
        if self.d_floor >= self.d_safe:
            raise ValueError(f"{type(self).__name__}: expected d_floor < d_safe, got {self.d_floor} >= {self.d_safe}")
        if not self.sensor_offset.is_finite():
            raise ValueError(f"{type(self).__name__}.sensor_offset: expected a finite pose, got {self.sensor_offset}")


LEADER_APF = RepulsionConfig(d_safe=1.0, gain=0.02, body_radius=0.0, d_floor=0.05, max_force=0.1)


def _check_scale(s: float) -> None:
    if not (math.isfinite(s) and s >= 0):
        raise ValueError(f"APF: expected a formation scale s >= 0, got {s!r}")


def repulsion(scan: LaserScan | None, config: RepulsionConfig) -> tuple[float, float]:
    """Body-frame f_r ~ 1/d^2 of the nearest clearance, along the weighted mean push-away direction."""
    if scan is None:
        return 0.0, 0.0
    p = to_parent(scan_points(scan), config.sensor_offset)
    r = np.hypot(p[:, 0], p[:, 1])
    d = r - config.body_radius
    near = (d < config.d_safe) & (r > 0)
    if not near.any():
        return 0.0, 0.0
    d = np.maximum(d[near], config.d_floor)
    w = 1.0 / d**2 - 1.0 / config.d_safe**2
    away = -p[near] / r[near, None]
    direction = (w[:, None] * away).sum(axis=0) / w.sum()
    magnitude = min(float(w.max()) * config.gain, config.max_force)
    return float(magnitude * direction[0]), float(magnitude * direction[1])


def _clamp_speed(vx: float, vy: float, w: float, limits: CommandLimits | float) -> Twist2D:
    if isinstance(limits, CommandLimits):
        return limits.apply(vx, vy, w)
    if not (math.isfinite(limits) and limits > 0):
        raise ValueError(f"APF: expected a positive max speed in m/s, got {limits!r}")
    v = math.hypot(vx, vy)
    if v > limits:
        vx, vy = vx * limits / v, vy * limits / v
    return Twist2D(vx, vy, w)


def adjust_follower(
    command: Twist2D,
    scan: LaserScan | None,
    s: float,
    limits: CommandLimits | float,
    config: RepulsionConfig = RepulsionConfig(),
) -> Twist2D:
    """The follower's body-frame command plus s f_r (smaller s, weaker push), within its limits.

    A non-finite command becomes a stop: this is the last stage before Robot.command().
    """
    return push(command, repulsion(scan, config), s, limits)


def push(command: Twist2D, force: tuple[float, float], s: float, limits: CommandLimits | float) -> Twist2D:
    """command + s f_r within the limits; a non-finite command becomes a stop."""
    _check_scale(s)
    if not command.is_finite():
        return Twist2D()
    fx, fy = force
    return _clamp_speed(command.vx + s * fx, command.vy + s * fy, command.omega, limits)


class RepulsionCache:
    """f_r of the last scan seen, recomputed only for a new scan: scans change at 10 Hz, commands at 50 Hz."""

    def __init__(self, config: RepulsionConfig) -> None:
        self.config = config
        self._scan: LaserScan | None = None
        self._force = (0.0, 0.0)

    def force(self, scan: LaserScan | None) -> tuple[float, float]:
        if scan is not self._scan:
            self._scan, self._force = scan, repulsion(scan, self.config)
        return self._force


def leader_correction(fused: LaserScan | None, s: float, config: RepulsionConfig = LEADER_APF) -> Twist2D:
    """Delta v in the leader frame from the fused scan, scaled by s (IV-C.3): away from the nearer walls."""
    return scaled_correction(repulsion(fused, config), s)


def scaled_correction(force: tuple[float, float], s: float) -> Twist2D:
    """Delta v = s f_r: a safety margin in wide spaces, little disruption in tight ones."""
    _check_scale(s)
    return Twist2D(s * force[0], s * force[1], 0.0)


def corrected_navigation(v_nav: Twist2D, delta_v: Twist2D, max_speed: float) -> Twist2D:
    """v_nav + Delta v (leader frame), the speed kept within max_speed and omega from navigation."""
    if not (v_nav.is_finite() and delta_v.is_finite()):
        raise ValueError(f"leader APF: expected finite velocities, got v_nav={v_nav}, delta_v={delta_v}")
    return _clamp_speed(v_nav.vx + delta_v.vx, v_nav.vy + delta_v.vy, v_nav.omega, max_speed)
