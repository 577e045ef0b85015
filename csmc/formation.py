"""Formation shapes (r_i, phi_i) and each follower's desired pose and velocity (Eq. 2-4, scale s)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from csmc.types import LeaderState, Pose2D, Twist2D

SHAPES = ("triangle", "line", "column", "v", "polygon", "custom")
MIN_SLOT_GAP = 1e-3  # m: slots closer than this are one place


class FormationError(ValueError):
    """A shape that cannot be built (unknown name, wrong follower count, bad radius, coincident slots)."""


@dataclass(frozen=True, eq=False)
class Shape:
    """Follower offsets in the leader frame, polar (r_i, phi_i) as in Fig. 1 of the paper."""

    radius: np.ndarray
    angle: np.ndarray

    def __post_init__(self) -> None:
        """Refuse coincident slots: two robots cannot hold one place, and t_ij (Eq. 32) and the lattice divide by it."""
        pairs = cKDTree(self.offsets).query_pairs(MIN_SLOT_GAP, output_type="ndarray")
        if len(pairs):
            i, j = min(pairs.tolist())
            gap = float(np.hypot(*(self.offsets[i] - self.offsets[j])))
            raise FormationError(
                f"the slots of followers {i} and {j} are {gap * 1e3:.3f} mm apart; expected every follower its own "
                f"place, at least {MIN_SLOT_GAP * 1e3:g} mm from the others"
            )

    @property
    def n(self) -> int:
        return len(self.radius)

    @cached_property
    def offsets(self) -> np.ndarray:
        """Cartesian offsets (n, 2) in the leader frame: r_i (cos phi_i, sin phi_i)."""
        return np.column_stack((self.radius * np.cos(self.angle), self.radius * np.sin(self.angle)))

    @property
    def nominal_radius(self) -> float:
        """R of Eq. 28: the largest leader-to-follower distance at scale 1."""
        return float(self.radius.max())


def make_shape(name: str, n: int = 3, radius: float = 0.6, followers: Sequence[tuple[float, float]] = ()) -> Shape:
    """Build a named shape for n followers at formation radius R (m); custom takes (r, phi rad)."""
    if name == "custom":
        if not followers:
            raise FormationError("custom formation: expected a list of followers (radius, angle)")
        try:
            slots = np.array(followers, dtype=float)
        except (TypeError, ValueError):  # ragged, or not numbers
            slots = np.empty(0)
        if slots.ndim != 2 or slots.shape[1] != 2:  # reshape(-1, 2) read two (r, phi, x) triples as three slots
            raise FormationError(f"custom formation: expected (radius, angle) pairs, got {followers!r}")
        r, phi = slots.T
        bad = ~(np.isfinite(r) & np.isfinite(phi) & (r >= 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise FormationError(
                f"custom formation: expected finite radii >= 0 and finite angles, got follower {i} at radius "
                f"{float(r[i])!r}, angle {float(phi[i])!r} rad"
            )
        return Shape(r, phi)
    if not (math.isfinite(radius) and radius > 0):
        raise FormationError(f"formation radius: expected a positive number of m, got {radius!r}")
    if n < 1:
        raise FormationError(f"formation {name!r}: expected at least one follower, got {n}")
    k = np.arange(n, dtype=float)
    if name in ("triangle", "polygon"):
        if name == "triangle" and n != 3:
            raise FormationError(f"triangle formation: expected 3 followers, got {n}; use polygon")
        return Shape(np.full(n, radius), 2.0 * math.pi * k / n)
    if name in ("line", "column"):
        pos = radius * (2.0 * k / (n - 1) - 1.0) if n > 1 else np.zeros(1)
        base = math.pi / 2 if name == "line" else 0.0
        return Shape(np.abs(pos), np.where(pos >= 0, base, base - math.pi))
    if name == "v":
        rank = k // 2 + 1
        side = np.where(k % 2 == 0, 1.0, -1.0)
        return Shape(radius * rank / math.ceil(n / 2), side * (math.pi - math.pi / 6))
    raise FormationError(f"unknown formation shape {name!r}; expected one of {', '.join(SHAPES)}")


def _smoothstep(u: float) -> tuple[float, float]:
    """Quintic blend 6u^5 - 15u^4 + 10u^3 and its derivative: zero velocity and acceleration at both ends."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u)), 30.0 * u * u * (1.0 - u) ** 2


def _assigned(shape: Shape, target: Shape) -> Shape:
    """The target's slots reordered so follower i takes the one of least total squared travel.

    Turpin et al., CAPT (2014): with this assignment, straight blends that start and end together
    keep every pair of slots at least 1/sqrt(2) of the smaller of the two shapes' slot spacings apart,
    where the listed order can take two slots through one point (triangle to line did), and t_ij
    (Eq. 32) and the lattice divide by the slots' distance.
    """
    travel = ((shape.offsets[:, None, :] - target.offsets[None, :, :]) ** 2).sum(axis=2)
    _, slot = linear_sum_assignment(travel)
    return Shape(target.radius[slot], target.angle[slot])


@dataclass(frozen=True, eq=False)
class Formation:
    """A shape, optionally switching to another one over a transition time (the target's slots go to
    the followers by least total squared travel, `_assigned`)."""

    shape: Shape
    target: Shape | None = None
    switch_at: float = math.inf
    switch_duration: float = 0.0

    def __post_init__(self) -> None:
        if self.target is not None and self.target.n != self.shape.n:
            raise FormationError(
                f"formation switch: expected {self.shape.n} followers in the target shape, got {self.target.n}"
            )
        if math.isnan(self.switch_at):  # NaN fails every comparison: offsets(t) would blend to NaN
            raise FormationError(f"formation switch time: expected a number of s, got {self.switch_at}")
        if not self.switch_duration >= 0:
            raise FormationError(f"formation switch duration: expected >= 0 s, got {self.switch_duration}")
        if self.target is not None:
            object.__setattr__(self, "target", _assigned(self.shape, self.target))

    @property
    def n(self) -> int:
        return self.shape.n

    @cached_property
    def _still(self) -> np.ndarray:
        return np.zeros((self.n, 2))

    @property
    def nominal_radius(self) -> float:
        if self.target is None:
            return self.shape.nominal_radius
        return max(self.shape.nominal_radius, self.target.nominal_radius)

    def offsets(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Offsets p_i(t) and their rates dp_i/dt (n, 2) in the leader frame."""
        p0 = self.shape.offsets
        if self.target is None or t <= self.switch_at:
            return p0, self._still
        p1 = self.target.offsets
        if t >= self.switch_at + self.switch_duration:
            return p1, self._still
        b, db = _smoothstep((t - self.switch_at) / self.switch_duration)
        return p0 + b * (p1 - p0), (db / self.switch_duration) * (p1 - p0)

    def desired(self, leader: LeaderState, t: float) -> list[tuple[Pose2D, Twist2D]]:
        """Desired pose q_d (Eq. 2) and leader-frame velocity v_d (Eq. 4) of every follower.

        With scale s and offset rate: q_d = q_l + Rot(theta_l) s p_i, and
        v_d = v_l + omega_l J (s p_i) + s_dot p_i + s dp_i/dt, J = [[0, -1], [1, 0]];
        for constant s and p_i = r (cos phi, sin phi) this is exactly Eq. 2 and Eq. 4.
        """
        p, dp = self.offsets(t)
        s, ds = leader.scale, leader.scale_rate
        x, y, th = leader.pose.x, leader.pose.y, leader.pose.theta
        vx, vy, w = leader.velocity.vx, leader.velocity.vy, leader.velocity.omega
        c, sn = math.cos(th), math.sin(th)
        out = []
        for (px, py), (dpx, dpy) in zip(p.tolist(), dp.tolist(), strict=True):
            ox, oy = s * px, s * py
            pose = Pose2D(x + c * ox - sn * oy, y + sn * ox + c * oy, th)
            vel = Twist2D(vx - w * oy + ds * px + s * dpx, vy + w * ox + ds * py + s * dpy, w)
            out.append((pose, vel))
        return out
