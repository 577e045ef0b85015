"""The plant under the firmware: four DC wheel motors with a PI(D) speed loop, quantised encoders, and an IMU."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from csmc.kinematics import MecanumGeometry, integrate_twist
from firmware_bridge.protocol.params import COUNTS_PER_TURN

SUPPLY_V = 12.0
MOTOR_GAIN = 3.0  # rad/s per volt at steady state (36 rad/s free speed at 12 V)
MOTOR_TAU = 0.04  # s, mechanical time constant of wheel + gearbox + robot share
GRAVITY = 9.80665
INTEGRATE_BELOW = 1.0  # rad/s: conditional integration, the anti-windup of the speed loop


@dataclass
class Wheel:
    """One first-order motor (dw/dt = (K u - w) / tau), its speed loop state and its encoder angle."""

    speed: float = 0.0
    angle: float = 0.0
    integral: float = 0.0
    last_error: float = 0.0

    def step(self, setpoint: float, dt: float, kp: float, ki: float, kd: float) -> None:
        """Advance dt under the speed loop: feed-forward setpoint / K plus PID on the speed error."""
        error = setpoint - self.speed
        if ki > 0 and abs(error) < INTEGRATE_BELOW:
            self.integral = min(max(self.integral + error * dt, -SUPPLY_V / ki), SUPPLY_V / ki)
        u = setpoint / MOTOR_GAIN + kp * error + ki * self.integral + kd * (error - self.last_error) / dt
        self.last_error = error
        u = min(max(u, -SUPPLY_V), SUPPLY_V)
        w0 = self.speed
        target = MOTOR_GAIN * u
        lag = math.exp(-dt / MOTOR_TAU)
        self.speed = target + (w0 - target) * lag
        mean = target + (w0 - target) * MOTOR_TAU / dt * (1.0 - lag)
        self.angle += mean * dt

    @property
    def ticks(self) -> int:
        """Encoder count (quantised, not yet wrapped to 16 bits)."""
        return math.floor(self.angle * COUNTS_PER_TURN / math.tau)


@dataclass
class Plant:
    """Four wheels on a Mecanum chassis: ground-truth pose, body twist, and the IMU that sees it."""

    geometry: MecanumGeometry = field(default_factory=MecanumGeometry)
    seed: int = 0
    gyro_noise: float = 0.002  # rad/s, 1 sigma
    gyro_bias: float = 0.0005  # rad/s
    accel_noise: float = 0.02  # m/s^2, 1 sigma
    wheels: list[Wheel] = field(default_factory=lambda: [Wheel() for _ in range(4)])
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 5])
        self._twist = (0.0, 0.0, 0.0)
        self._accel = (0.0, 0.0)

    def step(self, setpoints: tuple[float, float, float, float], dt: float, gains: tuple[float, float, float]) -> None:
        """Advance wheels, body twist and ground-truth pose by dt; a plant at rest under zero setpoints stays so."""
        if not any(setpoints) and self._at_rest():
            return  # exactly what the loop below would compute, at none of the cost of an idle robot
        for w, sp in zip(self.wheels, setpoints, strict=True):
            w.step(sp, dt, *gains)
        tw = self.geometry.forward(tuple(w.speed for w in self.wheels)).as_tuple()
        self._accel = ((tw[0] - self._twist[0]) / dt, (tw[1] - self._twist[1]) / dt)
        self.pose = integrate_twist(*self.pose, *tw, dt)
        self._twist = tw

    def _at_rest(self) -> bool:
        """The body's twist first: it is the cheap test that fails at once while a stopping robot still rolls."""
        if self._twist != (0.0, 0.0, 0.0) or self._accel != (0.0, 0.0):
            return False
        return all(w.speed == 0.0 and w.integral == 0.0 and w.last_error == 0.0 for w in self.wheels)

    @property
    def twist(self) -> tuple[float, float, float]:
        return self._twist

    def imu(self) -> tuple[float, float, float, float]:
        """(gyro z, accel x, accel y, accel z) with seeded noise and a constant gyro bias."""
        n = self._rng.normal(0.0, 1.0, 4)
        return (
            self._twist[2] + self.gyro_bias + self.gyro_noise * n[0],
            self._accel[0] + self.accel_noise * n[1],
            self._accel[1] + self.accel_noise * n[2],
            GRAVITY + self.accel_noise * n[3],
        )
