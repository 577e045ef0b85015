"""The virtual leader's path follower: a path it can follow, or a clear refusal."""

import math

import numpy as np
import pytest

from csmc.leader import PathLeader, VirtualLeader, leader_path
from csmc.scenario import parse_scenario
from csmc.types import LaserScan, Pose2D, RobotState, Twist2D


@pytest.mark.parametrize("path", [[(1.0, 2.0), (1.0, 2.0)], [(1.0, 2.0), (1.0, 2.0 + 1e-12), (1.0, 2.0)]])
def test_a_path_that_collapses_to_its_start_is_refused(path):
    with pytest.raises(ValueError, match="leader path: expected a point away from the start"):
        PathLeader(path, Pose2D(1.0, 2.0, 0.0), 0.3, 1.0, 0.4, 0.1)


def test_tiny_steps_in_a_row_leave_no_segment_shorter_than_the_least_step():
    """Each step under MIN_PATH_STEP, from the last point kept: two such steps out and back made a zero-length
    segment, which the projection divides by."""
    from csmc.scenario import MIN_PATH_STEP

    path = [(0.0, 0.0), (0.9e-9, 0.0), (1.8e-9, 0.0), (0.0, 0.0), (1.0, 0.0)]
    nav = PathLeader(path, Pose2D(0.0, 0.0, 0.0), 0.3, 1.0, 0.4, 0.1)
    assert all(math.dist(a, b) > MIN_PATH_STEP for a, b in zip(nav.path, nav.path[1:], strict=False))
    assert nav.path[0] == (0.0, 0.0) and nav.path[-1] == (1.0, 0.0) and nav.length == pytest.approx(1.0, abs=1e-8)
    for _ in range(10):
        nav.advance(0.02)
    assert math.isfinite(nav.progress) and nav.progress > 0


DEG = math.pi / 180


def _leader(**leader) -> VirtualLeader:
    """The virtual leader of a map-free scenario, built as csmc.runner.run builds it."""
    sc = parse_scenario({"name": "leader-unit", "leader": leader}, "<leader>")
    return VirtualLeader(sc, sc.build_formation(), leader_path(sc))


def _run_to_goal(nav, max_ticks: int, dt: float = 0.02) -> list[tuple[float, float, float, bool]]:
    """Advance the path follower until it reaches its goal; (x, y, theta, reached) after each tick."""
    trace = []
    for _ in range(max_ticks):
        nav.advance(dt)
        trace.append((nav.pose.x, nav.pose.y, nav.pose.theta, nav.reached))
        if nav.reached:
            break
    return trace


def test_progress_never_decreases_when_the_leader_is_pushed_back():
    nav = _leader(start=[0, 0, 0], waypoints=[[4, 0]]).nav
    for _ in range(50):
        nav.advance(0.02)
    held = nav.progress
    assert held == pytest.approx(nav.pose.x) and held > 0.25  # on the path, its progress is its x
    for _ in range(10):  # pushed 0.2 m back along the path (the leader APF can do this)
        nav.advance(0.02, Twist2D(-1.0, 0.0, 0.0))
        assert nav.progress == held
    assert nav.pose.x == pytest.approx(held - 0.2)
    for _ in range(20):  # forward again: progress moves on once the leader is past it
        nav.advance(0.02, Twist2D(1.0, 0.0, 0.0))
    assert nav.progress == pytest.approx(held + 0.2)


def test_a_path_passing_by_its_goal_is_followed_to_its_end():
    """The path runs within goal tolerance (0.05 m) of its goal at arc length 2 of 5.95: no stop there."""
    nav = _leader(start=[0, 0, 0], waypoints=[[3, 0], [3, 1], [2, 1], [2, 0.05]]).nav
    trace = _run_to_goal(nav, 2000)
    assert nav.reached
    first_leg = [r for x, y, _, r in trace if abs(x - 2.0) < 0.05 and abs(y) < 0.02]
    assert first_leg and not any(first_leg)  # it passed by the goal on the first leg, still going
    assert max(x for x, *_ in trace) > 2.9 and max(y for _, y, *_ in trace) > 0.9  # round the loop
    assert math.dist((nav.pose.x, nav.pose.y), (2.0, 0.05)) < 0.1
    assert nav.progress >= nav.length - 0.4


def test_a_leader_facing_away_turns_at_the_max_rate_toward_its_path_and_reaches_the_goal():
    nav = _leader(start=[0, 0, 150], waypoints=[[4, 0]]).nav
    # alpha = -150 deg to the lookahead point: turn factor 0, so v = 0.2 v_max and omega = -max rate (clockwise)
    assert nav.velocity.vx == pytest.approx(0.2 * 0.3)
    assert nav.velocity.omega == pytest.approx(-45 * DEG)
    for k in range(1, 51):  # the first second: still facing away, turning at the limit the shorter way
        nav.advance(0.02)
        assert nav.velocity.omega == pytest.approx(-45 * DEG)
        assert nav.pose.theta == pytest.approx((150 - 45 * 0.02 * k) * DEG)
    trace = _run_to_goal(nav, 1500)
    assert nav.reached and len(trace) < 1500
    assert math.dist((nav.pose.x, nav.pose.y), (4.0, 0.0)) < 0.1
    assert abs(nav.pose.theta) < 10 * DEG


def test_speed_law_near_the_goal():
    """v = v_max min(1, d / (2 L) + 0.1) (0.2 + 0.8 max(cos alpha, 0)), omega = 2 v sin(alpha) / L, clamped."""
    nav = _leader(start=[0, 0, 0], waypoints=[[0.5, 0]]).nav
    assert nav.velocity.vx == pytest.approx(0.3 * (0.5 / 0.8 + 0.1))  # 0.2175
    checked = 0
    while not nav.reached and checked < 200:
        d = 0.5 - nav.pose.x
        assert nav.velocity.vx == pytest.approx(0.3 * min(1.0, d / 0.8 + 0.1))
        assert nav.velocity.omega == 0.0 and nav.pose.y == 0.0
        nav.advance(0.02)
        checked += 1
    assert nav.reached and checked > 20
    assert 0.4 < nav.pose.x < 0.5 and nav.velocity == Twist2D()
    far = _leader(start=[0, 0, 60], waypoints=[[4, 0]]).nav  # alpha = -60 deg: turn factor 0.5
    assert far.velocity.vx == pytest.approx(0.3 * (0.2 + 0.8 * 0.5))  # 0.18
    assert far.velocity.omega == pytest.approx(2 * 0.18 * math.sin(-60 * DEG) / 0.4)  # -0.779, within 0.785


def _wall_on_the_left(stamp: float, y: float = 0.4) -> LaserScan:
    """A 360-beam scan from the leader's position of a wall y metres to its left."""
    inc = 2 * math.pi / 360
    a = -math.pi + inc * np.arange(360)
    sin = np.sin(a)
    ranges = np.full(360, np.inf)
    ranges[sin > 0.06] = y / sin[sin > 0.06]
    return LaserScan(stamp, "lidar", -math.pi, inc, 0.05, 8.0, ranges)


def _one_robot_at(pose: Pose2D, t: float, scan: LaserScan | None) -> list[RobotState]:
    return [RobotState("follower0", t, pose, Twist2D(), scan)]


def test_a_leader_that_has_arrived_stays_still_next_to_a_wall():
    leader = _leader(start=[0, 0, 0], waypoints=[[0.5, 0]])
    lead = leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, _wall_on_the_left(0.0)), 0.02)
    assert leader.fresh and lead.velocity.vy < -0.05  # the wall pushes a moving leader away (to the right)
    leader = _leader(start=[0, 0, 0], waypoints=[[0.5, 0]])
    t = 0.0
    for _ in range(200):  # no scans on the way
        leader.update(t, _one_robot_at(leader.nav.pose, t, None), 0.02)
        if leader.reached:
            break
        leader.advance(0.02)
        t += 0.02
    assert leader.reached and 0.4 < leader.nav.pose.x < 0.5
    arrived = leader.nav.pose
    for _ in range(5):
        t += 0.02
        lead = leader.update(t, _one_robot_at(arrived, t, _wall_on_the_left(t)), 0.02)
        assert leader.fresh and leader.fused is not None
        assert lead.velocity == Twist2D() and leader.velocity == Twist2D()
        leader.advance(0.02)
        assert leader.nav.pose == arrived and leader.reached


def test_progress_finds_the_leader_up_to_two_lookaheads_ahead():
    """On a polyline of 0.1 m steps, a leader moved 0.6 m in one update (lookahead 0.4) is found where it is;
    one moved 1.0 m is found at most 2 lookaheads (0.8 m) ahead of its last progress."""
    waypoints = [[0.1 * i, 0] for i in range(1, 21)]
    nav = _leader(start=[0, 0, 0], waypoints=waypoints).nav
    nav.advance(1.0, Twist2D(0.6, 0.0, 0.0))
    assert nav.progress == pytest.approx(0.6)
    nav = _leader(start=[0, 0, 0], waypoints=waypoints).nav
    nav.advance(1.0, Twist2D(1.0, 0.0, 0.0))
    assert nav.progress == pytest.approx(0.8)


def test_a_leader_pushed_past_the_end_of_its_path_still_projects_and_comes_back():
    """Progress at the path's length, the leader off to the side: the projection uses the last segment
    (it read past the last point, an IndexError that ended the run) and the leader turns back to the goal."""
    nav = PathLeader([(0.0, 0.0), (0.5, 0.0)], Pose2D(0.0, 0.0, 0.0), 0.3, 0.785, 0.4, 0.1)
    nav.advance(1.0, Twist2D(0.6, 0.2, 0.0))  # pushed past the end and 0.22 m aside: not yet reached
    assert nav.progress == pytest.approx(nav.length) and not nav.reached
    for _ in range(1500):
        nav.advance(0.02)
        if nav.reached:
            break
    assert nav.reached and math.dist(nav.pose.as_tuple()[:2], (0.5, 0.0)) < 0.1


def test_a_run_whose_leader_is_pushed_past_its_goal_ends():
    from csmc.runner import run

    walls = [{"from": [2.8, 0.45], "to": [5.8, 0.45]}, {"from": [5.0, -2], "to": [5.0, 2]}]
    sc = parse_scenario(
        {
            "name": "goal-by-wall",
            "duration": 40,
            "map": {"bounds": [[-2, -4], [8, 4]], "walls": walls},
            "leader": {"start": [0, 0, 0], "waypoints": [[4, 0]]},
        }
    )
    result = run(sc, "kinematic")
    assert result.metrics.success and result.metrics.collisions == 0


def test_progress_finds_the_leader_on_the_last_segment_too():
    """Two 0.5 m segments: a leader moved 0.7 m in one update is on the last one, within 2 lookaheads (0.8 m)."""
    nav = PathLeader([(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)], Pose2D(0.0, 0.0, 0.0), 0.3, 0.785, 0.4, 0.1)
    nav.advance(1.0, Twist2D(0.7, 0.0, 0.0))
    assert nav.progress == pytest.approx(0.7) and not nav.reached


@pytest.mark.parametrize("heading_deg", [60.0, -60.0])
def test_the_turn_rate_is_clamped_either_way(heading_deg):
    """alpha = -+60 deg asks for 2 v sin(alpha) / L = -+0.78 rad/s; a 0.1 rad/s leader turns at -+0.1."""
    nav = PathLeader([(0.0, 0.0), (4.0, 0.0)], Pose2D(0.0, 0.0, math.radians(heading_deg)), 0.3, 0.1, 0.4, 0.1)
    assert nav.velocity.omega == pytest.approx(-math.copysign(0.1, heading_deg))


def test_the_heading_stays_wrapped_as_the_leader_turns_through_pi():
    """DESIGN's convention, angles in (-pi, pi]: 3.1 rad turned by 0.1 rad is 3.2 - 2 pi."""
    nav = PathLeader([(0.0, 0.0), (-4.0, 0.0)], Pose2D(0.0, 0.0, 3.1), 0.3, 0.785, 0.4, 0.1)
    nav.advance(1.0, Twist2D(0.0, 0.0, 0.1))
    assert nav.pose.theta == pytest.approx(3.2 - 2 * math.pi)


def test_a_leader_that_is_not_obstacle_aware_keeps_s_max_and_ignores_walls():
    """obstacle_aware: false is the ablation without scaling or APF: s = s_max, s_dot = 0, v = v_nav."""
    sc = parse_scenario(
        {
            "name": "no-obstacles",
            "obstacle_aware": False,
            "scaling": {"s_min": 0.6, "s_max": 0.9},
            "leader": {"start": [0, 0, 0], "waypoints": [[4, 0]]},
        },
        "<leader>",
    )
    leader = VirtualLeader(sc, sc.build_formation(), leader_path(sc))
    lead = leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, _wall_on_the_left(0.0)), 0.02)
    assert (lead.scale, lead.scale_rate) == (0.9, 0.0)
    assert lead.velocity == leader.nav.velocity and lead.velocity.vy == 0.0


def test_a_scan_already_fused_is_not_fresh_again():
    """The same scan stamp on the next tick is no new scan: nothing is fused again."""
    leader = _leader(start=[0, 0, 0], waypoints=[[4, 0]])
    scan = _wall_on_the_left(0.0)
    leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, scan), 0.02)
    fused = leader.fused
    assert leader.fresh and fused is not None
    leader.update(0.02, _one_robot_at(leader.nav.pose, 0.02, scan), 0.02)
    assert not leader.fresh and leader.fused is fused


def test_the_leader_moves_with_the_corrected_velocity_it_broadcast():
    """Fig. 5: the leader moves with v_nav + Delta v, so a wall on its left moves it right, as it told followers."""
    leader = _leader(start=[0, 0, 0], waypoints=[[4, 0]])
    lead = leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, _wall_on_the_left(0.0)), 0.02)
    assert lead.velocity.vy < -0.05 and lead.velocity.omega == 0.0
    leader.advance(0.02)
    assert leader.nav.pose.x == pytest.approx(lead.velocity.vx * 0.02)
    assert leader.nav.pose.y == pytest.approx(lead.velocity.vy * 0.02)


@pytest.mark.parametrize("path", [[(0.0, 0.0), (4.0, 0.0)], [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (4.0, 0.0)]])
def test_a_leader_moved_beyond_the_window_is_found_at_its_end_and_drives_on(path):
    """Moved 1.0 m along its path in one update (lookahead 0.4 m): progress is the window's end, 0.8 m, also where
    no segment ends there. On one 4 m segment the projection (1.0 m) was dropped for lying beyond the window and
    progress stayed at 0 (0.5 m on 0.5 m segments): the target fell behind the leader and it turned round."""
    nav = PathLeader(path, Pose2D(0.0, 0.0, 0.0), 0.3, 0.785, 0.4, 0.1)
    nav.advance(1.0, Twist2D(1.0, 0.0, 0.0))
    assert nav.progress == pytest.approx(0.8)
    assert nav.velocity.omega == pytest.approx(0.0, abs=1e-12) and nav.velocity.vx == pytest.approx(0.3)


def test_a_leader_that_has_reached_its_goal_stays_there_when_pushed():
    """Reaching the goal is final (the run ends on it): a push afterwards does not set the leader moving again."""
    nav = PathLeader([(0.0, 0.0), (0.5, 0.0)], Pose2D(0.0, 0.0, 0.0), 0.3, 0.785, 0.4, 0.1)
    assert _run_to_goal(nav, 200)[-1][3]
    nav.advance(1.0, Twist2D(0.0, 0.5, 0.0))  # 0.5 m aside, beyond the 0.1 m goal tolerance
    assert nav.reached and nav.velocity == Twist2D()


@pytest.mark.parametrize("key", ["max_speed", "max_turn_rate", "lookahead", "goal_tolerance"])
@pytest.mark.parametrize("value", [0.0, -0.4, math.nan, math.inf])
def test_a_path_follower_limit_that_is_not_a_positive_number_is_refused(key, value):
    """A lookahead of 0 divided by zero in the speed law and NaN gave a NaN velocity; each is named."""
    limits = {"max_speed": 0.3, "max_turn_rate": 0.785, "lookahead": 0.4, "goal_tolerance": 0.1, key: value}
    with pytest.raises(ValueError, match=rf"leader {key}: expected a finite number > 0, got {value!r}"):
        PathLeader([(0.0, 0.0), (4.0, 0.0)], Pose2D(0.0, 0.0, 0.0), **limits)


def test_the_apf_correction_is_scaled_by_s():
    """Delta v = s f_r (IV-C.3): at s = 0.5 the wall's push is half the push at s = 1. Near the goal (v_nav 0.2175
    m/s) v_nav + Delta v stays below the 0.3 m/s limit, so the broadcast minus v_nav is Delta v itself."""
    pushes = []
    for s in (0.5, 1.0):
        sc = parse_scenario(
            {
                "name": "apf-s",
                "scaling": {"s_min": s, "s_max": s},
                "leader": {"start": [0, 0, 0], "waypoints": [[0.5, 0]]},
            }
        )
        leader = VirtualLeader(sc, sc.build_formation(), leader_path(sc))
        lead = leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, _wall_on_the_left(0.0)), 0.02)
        assert lead.scale == s and math.hypot(lead.velocity.vx, lead.velocity.vy) < 0.3
        pushes.append(np.subtract(lead.velocity.as_tuple(), leader.nav.velocity.as_tuple()))
    assert pushes[1][1] < -0.05  # away from the wall on the left
    np.testing.assert_allclose(pushes[0], 0.5 * pushes[1], atol=1e-15)


def test_the_corrected_velocity_keeps_the_leaders_speed_limit():
    """corrected_navigation keeps leader.max_speed (0.3 m/s here), not the followers' robot.max_speed (0.6 m/s)."""
    leader = _leader(start=[0, 0, 0], waypoints=[[4, 0]])
    lead = leader.update(0.0, _one_robot_at(leader.nav.pose, 0.0, _wall_on_the_left(0.0)), 0.02)
    assert leader.nav.velocity.vx == pytest.approx(0.3) and lead.velocity.vy < -0.05
    assert math.hypot(lead.velocity.vx, lead.velocity.vy) == pytest.approx(0.3)


def test_sector_scaling_uses_the_slots_of_the_time_and_holds_its_target_between_scans():
    """Sector mode (Eq. 28 over the followers' directions): a column of two (slots ahead and behind, sectors of
    asin(0.15 / (0.6 x 0.6)) = 24.6 deg, no margin) sees a wall 0.7 m to the left no nearer than 0.7 / sin(24.6 deg)
    = 1.68 m: s = (1.68 - 0.25 - 0.15) / 0.6 > 1, so s_max. Switched at t = 1 to a line of two, the slot on the left
    sees it at 0.7 m: s = 0.5, so s_min 0.6. Between LiDAR ticks the target is held, whatever the slots do."""
    sc = parse_scenario(
        {
            "name": "sector-switch",
            "formation": {
                "shape": "column",
                "count": 2,
                "radius": 0.6,
                "switch": {"to": {"shape": "line", "count": 2, "radius": 0.6}, "at": 1.0, "duration": 0.0},
            },
            "scaling": {"s_min": 0.6, "s_max": 1.0, "mode": "sector", "sector_margin_deg": 0.0},
            "leader": {"start": [0, 0, 0], "waypoints": [[4, 0]]},
        },
        "<leader>",
    )
    leader = VirtualLeader(sc, sc.build_formation(), leader_path(sc))
    pose = leader.nav.pose
    scan = _wall_on_the_left(0.5, 0.7)
    leader.update(0.5, _one_robot_at(pose, 0.5, scan), 0.02)
    assert leader.fresh and leader.scaling.target == 1.0  # the column's sectors miss the wall
    leader.update(1.5, _one_robot_at(pose, 1.5, scan), 0.02)  # the line's slots now, but no new scan
    assert not leader.fresh and leader.scaling.target == 1.0
    leader.update(1.6, _one_robot_at(pose, 1.6, _wall_on_the_left(1.6, 0.7)), 0.02)
    assert leader.fresh and leader.scaling.target == 0.6  # the line's left slot faces the wall
