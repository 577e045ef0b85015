"""The virtual leader: follows its path by pure pursuit and broadcasts LeaderState (pose, v_l, s, s_dot)."""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

import numpy as np

from csmc.formation import Formation
from csmc.kinematics import integrate_twist
from csmc.perception import (
    LEADER_APF,
    AdaptiveScaling,
    FusedScan,
    FusionConfig,
    RepulsionCache,
    ScalingConfig,
    corrected_navigation,
    fuse_scans,
    scaled_correction,
)
from csmc.planning import plan_for_scenario
from csmc.scenario import MIN_PATH_STEP, Scenario
from csmc.types import LeaderState, Pose2D, RobotState, Twist2D, wrap_angle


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
        limits = (max_speed, max_turn_rate, lookahead, goal_tolerance)
        for key, value in zip(("max_speed", "max_turn_rate", "lookahead", "goal_tolerance"), limits, strict=True):
            if not (math.isfinite(value) and value > 0):  # lookahead 0 divided by zero, NaN gave a NaN velocity
                raise ValueError(f"leader {key}: expected a finite number > 0, got {value!r}")
        pts = np.asarray(path, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"leader path: expected at least two (x, y) points, got {path!r}")
        # plain floats: the follower below does scalar work at 50 Hz, where numpy scalars cost 10x
        self.path: list[tuple[float, float]] = [(float(pts[0, 0]), float(pts[0, 1]))]
        for x, y in pts[1:].tolist():  # steps from the last point kept: tiny steps in a row add up to no segment
            if math.dist((x, y), self.path[-1]) > MIN_PATH_STEP:
                self.path.append((x, y))
        if len(self.path) < 2:
            raise ValueError(f"leader path: expected a point away from the start, got {path!r}")
        self._cum: list[float] = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(self.path, axis=0).T)))).tolist()
        self.max_speed, self.max_turn_rate = max_speed, max_turn_rate
        self.lookahead, self.goal_tolerance = lookahead, goal_tolerance
        self.pose = start
        self.velocity = Twist2D()
        self.progress = 0.0
        self.reached = False
        self._update_velocity()

    @property
    def length(self) -> float:
        return self._cum[-1]

    def _point_at(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), self.length)
        k = min(bisect_right(self._cum, s) - 1, len(self.path) - 2)
        u = (s - self._cum[k]) / (self._cum[k + 1] - self._cum[k])
        a, b = self.path[k], self.path[k + 1]
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]))

    def _project(self) -> float:
        """Arc length of the closest path point within 2 lookaheads ahead of the last one (no backtracking)."""
        x, y = self.pose.x, self.pose.y
        cum = self._cum
        lo, hi = self.progress, self.progress + 2 * self.lookahead
        k0 = min(max(bisect_right(cum, lo) - 1, 0), len(cum) - 2)  # at the path's end: its last segment
        k1 = min(bisect_right(cum, hi), len(cum) - 1)
        best_s, best_d = lo, math.inf
        for k in range(k0, max(k1, k0 + 1)):
            (ax, ay), (bx, by) = self.path[k], self.path[k + 1]
            dx, dy = bx - ax, by - ay
            u = min(max(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
            s = cum[k] + u * (cum[k + 1] - cum[k])
            if s < lo - 1e-9 or s > hi:  # the window's end, not its start: a leader far along stays ahead
                s = min(max(s, lo), hi)
                u = (s - cum[k]) / (cum[k + 1] - cum[k])
            d = math.hypot(ax + u * dx - x, ay + u * dy - y)
            if d < best_d:
                best_s, best_d = float(s), d
        return best_s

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
        chord = max(math.hypot(tx - self.pose.x, ty - self.pose.y), 1e-9)  # < lookahead on a bend and at the end
        w = min(max(2.0 * v * math.sin(alpha) / chord, -self.max_turn_rate), self.max_turn_rate)  # pure pursuit
        if turn == 0.0:
            w = math.copysign(self.max_turn_rate, alpha)
        self.velocity = Twist2D(v, 0.0, w)

    def state(self, t: float, scale: float = 1.0, scale_rate: float = 0.0) -> LeaderState:
        return LeaderState(t, self.pose, self.velocity, scale, scale_rate)

    def advance(self, dt: float, velocity: Twist2D | None = None) -> None:
        """Integrate one control period (with `velocity` in place of v_nav if given), then pick v_nav."""
        v = self.velocity if velocity is None else velocity
        x, y, th = integrate_twist(*self.pose.as_tuple(), *v.as_tuple(), dt)
        self.pose = Pose2D(x, y, wrap_angle(th))
        self._update_velocity()


def leader_path(scenario: Scenario) -> list[tuple[float, float]]:
    """The leader's polyline: the scenario's waypoints, else a path planned on its map, else straight to the goal.

    Planning runs before anything moves, so an unreachable goal is an error before the run starts.
    """
    if scenario.leader.waypoints or scenario.map is None:
        return scenario.given_path()
    return plan_for_scenario(scenario)


class VirtualLeader:
    """Navigation, fused-scan scaling (Eq. 28) and the leader's APF, giving the LeaderState broadcast.

    The paper's virtual leader (Fig. 5): it fuses the followers' scans in its own frame, sets
    the formation scale s and s_dot from the fused scan, adds the APF correction Delta v (scaled
    by s) to the navigation velocity, and moves holonomically with the result.
    """

    def __init__(
        self,
        scenario: Scenario,
        formation: Formation,
        path: Sequence[tuple[float, float]] | None = None,
        sensor_offset: Pose2D | None = None,
    ) -> None:
        ls = scenario.leader
        self.nav = PathLeader(
            leader_path(scenario) if path is None else path,
            scenario.leader_start,
            ls.max_speed,
            math.radians(ls.max_turn_rate_deg),
            ls.lookahead,
            ls.goal_tolerance,
        )
        self.max_speed = ls.max_speed
        self.formation = formation
        self.obstacle_aware = scenario.obstacle_aware
        self.scaling = AdaptiveScaling(ScalingConfig.from_scenario(scenario), formation.nominal_radius)
        self.fusion = FusionConfig(
            footprint_radius=scenario.robot.footprint_radius, sensor_offset=sensor_offset or Pose2D()
        )
        self.fused: FusedScan | None = None
        self._apf = RepulsionCache(LEADER_APF)
        self.fresh = False
        self.velocity = self.nav.velocity
        self._stamps: tuple[float, ...] = ()

    @property
    def reached(self) -> bool:
        return self.nav.reached

    def update(self, t: float, states: Sequence[RobotState], dt: float) -> LeaderState:
        """This tick's broadcast: fuse fresh scans (poses of the same tick), then s, s_dot and v_nav + Delta v."""
        stamps = tuple(s.scan.stamp for s in states if s.scan is not None)
        self.fresh = bool(stamps) and stamps != self._stamps
        if self.fresh:
            self._stamps = stamps
            self.fused = fuse_scans([s.scan for s in states], [s.pose for s in states], self.nav.pose, t, self.fusion)
        if not self.obstacle_aware:
            self.velocity = self.nav.velocity
            return LeaderState(t, self.nav.pose, self.velocity, self.scaling.config.s_max, 0.0)
        offsets = self.formation.offsets(t)[0] if self.scaling.config.mode == "sector" else None
        s, s_dot = self.scaling.update(self.fused.scan if self.fresh else None, dt, offsets)
        if self.fused is None or self.nav.reached:
            self.velocity = self.nav.velocity
        else:
            self.velocity = corrected_navigation(
                self.nav.velocity, scaled_correction(self._apf.force(self.fused.scan), s), self.max_speed
            )
        return LeaderState(t, self.nav.pose, self.velocity, s, s_dot)

    def advance(self, dt: float) -> None:
        self.nav.advance(dt, self.velocity)
