"""Wheel odometry (Mecanum forward kinematics on encoder counts) fused with the IMU yaw rate."""

from __future__ import annotations

import math

from csmc.kinematics import MecanumGeometry, integrate_twist
from csmc.types import Pose2D, Twist2D, wrap_angle
from firmware_bridge.protocol import wrap_i16
from firmware_bridge.protocol.params import COUNTS_PER_TURN

MAX_GAP_MS = 100
"""A longer gap between feedback groups (the link went stale, the node rebooted) is not integrated across:
one gyro sample cannot stand for it, and the 16-bit counters may have wrapped."""
GYRO_WEIGHT = 0.98
"""Share of the yaw increment taken from the gyro: Mecanum rollers slip most in rotation, the gyro does not."""


class Odometry:
    """Integrates one feedback group at a time; dt comes from the firmware's uptime, not the host clock."""

    def __init__(self, geometry: MecanumGeometry, start: Pose2D, gyro_weight: float = GYRO_WEIGHT) -> None:
        if not 0.0 <= gyro_weight <= 1.0:
            raise ValueError(f"gyro_weight {gyro_weight}: expected 0..1")
        self.geometry = geometry
        self.gyro_weight = gyro_weight
        self.pose = start.as_tuple()
        self.encoder_pose = start.as_tuple()
        self.twist = Twist2D()
        self.encoder_twist = Twist2D()
        self._ticks: tuple[int, ...] | None = None
        self._uptime: int | None = None
        self.gaps = 0  # times the samples restarted after a gap, a reboot or a non-finite gyro

    def update(self, ticks: tuple[int, int, int, int], uptime_ms: int, gyro_z: float) -> bool:
        """Add one sample; False when it is the first, a repeat, or starts afresh after a gap (MAX_GAP_MS)."""
        if self._ticks is None or self._uptime is None:
            self._ticks, self._uptime = tuple(ticks), uptime_ms
            return False
        dt_ms = (uptime_ms - self._uptime) & 0xFFFFFFFF
        if dt_ms == 0:
            return False
        if dt_ms > MAX_GAP_MS or not math.isfinite(gyro_z):  # backwards (a reboot) wraps to a huge dt too
            self._ticks, self._uptime = tuple(ticks), uptime_ms
            self.gaps += 1
            return False
        dt = dt_ms / 1000.0
        rad = math.tau / COUNTS_PER_TURN
        dphi = tuple(wrap_i16(n - o) * rad for n, o in zip(ticks, self._ticks, strict=True))
        self._ticks, self._uptime = tuple(ticks), uptime_ms
        body = self.geometry.forward(dphi)  # a displacement: FK is linear in the wheel angles
        w = self.gyro_weight
        dtheta = w * gyro_z * dt + (1.0 - w) * body.omega
        self.twist = Twist2D(body.vx / dt, body.vy / dt, dtheta / dt)
        self.encoder_twist = Twist2D(body.vx / dt, body.vy / dt, body.omega / dt)
        self.pose = integrate_twist(*self.pose, *self.twist.as_tuple(), dt)
        self.encoder_pose = integrate_twist(*self.encoder_pose, *self.encoder_twist.as_tuple(), dt)
        return True

    @property
    def fused(self) -> Pose2D:
        x, y, th = self.pose
        return Pose2D(x, y, wrap_angle(th))

    @property
    def encoders(self) -> Pose2D:
        x, y, th = self.encoder_pose
        return Pose2D(x, y, wrap_angle(th))
