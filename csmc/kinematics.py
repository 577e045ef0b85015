"""Mecanum inverse/forward kinematics, as in ROS 2 mecanum_drive_controller (k = lx + ly)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from csmc.types import Twist2D

WHEELS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True, slots=True)
class MecanumGeometry:
    """Wheel radius r, half wheelbase lx and half track ly (m); wheel order FL, FR, RL, RR."""

    wheel_radius: float = 0.04
    lx: float = 0.1
    ly: float = 0.1

    def __post_init__(self) -> None:
        for key in ("wheel_radius", "lx", "ly"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MecanumGeometry.{key}: expected a positive length in m, got {v!r}")

    @property
    def k(self) -> float:
        return self.lx + self.ly

    def inverse(self, twist: Twist2D) -> tuple[float, float, float, float]:
        """Body twist -> wheel angular velocities (rad/s), FL, FR, RL, RR."""
        r, k = self.wheel_radius, self.k
        vx, vy, w = twist.vx, twist.vy, twist.omega
        return (
            (vx - vy - k * w) / r,
            (vx + vy + k * w) / r,
            (vx + vy - k * w) / r,
            (vx - vy + k * w) / r,
        )

    def forward(self, wheels: tuple[float, float, float, float]) -> Twist2D:
        """Wheel angular velocities -> body twist (least-squares inverse of `inverse`)."""
        fl, fr, rl, rr = wheels
        q = self.wheel_radius / 4.0
        return Twist2D(
            q * (fl + fr + rl + rr),
            q * (-fl + fr + rl - rr),
            q * (-fl + fr - rl + rr) / self.k,
        )

    def limit(self, twist: Twist2D, max_wheel_speed: float) -> tuple[Twist2D, tuple[float, float, float, float]]:
        """Scale all four wheels together so none exceeds the limit; the direction is kept."""
        if not twist.is_finite():
            raise ValueError(f"limit: expected a finite twist, got {twist}")
        if not (math.isfinite(max_wheel_speed) and max_wheel_speed > 0):  # below 0 it reversed the twist
            raise ValueError(f"limit: expected a wheel speed limit > 0 rad/s, got {max_wheel_speed!r}")
        wheels = self.inverse(twist)
        overflow = not all(map(math.isfinite, wheels))
        if overflow:  # a finite twist so large that its IK overflows: scale its direction instead
            m = max(abs(twist.vx), abs(twist.vy), abs(twist.omega))
            twist = Twist2D(twist.vx / m, twist.vy / m, twist.omega / m)
            wheels = self.inverse(twist)
        peak = max(map(abs, wheels))
        if peak <= max_wheel_speed and not overflow:
            return twist, wheels
        f = max_wheel_speed / peak
        return Twist2D(twist.vx * f, twist.vy * f, twist.omega * f), tuple(w * f for w in wheels)


def encoder_twist(
    geometry: MecanumGeometry, wheels: tuple[float, float, float, float], noise: float, rng: np.random.Generator
) -> Twist2D:
    """Wheel odometry's twist: each wheel's speed plus seeded Gaussian noise of std `noise` m/s at
    the rim (noise / r rad/s), then FK; both simulated backends' odometry model."""
    if not (math.isfinite(noise) and noise >= 0):  # NaN gave a NaN twist; a negative one, numpy's bare "scale < 0"
        raise ValueError(f"encoder_twist: expected a noise std >= 0 m/s, got {noise!r}")
    if noise:
        wheels = tuple((np.asarray(wheels) + rng.normal(0.0, noise / geometry.wheel_radius, 4)).tolist())
    return geometry.forward(wheels)


def _sinc(x: float) -> float:
    return 1.0 if x == 0.0 else math.sin(x) / x


def integrate_twist(
    x: float, y: float, theta: float, vx: float, vy: float, omega: float, dt: float
) -> tuple[float, float, float]:
    """Exact SE(2) motion under a constant body twist for dt (the exponential map).

    Written with sinc terms, so it stays accurate as omega -> 0, where (1 - cos) / omega cancels.
    """
    dth = omega * dt
    half = math.sin(dth / 2) * _sinc(dth / 2)  # (1 - cos dth) / dth
    full = _sinc(dth)
    bx, by = dt * (vx * full - vy * half), dt * (vx * half + vy * full)
    c, s = math.cos(theta), math.sin(theta)
    return x + c * bx - s * by, y + s * bx + c * by, theta + dth
