"""Obstacle-aware adaptive formation scale s and s_dot from the fused scan (paper Eq. 28)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from csmc.scenario import Scenario
from csmc.types import LaserScan

Mode = Literal["all", "sector"]


@dataclass(frozen=True, slots=True)
class ScalingConfig:
    """Bounds, margins (m), smoothing (time constant s, rate limit 1/s) and the direction mode.

    `footprint_radius` is subtracted from d(theta) too: Eq. 28 as printed measures to the
    followers' centres (0.0 reproduces it); the robots' bodies need their radius on top.
    `mode="all"` takes the minimum over every direction, as the paper does; `"sector"` only
    over the directions the followers occupy, each widened by `sector_margin` (rad).
    """

    s_min: float = 0.6
    s_max: float = 1.0
    d_safety: float = 0.25
    footprint_radius: float = 0.0
    time_constant: float = 0.2
    max_rate: float = 0.3
    mode: Mode = "all"
    sector_margin: float = math.radians(20.0)

    def __post_init__(self) -> None:
        if not (0 < self.s_min <= self.s_max and math.isfinite(self.s_max)):
            raise ValueError(f"ScalingConfig: expected 0 < s_min <= s_max, got s_min={self.s_min}, s_max={self.s_max}")
        for key in ("d_safety", "footprint_radius", "time_constant", "sector_margin"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ScalingConfig.{key}: expected a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.max_rate) and self.max_rate > 0):  # as the scenario's scaling.max_rate
            raise ValueError(f"ScalingConfig.max_rate: expected a positive rate limit in 1/s, got {self.max_rate!r}")
        if self.mode not in ("all", "sector"):
            raise ValueError(f"ScalingConfig.mode: expected 'all' or 'sector', got {self.mode!r}")

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> ScalingConfig:
        """The scenario's scaling keys and robot footprint radius, plus any overrides."""
        sp = scenario.scaling
        base = {
            "s_min": sp.s_min,
            "s_max": sp.s_max,
            "d_safety": sp.d_safety,
            "footprint_radius": scenario.robot.footprint_radius,
            "time_constant": sp.time_constant,
            "max_rate": sp.max_rate,
            "mode": sp.mode,
            "sector_margin": math.radians(sp.sector_margin_deg),
        }
        return cls(**{**base, **overrides})


def scale_per_direction(scan: LaserScan, radius: float, config: ScalingConfig) -> np.ndarray:
    """s(theta) = (d(theta) - d_safety - footprint) / R for every beam (Eq. 28); NaN beams give +inf."""
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"scaling: expected the nominal formation radius R > 0 m, got {radius!r}")
    d = np.asarray(scan.ranges, dtype=float)
    d = np.where(np.isnan(d), np.inf, d)
    return (d - config.d_safety - config.footprint_radius) / radius


def sector_mask(angles: np.ndarray, offsets: np.ndarray, config: ScalingConfig) -> np.ndarray:
    """Beams within the followers' directions phi_i, each widened by its body's angle and the margin."""
    offsets = np.asarray(offsets, dtype=float).reshape(-1, 2)
    r = np.hypot(offsets[:, 0], offsets[:, 1])
    phi = np.arctan2(offsets[:, 1], offsets[:, 0])
    near = config.s_min * r
    body = np.where(near > config.footprint_radius, np.arcsin(np.minimum(1.0, config.footprint_radius / near)), math.pi)
    half = body + config.sector_margin
    gap = np.abs(np.angle(np.exp(1j * (np.asarray(angles)[:, None] - phi[None, :]))))
    return (gap <= half[None, :]).any(axis=1)


def raw_scale(scan: LaserScan, radius: float, config: ScalingConfig, offsets: np.ndarray | None = None) -> float:
    """s = min over theta of s(theta) (Eq. 28), over all beams or the formation's sector, clamped."""
    s_theta = scale_per_direction(scan, radius, config)
    if config.mode == "sector":
        if offsets is None:
            raise ValueError("scaling mode 'sector': expected the followers' leader-frame offsets (n, 2)")
        s_theta = s_theta[sector_mask(scan.angles, offsets, config)]
    s = float(s_theta.min()) if len(s_theta) else math.inf
    return min(max(s, config.s_min), config.s_max)


def compare_modes(scan: LaserScan, radius: float, offsets: np.ndarray, config: ScalingConfig) -> dict[Mode, float]:
    """Raw s of both modes on one scan, to see what the sector restriction ignores."""
    return {mode: raw_scale(scan, radius, replace(config, mode=mode), offsets) for mode in ("all", "sector")}


class ScaleFilter:
    """First-order low-pass then a rate limiter on the clamped s: no oscillation, |s_dot| <= max_rate."""

    def __init__(self, config: ScalingConfig, initial: float | None = None) -> None:
        self.config = config
        if initial is not None and math.isnan(initial):
            raise ValueError("scale filter: expected a number for the initial s, got nan")  # the clamp keeps NaN
        s0 = config.s_max if initial is None else min(max(initial, config.s_min), config.s_max)
        self.filtered = s0
        self.s = s0
        self.s_dot = 0.0

    def update(self, s_raw: float, dt: float) -> tuple[float, float]:
        """Advance one period dt (s) towards s_raw; returns (s, s_dot) for LeaderState."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"scale filter: expected a period dt > 0 s, got {dt!r}")
        c = self.config
        if math.isnan(s_raw):
            raise ValueError("scale filter: expected a number for s_raw, got NaN")
        target = min(max(s_raw, c.s_min), c.s_max)
        alpha = 1.0 if c.time_constant == 0 else -math.expm1(-dt / c.time_constant)
        self.filtered += alpha * (target - self.filtered)
        step = min(max(self.filtered - self.s, -c.max_rate * dt), c.max_rate * dt)
        self.s += step
        self.s_dot = step / dt
        return self.s, self.s_dot


class AdaptiveScaling:
    """Eq. 28 on each fused scan, then ScaleFilter; holds the last target while no scan is fresh."""

    def __init__(self, config: ScalingConfig, radius: float, initial: float | None = None) -> None:
        self.config = config
        self.radius = radius
        self.filter = ScaleFilter(config, initial)
        self.target = self.filter.s

    def update(self, scan: LaserScan | None, dt: float, offsets: np.ndarray | None = None) -> tuple[float, float]:
        """(s, s_dot) after one control period; `offsets` (n, 2) are needed in sector mode."""
        if scan is not None:
            self.target = raw_scale(scan, self.radius, self.config, offsets)
        return self.filter.update(self.target, dt)
