"""APF: follower repulsion ~ 1/d^2 inside d_safe, modulated by s, within limits; the leader's Delta v."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmc.controllers.base import CommandLimits
from csmc.perception.apf import (
    LEADER_APF,
    RepulsionConfig,
    adjust_follower,
    corrected_navigation,
    leader_correction,
    repulsion,
)
from csmc.types import LaserScan, Pose2D, Twist2D

N = 360
INC = 2 * math.pi / N


def scan_of(ranges: np.ndarray, frame: str = "lidar") -> LaserScan:
    return LaserScan(0.0, frame, -math.pi, INC, 0.05, 8.0, np.asarray(ranges, dtype=float))


def single(angle: float, r: float) -> LaserScan:
    """One return at `angle` (rad, body frame), nothing else."""
    ranges = np.full(N, np.inf)
    ranges[int(round((angle + math.pi) / INC)) % N] = r
    return scan_of(ranges)


def wall(side: float, distance: float) -> LaserScan:
    """A straight wall parallel to x at y = side * distance."""
    a = -math.pi + INC * np.arange(N)
    with np.errstate(divide="ignore"):
        d = distance / (side * np.sin(a))
    return scan_of(np.where((d > 0) & (d < 8), d, np.inf))


CFG = RepulsionConfig(d_safe=0.3, gain=0.003, body_radius=0.15, d_floor=0.02, max_force=0.6)


def test_no_obstacle_inside_d_safe_leaves_the_command_unchanged():
    u = Twist2D(0.2, -0.1, 0.3)
    assert adjust_follower(u, single(0.0, 0.15 + 0.31), 1.0, 0.6, CFG) == u
    assert adjust_follower(u, None, 1.0, 0.6, CFG) == u


def test_repulsion_points_away_and_grows_as_one_over_d_squared():
    fx, fy = repulsion(single(math.pi / 2, 0.15 + 0.1), CFG)  # obstacle on the left, 0.1 m clearance
    assert fx == pytest.approx(0.0, abs=1e-12) and fy < 0
    for d in (0.01, 0.05, 0.1, 0.2, 0.29):
        _, fy = repulsion(single(math.pi / 2, 0.15 + d), CFG)
        assert -fy == pytest.approx(min(0.003 * (1 / d**2 - 1 / 0.3**2), 0.6))  # capped at max_force
    f_far = -repulsion(single(math.pi / 2, 0.15 + 0.2), CFG)[1]
    f_near = -repulsion(single(math.pi / 2, 0.15 + 0.1), CFG)[1]
    assert f_near > 3 * f_far


def test_the_push_is_weaker_when_the_formation_is_smaller():
    u = Twist2D(0.1, 0.0, 0.0)
    scan = single(0.0, 0.15 + 0.12)
    full = adjust_follower(u, scan, 1.0, 0.6, CFG)
    small = adjust_follower(u, scan, 0.6, 0.6, CFG)
    assert full.vx < small.vx < u.vx
    assert (u.vx - small.vx) == pytest.approx(0.6 * (u.vx - full.vx))


def test_walls_on_both_sides_cancel_sideways():
    both = np.minimum(wall(1, 0.35).ranges, wall(-1, 0.35).ranges)
    fx, fy = repulsion(scan_of(both), CFG)
    assert abs(fy) < 1e-9 and abs(fx) < 1e-9
    _, fy_left = repulsion(wall(1, 0.35), CFG)
    assert fy_left < 0


def test_speed_and_wheel_limits_hold_and_omega_is_kept():
    limits = CommandLimits(max_speed=0.5, max_omega=1.0, max_wheel_speed=12.0)
    u = Twist2D(0.0, -0.5, 0.4)  # full speed to the right, obstacle on the left pushes further right
    out = adjust_follower(u, single(math.pi / 2, 0.17), 1.0, limits, CFG)
    assert math.hypot(out.vx, out.vy) <= 0.5 + 1e-12
    assert max(abs(w) for w in limits.geometry.inverse(out)) <= 12.0 + 1e-9
    speed_only = adjust_follower(Twist2D(0.0, 0.0, 0.4), single(math.pi / 2, 0.17), 1.0, 0.3, CFG)
    assert math.hypot(speed_only.vx, speed_only.vy) == pytest.approx(0.3)
    assert speed_only.omega == 0.4


def test_the_scan_is_read_in_the_body_frame_through_the_sensor_mount():
    backwards = RepulsionConfig(d_safe=0.3, gain=0.003, body_radius=0.15, sensor_offset=Pose2D(0.0, 0.0, math.pi))
    fx, fy = repulsion(single(0.0, 0.25), backwards)  # "ahead" of a backwards LiDAR is behind the robot
    assert fx > 0 and abs(fy) < 1e-9


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(0.0, 10.0) | st.just(math.inf) | st.just(math.nan), min_size=N, max_size=N),
    st.tuples(*(st.floats(-5, 5),) * 3),
    st.floats(0.0, 2.0),
)
def test_never_nan_and_always_within_limits(ranges, u, s):
    limits = CommandLimits(max_speed=0.6, max_omega=2.0, max_wheel_speed=20.0)
    out = adjust_follower(Twist2D(*u), scan_of(np.array(ranges)), s, limits, CFG)
    assert out.is_finite()
    assert math.hypot(out.vx, out.vy) <= 0.6 + 1e-9 and abs(out.omega) <= 2.0 + 1e-12


def test_a_non_finite_command_becomes_a_stop_and_a_bad_scale_is_refused():
    assert adjust_follower(Twist2D(math.nan, 0.0, 0.0), None, 1.0, 0.6, CFG) == Twist2D()
    with pytest.raises(ValueError, match="scale s >= 0"):
        adjust_follower(Twist2D(), None, -0.1, 0.6, CFG)
    with pytest.raises(ValueError, match="d_floor < d_safe"):
        RepulsionConfig(d_safe=0.1, d_floor=0.2)


def test_leader_moves_away_from_the_nearer_wall_scaled_by_s():
    left_near = np.minimum(wall(1, 0.5).ranges, wall(-1, 0.9).ranges)
    fused = scan_of(left_near, "leader")
    full = leader_correction(fused, 1.0)
    small = leader_correction(fused, 0.6)
    assert full.vy < 0 and abs(full.vx) < 1e-9 and full.omega == 0.0
    assert small.vy == pytest.approx(0.6 * full.vy)
    assert math.hypot(full.vx, full.vy) <= LEADER_APF.max_force + 1e-12
    centred = scan_of(np.minimum(wall(1, 0.7).ranges, wall(-1, 0.7).ranges), "leader")
    assert abs(leader_correction(centred, 1.0).vy) < 1e-9


def test_leader_velocity_keeps_its_speed_limit():
    v = corrected_navigation(Twist2D(0.3, 0.0, 0.2), Twist2D(0.0, -0.1, 0.0), 0.3)
    assert math.hypot(v.vx, v.vy) == pytest.approx(0.3) and v.vy < 0 and v.omega == 0.2
    assert corrected_navigation(Twist2D(0.2, 0.0, 0.0), Twist2D(0.0, 0.05, 0.0), 0.3) == Twist2D(0.2, 0.05, 0.0)
    with pytest.raises(ValueError, match="finite velocities"):
        corrected_navigation(Twist2D(math.inf, 0.0, 0.0), Twist2D(), 0.3)


def test_repulsion_cache_matches_adjust_follower_and_reuses_the_force_per_scan(monkeypatch):
    from csmc.perception import RepulsionCache, push
    from csmc.perception import apf as apf_mod

    ranges = np.full(360, np.inf)
    ranges[170:190] = 0.3  # beams around 0 rad: a wall just ahead, within d_safe
    scan = LaserScan(0.0, "lidar", -np.pi, 2 * np.pi / 360, 0.05, 8.0, ranges)
    calls = []
    real = apf_mod.repulsion
    monkeypatch.setattr(apf_mod, "repulsion", lambda *a: calls.append(1) or real(*a))
    cache = RepulsionCache(CFG)
    u = Twist2D(0.1, 0.0, 0.2)
    first = push(u, cache.force(scan), 0.8, 0.6)
    assert first == adjust_follower(u, scan, 0.8, 0.6, CFG) and first.vx < u.vx  # pushed back
    calls.clear()
    for s in (0.6, 0.7, 0.9):
        assert push(u, cache.force(scan), s, 0.6) == adjust_follower(u, scan, s, 0.6, CFG)
    assert len(calls) == 3  # only adjust_follower recomputed f_r; the cache did not
    fresh = LaserScan(0.1, "lidar", -np.pi, 2 * np.pi / 360, 0.05, 8.0, np.full(360, np.inf))
    assert cache.force(fresh) == (0.0, 0.0)  # a new scan object is a new force


def test_the_nearest_return_sets_the_magnitude_and_all_returns_the_direction():
    """|f_r| from the smallest clearance (1/d^2 - 1/d_safe^2 at its largest); the direction a weighted mean."""
    near, far = 0.15 + 0.1, 0.15 + 0.25  # clearances 0.1 and 0.25 m, both inside d_safe = 0.3
    ranges = np.full(N, np.inf)
    ranges[N // 2], ranges[N // 4] = near, far  # ahead (angle 0) and to the right (-90 degrees)
    fx, fy = repulsion(scan_of(ranges), CFG)
    w_near, w_far = 1 / 0.1**2 - 1 / 0.3**2, 1 / 0.25**2 - 1 / 0.3**2
    assert (fx, fy) == pytest.approx(
        (-CFG.gain * w_near * w_near / (w_near + w_far), CFG.gain * w_near * w_far / (w_near + w_far))
    )


def test_d_floor_must_lie_below_d_safe():
    """At d_floor = d_safe the weight 1/d^2 - 1/d_safe^2 is 0 for every return and the direction 0/0."""
    with pytest.raises(ValueError, match=r"expected d_floor < d_safe, got 0.3 >= 0.3"):
        RepulsionConfig(d_safe=0.3, gain=0.003, body_radius=0.15, d_floor=0.3, max_force=0.6)


def test_a_return_exactly_at_d_safe_exerts_no_force():
    """The field 1/d^2 - 1/d_safe^2 reaches 0 at d_safe: a return there pushes nothing (and is no 0/0)."""
    cfg = RepulsionConfig(d_safe=0.5, gain=0.003, body_radius=0.25)
    assert repulsion(single(0.0, 0.75), cfg) == (0.0, 0.0)


def test_a_return_at_the_body_centre_has_no_direction_and_pushes_nothing():
    """A LiDAR 0.1 m behind the centre reading 0.1 m ahead hits the centre: no away direction, no NaN command."""
    cfg = RepulsionConfig(sensor_offset=Pose2D(-0.1, 0.0, 0.0))
    centre = LaserScan(0.0, "lidar", 0.0, INC, 0.05, 8.0, np.array([0.1]))
    assert repulsion(centre, cfg) == (0.0, 0.0)


@pytest.mark.parametrize("r", [0.15, 0.06])
def test_a_return_on_or_inside_the_body_pushes_at_the_cap(r):
    """Clearance 0 (contact) or below (0.09 m inside the body) is floored at d_floor: the strongest push, away."""
    fx, fy = repulsion(single(0.0, r), CFG)
    assert fx == pytest.approx(-CFG.max_force) and fy == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, N - 1), st.floats(0.16, 0.44), st.floats(0.0, 2.0))
def test_the_push_is_away_from_the_return_and_scales_with_s_in_every_direction(k, r, s):
    """IV-C.3: f_r points away from the obstacle, and the follower's push and the leader's Delta v are s f_r."""
    ranges = np.full(N, np.inf)
    ranges[k] = r
    scan = scan_of(ranges)
    u = Twist2D(0.05, -0.02, 0.1)  # far inside the limit: no clamping
    full = adjust_follower(u, scan, 1.0, 10.0, CFG)
    fx, fy = full.vx - u.vx, full.vy - u.vy
    a = -math.pi + INC * k  # the return's bearing
    assert fx * math.cos(a) + fy * math.sin(a) < 0  # away from it
    assert fx * math.sin(a) - fy * math.cos(a) == pytest.approx(0.0, abs=1e-12)  # along the line to it
    scaled = adjust_follower(u, scan, s, 10.0, CFG)
    assert (scaled.vx, scaled.vy, scaled.omega) == pytest.approx((u.vx + s * fx, u.vy + s * fy, u.omega), abs=1e-12)
    leader = scan_of(ranges, "leader")
    one, dv = leader_correction(leader, 1.0), leader_correction(leader, s)
    assert (dv.vx, dv.vy, dv.omega) == pytest.approx((s * one.vx, s * one.vy, 0.0), abs=1e-12)


def test_the_leader_correction_adds_to_navigation_along_both_axes():
    """Below the speed limit v_nav + Delta v is the plain sum: a correction from ahead slows the leader too."""
    v = corrected_navigation(Twist2D(0.25, 0.0, 0.1), Twist2D(-0.125, 0.0625, 0.0), 0.3)
    assert v == Twist2D(0.125, 0.0625, 0.1)


def test_the_virtual_leader_is_a_point_so_its_clearance_is_the_range():
    """LEADER_APF acts on the fused ranges themselves: the virtual leader has no body, the scale keeps the robots'."""
    d = 0.8
    dv = leader_correction(scan_of(single(0.0, d).ranges, "leader"), 1.0)
    push = min(LEADER_APF.gain * (1 / d**2 - 1 / LEADER_APF.d_safe**2), LEADER_APF.max_force)
    assert dv.vx == pytest.approx(-push) and dv.vy == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("clearance", "documented"), [(0.1, 0.27), (0.2, 0.04)])
def test_the_default_field_pushes_as_docs_perception_says(clearance, documented):
    """docs/perception.md's figures for the defaults: 0.27 m/s at 0.1 m of clearance, 0.04 m/s at 0.2 m."""
    c = RepulsionConfig()
    fx, fy = repulsion(single(0.0, c.body_radius + clearance), c)
    assert math.hypot(fx, fy) == pytest.approx(documented, abs=0.005)
    assert fx < 0 and abs(fy) < 1e-12  # away from the return ahead


def test_the_default_field_is_silent_between_triangle_neighbours_at_s_min():
    """Followers of the default triangle (R 0.6 m) at s_min 0.6, seen as discs of their footprint, push nothing."""
    c = RepulsionConfig()
    side = 0.6 * 0.6 * math.sqrt(3)  # centre distance of two slots at s_min
    ranges = np.full(N, np.inf)
    for bearing in (math.radians(150), math.radians(-150)):  # the other two, from the front slot
        ranges[int(round((bearing + math.pi) / INC)) % N] = side - c.body_radius  # their footprints' near edge
    assert side - 2 * c.body_radius > c.d_safe
    assert repulsion(scan_of(ranges), c) == (0.0, 0.0)


def test_the_leader_field_is_the_documented_one():
    """LEADER_APF: d_safe 1.0 m from the leader's centre, gain 0.02, max_force 0.1 m/s (docs/perception.md)."""
    for d, push in ((0.5, 0.02 * (1 / 0.25 - 1)), (0.9, 0.02 * (1 / 0.81 - 1)), (0.2, 0.1), (1.0, 0.0)):
        dv = leader_correction(scan_of(single(0.0, d).ranges, "leader"), 1.0)
        assert dv.vx == pytest.approx(-push) and dv.vy == pytest.approx(0.0, abs=1e-12)


def test_the_default_follower_field_is_the_documented_one():
    """RepulsionConfig(): a 0.15 m body, d_safe 0.3, gain 0.003, max_force 0.6, read off the raw ranges."""
    c = RepulsionConfig()
    for r, push in ((0.25, 0.003 * (1 / 0.1**2 - 1 / 0.3**2)), (0.44, 0.003 * (1 / 0.29**2 - 1 / 0.3**2))):
        fx, _ = repulsion(single(0.0, r), c)
        assert -fx == pytest.approx(push)
    assert repulsion(single(0.0, 0.45), c) == (0.0, 0.0)
    assert repulsion(single(0.0, 0.15), c)[0] == pytest.approx(-0.6)  # contact: the cap


def test_a_minus_inf_beam_pushes_as_a_return_at_range_min():
    """REP-117: -inf is a surface nearer than range_min, so it pushes as hard as a return there; +inf pushes nothing."""
    ranges = np.full(N, np.inf)
    ranges[N // 2] = -np.inf  # straight ahead
    scan = scan_of(ranges)
    assert repulsion(scan, CFG) == pytest.approx(repulsion(single(0.0, scan.range_min), CFG))
    assert repulsion(scan, CFG)[0] < 0


@pytest.mark.parametrize("limit", [math.inf, math.nan, 0.0, -0.3])
def test_a_speed_limit_that_is_not_a_positive_finite_speed_is_refused(limit):
    with pytest.raises(ValueError, match="expected a positive max speed in m/s"):
        adjust_follower(Twist2D(0.1, 0.0, 0.0), single(0.0, 0.2), 1.0, limit, CFG)
    with pytest.raises(ValueError, match="expected a positive max speed in m/s"):
        corrected_navigation(Twist2D(0.1, 0.0, 0.0), Twist2D(), limit)


@pytest.mark.parametrize("s", [math.inf, math.nan, -0.1])
def test_a_bad_scale_is_refused_by_the_follower_and_the_leader_alike(s):
    """An infinite s times a zero force is NaN; a negative one would pull towards the walls."""
    with pytest.raises(ValueError, match=r"expected a formation scale s >= 0, got"):
        adjust_follower(Twist2D(), single(0.0, 0.2), s, 0.6, CFG)
    with pytest.raises(ValueError, match=r"expected a formation scale s >= 0, got"):
        leader_correction(scan_of(single(0.0, 0.5).ranges, "leader"), s)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("d_floor", 0.0),
        ("d_floor", math.nan),
        ("gain", math.inf),
        ("body_radius", math.nan),
        ("body_radius", math.inf),
        ("body_radius", -0.1),
    ],
)
def test_a_bad_field_parameter_is_refused_naming_it(key, value):
    """d_floor 0 lets 1/d^2 reach inf on contact, NaN makes every force NaN or silently zero, an infinite body
    puts every return in contact."""
    with pytest.raises(ValueError, match=rf"RepulsionConfig\.{key}: expected .* got {value!r}"):
        RepulsionConfig(**{key: value})


def test_the_cache_gives_no_force_for_no_scan_even_after_a_scan_as_adjust_follower_does():
    from csmc.perception import RepulsionCache

    cache = RepulsionCache(CFG)
    assert cache.force(single(0.0, 0.2))[0] < 0
    assert cache.force(None) == repulsion(None, CFG) == (0.0, 0.0)


def test_corrected_navigation_keeps_the_navigation_yaw_rate_whatever_delta_v_carries():
    """Delta v is a translation (IV-C.3); omega is navigation's, as the docstring says."""
    v = corrected_navigation(Twist2D(0.1, 0.0, 0.2), Twist2D(0.0, 0.05, 0.5), 0.3)
    assert v == Twist2D(0.1, 0.05, 0.2)


def test_the_names_docs_perception_imports_are_the_packages_public_api():
    """The import block at the top of docs/perception.md works, and each name is in csmc.perception.__all__."""
    import pathlib
    import re

    import csmc.perception

    doc = (pathlib.Path(__file__).parents[1] / "docs" / "perception.md").read_text()
    block = re.search(r"from csmc\.perception import \(([^)]*)\)", doc)
    names = re.findall(r"\w+", block.group(1))
    assert len(names) >= 8
    for name in names:
        assert name in csmc.perception.__all__ and callable(getattr(csmc.perception, name))


def test_a_sensor_offset_that_is_not_finite_is_refused():
    """A NaN LiDAR mount would make every return NaN and the field silent next to a wall."""
    with pytest.raises(ValueError, match=r"RepulsionConfig\.sensor_offset: expected a finite pose, got Pose2D\("):
        RepulsionConfig(sensor_offset=Pose2D(0.0, math.nan, 0.0))
