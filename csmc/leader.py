"""The virtual leader: follows its path by pure pursuit and broadcasts LeaderState (pose, v_l, s, s_dot)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from csmc.kinematics import integrate_twist
from csmc.types import LeaderState, Pose2D, Twist2D, wrap_angle


class PathLeader:
    """A unicycle-like virtual leader on a polyline: pure pursuit, slowing in turns and at the goal.

    Assumption 2 of the paper: its motion does not depend on the followers.
    """

    def __init__(
        self,
        path: Sequence[tuple[float, float]],
        start: Pose2D,
        max_speed: float,
        max_turn_rate: float,
        lookahead: float,
        goal_tolerance: float,
    ) -> None:
        pts = np.asarray(path, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"leader path: expected at least two (x, y) points, got {path!r}")
        seg = np.diff(pts, axis=0)
        keep = np.concatenate(([True], np.hypot(seg[:, 0], seg[:, 1]) > 1e-9))
        self.path = pts[keep]
        self._cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(self.path, axis=0).T))))
        self.max_speed, self.max_turn_rate = max_speed, max_turn_rate
        self.lookahead, self.goal_tolerance = lookahead, goal_tolerance
        self.pose = start
        self.velocity = Twist2D()
        self.progress = 0.0
        self.reached = False
        self._update_velocity()

    @property
    def length(self) -> float:
        return float(self._cum[-1])

    def _point_at(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), self.length)
        k = min(int(np.searchsorted(self._cum, s, side="right")) - 1, len(self.path) - 2)
        u = (s - self._cum[k]) / (self._cum[k + 1] - self._cum[k])
        a, b = self.path[k], self.path[k + 1]
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]))

    def _project(self) -> float:
        """Arc length of the closest path point, searched forward of the last one (no backtracking)."""
        x, y = self.pose.x, self.pose.y
        a, b = self.path[:-1], self.path[1:]
        d = b - a
        u = np.clip(
            ((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / np.einsum("ij,ij->i", d, d),
            0.0,
            1.0,
        )
        dist = np.hypot(a[:, 0] + u * d[:, 0] - x, a[:, 1] + u * d[:, 1] - y)
        s = self._cum[:-1] + u * np.diff(self._cum)
        ahead = s >= self.progress - 1e-9
        dist = np.where(ahead & (s <= self.progress + 2 * self.lookahead), dist, np.inf)
        return float(s[np.argmin(dist)]) if np.isfinite(dist).any() else self.progress

    def _update_velocity(self) -> None:
        self.progress = self._project()
        gx, gy = self.path[-1]
        to_goal = math.hypot(gx - self.pose.x, gy - self.pose.y)
        if self.reached or (to_goal < self.goal_tolerance and self.progress >= self.length - self.lookahead):
            self.reached = True
            self.velocity = Twist2D()
            return
        tx, ty = self._point_at(self.progress + self.lookahead)
        alpha = wrap_angle(math.atan2(ty - self.pose.y, tx - self.pose.x) - self.pose.theta)
        turn = max(math.cos(alpha), 0.0)
        v = self.max_speed * min(1.0, to_goal / (2 * self.lookahead) + 0.1) * (0.2 + 0.8 * turn)
        w = min(max(2.0 * v * math.sin(alpha) / self.lookahead, -self.max_turn_rate), self.max_turn_rate)
        if turn == 0.0:
            w = math.copysign(self.max_turn_rate, alpha)
        self.velocity = Twist2D(v, 0.0, w)

    def state(self, t: float, scale: float = 1.0, scale_rate: float = 0.0) -> LeaderState:
        return LeaderState(t, self.pose, self.velocity, scale, scale_rate)

    def advance(self, dt: float) -> None:
        """Integrate one control period along an exact arc, then pick the next velocity."""
        x, y, th = integrate_twist(*self.pose.as_tuple(), *self.velocity.as_tuple(), dt)
        self.pose = Pose2D(x, y, wrap_angle(th))
        self._update_velocity()
