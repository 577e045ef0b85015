"""Eq. 30-36 on analytic trajectories, computed independently of csmc.metrics."""

import json
import math
import re
import warnings
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from csmc.metrics import collision_events, compute, series
from csmc.scenario import RobotSpec

T = 50
TRI = np.array([[0.6, 0.0], [-0.3, 0.5196152422706632], [-0.3, -0.5196152422706632]])


def _targets():
    t = np.linspace(0, 5, T)[:, None, None]
    xy = TRI[None] + np.concatenate((0.2 * t, 0.1 * t), axis=-1)
    theta = np.full((T, 3, 1), 0.25)
    return np.concatenate((xy, theta), axis=-1)


def test_perfect_tracking_gives_zeros():
    tg = _targets()
    m = compute(tg, tg)
    for key in ("rmse_dist", "rmse_rad", "rmse_sigma_scale", "rmse_sigma_circ", "j_track", "j_cons", "j_overall"):
        assert getattr(m, key) == pytest.approx(0.0, abs=1e-7), key


def test_uniformly_too_large_formation():
    tg = _targets()
    centre = tg[:, :, :2].mean(axis=1, keepdims=True)
    poses = tg.copy()
    poses[..., :2] = centre + 1.1 * (tg[..., :2] - centre)
    m = compute(poses, tg)
    assert m.rmse_sigma_scale == pytest.approx(0.0, abs=1e-12)
    assert m.rmse_dist == pytest.approx(0.06)  # each robot is 0.1 * 0.6 m off its slot
    assert m.j_track == pytest.approx(0.8 * 0.06)


def test_single_known_offset_by_hand():
    tg = _targets()
    poses = tg.copy()
    poses[:, 0, 0] += 0.1  # robot 0 is 0.1 m ahead in x
    poses[:, 2, 2] += 0.3  # robot 2 is turned by 0.3 rad
    m = compute(poses, tg)
    t01 = math.hypot(0.9, 0.5196152422706632)
    d01 = math.hypot(1.0, 0.5196152422706632)
    ratios = [d01 / t01, d01 / t01, 1.0]
    mean = sum(ratios) / 3
    sig_scale = math.sqrt(sum((r - mean) ** 2 for r in ratios) / 3)
    r_len = abs((2 + complex(math.cos(0.3), math.sin(0.3))) / 3)
    sig_circ = math.sqrt(-2 * math.log(r_len))
    assert m.rmse_dist == pytest.approx(0.1 / 3)
    assert m.rmse_rad == pytest.approx(0.3 / 3)
    assert m.rmse_sigma_scale == pytest.approx(sig_scale)
    assert m.rmse_sigma_circ == pytest.approx(sig_circ)
    j_track = 0.8 * 0.1 / 3 + 0.2 * 0.1
    j_cons = 0.8 * sig_scale + 0.2 * sig_circ
    assert m.j_overall == pytest.approx(0.7 * j_cons + 0.3 * j_track)


def test_rmse_over_samples_of_a_time_varying_error():
    tg = _targets()
    poses = tg.copy()
    err = np.linspace(0, 0.2, T)
    poses[:, :, 1] += err[:, None]
    m = compute(poses, tg)
    assert m.rmse_dist == pytest.approx(math.sqrt(np.mean(err**2)))


@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_heading_error_wraps(a, b):
    tg = _targets()[:2]
    poses = tg.copy()
    tg[..., 2], poses[..., 2] = a, b
    e = abs(math.remainder(a - b, 2 * math.pi))
    assert series(poses, tg).mae_rad[0] == pytest.approx(e, abs=1e-9)


def test_safety_figures():
    tg = _targets()
    poses = tg.copy()
    poses[10:20, 1, :2] = poses[10:20, 0, :2] + [0.2, 0.0]  # robots 0 and 1 overlap for 10 ticks
    cmds = np.zeros((T, 3, 3))
    cmds[1::2, 0, 0] = 0.1  # robot 0 chatters by 0.1 every tick
    m = compute(poses, tg, cmds, robot_radius=0.15)
    assert m.collisions == 1
    assert m.min_robot_distance == pytest.approx(0.2)
    assert m.chattering == pytest.approx(0.1 / 3)
    assert m.control_effort == pytest.approx(0.01 * (T // 2) / T / 3)
    clearance = np.ones((T, 3))
    clearance[5:7, 2] = -0.01
    clearance[30, 2] = -0.02
    m = compute(poses, tg, cmds, clearance=clearance)
    assert m.collisions == 3 and m.min_clearance == pytest.approx(-0.02)


def test_a_lost_pose_neither_splits_a_contact_nor_hides_a_minimum():
    """A NaN sample keeps the pair's last known state; the minima the run cannot give are NaN, like the RMSEs."""
    tg = _targets()
    poses = tg.copy()
    poses[10:20, 1, :2] = poses[10:20, 0, :2] + [0.2, 0.0]  # robots 0 and 1 overlap for 10 ticks
    poses[15, 1] = np.nan  # robot 1's pose is lost in the middle of it
    clearance = np.ones((T, 3))
    clearance[5:9, 2] = -0.01  # robot 2 touches a wall for 4 ticks
    clearance[7, 2] = np.nan
    clearance[15, 1] = np.nan  # the lost pose has no clearance either
    m = compute(poses, tg, clearance=clearance)
    assert m.collisions == 2
    assert math.isnan(m.min_robot_distance) and math.isnan(m.min_clearance)
    assert collision_events(np.array([1, 0, 1], bool), np.array([1, 0, 1], bool)) == 1
    assert collision_events(np.array([1, 0, 0, 1], bool), np.array([1, 1, 0, 1], bool)) == 2  # a known release


def test_collision_events_counts_onsets():
    assert collision_events(np.array([0, 1, 1, 0, 1, 0], bool)) == 2
    assert collision_events(np.array([1, 1, 0], bool)) == 1


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match=r"\(T, N, 3\)"):
        compute(np.zeros((3, 2, 3)), np.zeros((3, 3, 3)))


def test_two_robots_with_one_target_give_no_consistency_and_no_warning():
    """t_ij = 0 (Eq. 32 divides by it): sigma_scale is NaN at those samples, as a metric the data cannot give."""
    tg = _targets()
    tg[:, 1, :2] = tg[:, 0, :2]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = series(tg, tg)
        m = compute(tg, tg)
    assert np.isnan(s.sigma_scale).all() and math.isnan(m.rmse_sigma_scale) and m.rmse_dist == 0.0


def test_footprints_that_just_touch_are_no_collision():
    """Centres exactly 2 r apart, or a clearance of exactly 0: touching is not overlapping (DESIGN: closer than)."""
    poses = np.zeros((4, 2, 3))
    poses[:, 1, 0] = [0.5, 0.3, 0.3, 0.5]  # exactly 2 x 0.15 m for two ticks
    clearance = np.array([[0.1, 0.1], [0.0, 0.1], [0.0, 0.1], [0.1, 0.1]])
    m = compute(poses, poses, robot_radius=0.15, clearance=clearance)
    assert m.collisions == 0 and m.min_robot_distance == 0.3 and m.min_clearance == 0.0
    poses[1:3, 1, 0] = 0.2999
    assert compute(poses, poses, robot_radius=0.15).collisions == 1


def test_sigma_scale_divides_by_the_target_distance_at_each_sample():
    """t_ij is the targets' distance at that sample, scale included: at half scale, robot 0 is 0.1 m out in x."""
    tg = np.zeros((2, 3, 3))
    tg[0, :, :2], tg[1, :, :2] = TRI, 0.5 * TRI
    poses = tg.copy()
    poses[1, 0, 0] += 0.1
    t01 = 0.5 * math.hypot(0.9, 0.5196152422706632)  # pair 0-2 mirrors 0-1; pair 1-2 is untouched
    d01 = math.hypot(0.45 + 0.1, 0.5 * 0.5196152422706632)
    ratios = [d01 / t01, d01 / t01, 1.0]
    mean = sum(ratios) / 3
    s = series(poses, tg)
    assert s.sigma_scale[0] == pytest.approx(0.0, abs=1e-12)
    assert s.sigma_scale[1] == pytest.approx(math.sqrt(sum((r - mean) ** 2 for r in ratios) / 3))


def test_headings_that_cancel_give_a_finite_circular_spread():
    """R = 0 (four headings in opposite pairs) is clipped into (0, 1]: sigma_circ is finite, without a log(0)."""
    th = np.array([0.25, -0.25, math.pi - 0.25, 0.25 - math.pi])  # R is 0, or a rounding error above it
    poses = np.zeros((1, 4, 3))
    poses[0, :, 0], poses[0, :, 2] = np.arange(4), th
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sigma_circ = series(poses, poses).sigma_circ[0]
    assert math.isfinite(sigma_circ) and sigma_circ > math.sqrt(-2 * math.log(1e-14))


def test_a_lone_robot_has_no_edge_to_be_inconsistent():
    """One robot has no pair i < j: sigma_scale is 0, not NaN, so J_cons and J_overall stay numbers."""
    tg = _targets()[:, :1]
    poses = tg.copy()
    poses[..., 0] += 0.1
    m = compute(poses, tg)
    assert m.rmse_sigma_scale == 0.0 and m.rmse_sigma_circ == pytest.approx(0.0, abs=1e-7)
    assert m.j_overall == pytest.approx(0.3 * 0.8 * 0.1, abs=1e-7)
    assert m.min_robot_distance is None and m.collisions == 0


@st.composite
def _runs(draw) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Poses, targets (targets at least 0.4 m apart), body commands and clearances of 2-5 robots over 1-4 ticks."""
    t, n = draw(st.integers(1, 4)), draw(st.integers(2, 5))
    coord = st.floats(-3.0, 3.0)
    slots = np.stack((np.arange(n, dtype=float), np.zeros(n)), axis=-1)
    targets_xy = slots + draw(hnp.arrays(float, (t, n, 2), elements=st.floats(-0.3, 0.3)))
    poses_xy = targets_xy + draw(hnp.arrays(float, (t, n, 2), elements=coord))
    headings = draw(hnp.arrays(float, (2, t, n, 1), elements=st.floats(-math.pi, math.pi)))
    targets = np.concatenate((targets_xy, headings[0]), axis=-1)
    poses = np.concatenate((poses_xy, headings[1]), axis=-1)
    commands = draw(hnp.arrays(float, (t, n, 3), elements=coord))
    clearance = draw(hnp.arrays(float, (t, n), elements=st.floats(-0.2, 2.0)))
    return poses, targets, commands, clearance


def _well_posed(poses: np.ndarray) -> None:
    """Skip headings that all but cancel, where sigma_circ = sqrt(-2 ln R) (Eq. 33) magnifies R's rounding."""
    assume(np.abs(np.exp(1j * poses[..., 2]).mean(axis=1)).min() > 1e-3)


CONTACT = math.sqrt(0.02)  # a robot radius whose contact distance no rounded distance of nice floats straddles


def _assert_same_metrics(a, b) -> None:
    for key, value in a.to_dict().items():
        other = b.to_dict()[key]
        if isinstance(value, float):
            assert other == pytest.approx(value, rel=1e-6, abs=1e-6), key
        else:
            assert other == value, key


@given(_runs(), st.randoms(use_true_random=False))
def test_relabelling_the_robots_leaves_every_metric_unchanged(run, rnd):
    """Every metric is a mean, a std, a minimum or a count over robots or pairs: robot order cannot matter."""
    poses, targets, commands, clearance = run
    _well_posed(poses)
    order = list(range(poses.shape[1]))
    rnd.shuffle(order)
    _assert_same_metrics(
        compute(poses, targets, commands, robot_radius=CONTACT, clearance=clearance),
        compute(
            poses[:, order], targets[:, order], commands[:, order], robot_radius=CONTACT, clearance=clearance[:, order]
        ),
    )


@given(_runs(), st.floats(-math.pi, math.pi), st.floats(-10.0, 10.0), st.floats(-10.0, 10.0))
def test_a_rigid_motion_of_the_world_leaves_every_metric_unchanged(run, phi, tx, ty):
    """Errors, distances and heading spread are frame-free; commands (body frame) and clearances do not move."""
    poses, targets, commands, clearance = run
    _well_posed(poses)
    rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])

    def moved(q: np.ndarray) -> np.ndarray:
        return np.concatenate((q[..., :2] @ rot.T + [tx, ty], q[..., 2:] + phi), axis=-1)

    _assert_same_metrics(
        compute(poses, targets, commands, robot_radius=CONTACT, clearance=clearance),
        compute(moved(poses), moved(targets), commands, robot_radius=CONTACT, clearance=clearance),
    )


def test_chattering_adds_the_change_of_every_component_and_effort_the_squares():
    """sum_k |u_k(t) - u_k(t-1)| is an L1 sum over (vx, vy, omega), not the length of the change; by hand."""
    poses = np.zeros((3, 2, 3))
    poses[:, 1, 0] = 1.0
    cmds = np.zeros((3, 2, 3))
    cmds[1, 0], cmds[2, 0] = [0.3, -0.4, 0.0], [0.3, -0.4, 1.0]  # changes of 0.3 + 0.4, then 1.0
    cmds[:, 1] = 1.0  # robot 1 steady
    m = compute(poses, poses, cmds)
    assert m.chattering == pytest.approx((0.7 + 1.0) / 4)  # 2 changes x 2 robots
    assert m.control_effort == pytest.approx((0.0 + 0.25 + 1.25 + 3 * 3.0) / 6)  # 3 ticks x 2 robots


def test_a_single_tick_has_no_change_to_chatter():
    """One command has no previous one: chattering is 0, without numpy's mean-of-nothing warning."""
    poses = np.zeros((1, 2, 3))
    poses[:, 1, 0] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = compute(poses, poses, np.ones((1, 2, 3)))
    assert m.chattering == 0.0 and m.control_effort == pytest.approx(3.0)


def test_a_run_without_ticks_gives_no_error_metric():
    """No sample, no RMSE: the error metrics are NaN (null in metrics.json), not a perfect 0."""
    m = compute(np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
    d = m.to_dict()
    for key in ("rmse_dist", "rmse_rad", "rmse_sigma_scale", "rmse_sigma_circ", "j_track", "j_cons", "j_overall"):
        assert math.isnan(getattr(m, key)) and d[key] is None, key
    assert m.collisions == 0 and m.min_robot_distance is None


def test_the_backends_own_count_replaces_the_footprint_count():
    """collisions= is the backend's measured count, 0 included: the disc overlaps are then not counted."""
    poses = np.zeros((3, 2, 3))
    poses[:, 1, 0] = 0.1  # discs of 0.15 m overlapping all run
    clearance = np.full((3, 2), -0.05)  # and both inside a wall
    assert compute(poses, poses, clearance=clearance).collisions == 3
    assert compute(poses, poses, clearance=clearance, collisions=0).collisions == 0
    assert compute(poses, poses, clearance=clearance, collisions=5).collisions == 5


@pytest.mark.parametrize(
    ("poses", "targets"),
    [(np.zeros((3, 2, 2)), np.zeros((3, 2, 2))), (np.zeros((3, 2)), np.zeros((3, 2))), (np.zeros((3, 2, 3)), None)],
)
def test_poses_without_a_heading_or_of_another_shape_are_refused_naming_both_shapes(poses, targets):
    targets = np.zeros((4, 2, 3)) if targets is None else targets
    shapes = re.escape(f"got {poses.shape}, {targets.shape}")
    with pytest.raises(ValueError, match=r"one shape \(T, N, 3\), " + shapes):
        compute(poses, targets)


def test_metrics_json_values_are_strict_json_whatever_is_not_finite():
    """to_dict maps any non-finite value (an infinity too, not only NaN) to null: metrics.json is strict JSON."""
    tg = _targets()
    m = replace(compute(tg, tg), rmse_dist=math.inf, min_clearance=-math.inf, chattering=math.nan)
    d = m.to_dict()
    assert d["rmse_dist"] is None and d["min_clearance"] is None and d["chattering"] is None
    json.dumps(d, allow_nan=False)


def test_clearances_of_a_world_without_obstacles_give_no_minimum():
    """WorldMap.distance is +inf with no obstacle: min_clearance is null there, as without a map, and no contact."""
    tg = _targets()
    m = compute(tg, tg, clearance=np.full((T, 3), np.inf))
    assert m.min_clearance is None and m.collisions == 0
    clearance = np.full((T, 3), np.inf)
    clearance[7, 1] = 0.4  # one robot comes within range of one obstacle
    assert compute(tg, tg, clearance=clearance).min_clearance == pytest.approx(0.4)


def test_the_default_footprint_is_the_robots_default():
    """Without robot_radius, overlaps are those of the default footprint (robot.footprint_radius, 0.15 m)."""
    assert RobotSpec().footprint_radius == 0.15
    poses = np.zeros((3, 2, 3))
    poses[:, 1, 0] = [0.29, 0.31, 0.29]  # in, out, in again for 2 x 0.15 m
    assert compute(poses, poses).collisions == 2


@given(st.floats(-math.pi, math.pi), st.integers(2, 7))
def test_robots_facing_one_way_have_no_circular_spread(theta, n):
    """R = 1 exactly in theory, and a rounding error either side in floats: sigma_circ is 0, never NaN."""
    poses = np.zeros((1, n, 3))
    poses[0, :, 0], poses[0, :, 2] = np.arange(n), theta
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert series(poses, poses).sigma_circ[0] == pytest.approx(0.0, abs=1e-7)


def test_a_pose_lost_from_the_start_is_no_contact_before_it_is_measured():
    """With no known state yet, the lost samples count as apart: one contact, the one measured at the end."""
    poses = np.zeros((8, 2, 3))
    poses[:, 1, 0] = [np.nan, np.nan, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1]  # lost, apart, then overlapping to the end
    assert compute(poses, poses).collisions == 1
    clearance = np.array([[np.nan, 1.0], [np.nan, 1.0], [0.5, 1.0], [-0.1, 1.0]])
    assert collision_events(clearance < 0, ~np.isnan(clearance)) == 1


@pytest.mark.parametrize(
    ("key", "value", "want"),
    [
        ("commands", np.zeros((3, 2, 3)), (3, 3, 3)),
        ("commands", np.zeros((2, 3, 3)), (3, 3, 3)),
        ("clearance", np.ones((3, 4)), (3, 3)),  # a column too many read as a fourth robot before
        ("clearance", np.ones(3), (3, 3)),
    ],
)
def test_commands_or_clearances_that_do_not_fit_the_poses_are_refused_naming_the_shapes(key, value, want):
    poses = np.zeros((3, 3, 3))
    poses[:, :, 0] = [0.0, 1.0, 2.0]
    with pytest.raises(ValueError, match=re.escape(f"expected {key} of shape {want}, as the poses give, got")):
        compute(poses, poses, **{key: value})
    fit = np.zeros(want) if key == "commands" else np.ones(want)
    assert compute(poses, poses, **{key: fit}).collisions == 0
