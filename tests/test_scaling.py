"""Adaptive scaling (Eq. 28): corridor shrink and recovery, the filter, the rate limit, all vs sector."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from csmc.formation import make_shape
from csmc.perception.fusion import synthesize_scan
from csmc.perception.scaling import (
    AdaptiveScaling,
    ScaleFilter,
    ScalingConfig,
    compare_modes,
    raw_scale,
    scale_per_direction,
    sector_mask,
)
from csmc.scenario import parse_scenario
from csmc.types import LaserScan

R = 0.6
N = 360
INC = 2 * math.pi / N
ANGLES = -math.pi + INC / 2 + INC * np.arange(N)


def fused(ranges: np.ndarray) -> LaserScan:
    return LaserScan(0.0, "leader", -math.pi + INC / 2, INC, 0.0, 8.0, np.asarray(ranges, dtype=float))


def corridor(half_width: float) -> LaserScan:
    """The fused scan between two parallel walls half_width either side of the leader."""
    with np.errstate(divide="ignore"):
        d = half_width / np.abs(np.sin(ANGLES))
    return fused(np.where(d <= 8.0, d, np.inf))


OPEN = fused(np.full(N, np.inf))
TRIANGLE = make_shape("triangle", 3, R).offsets


def test_eq28_as_printed_gives_0_75_in_a_1_4_m_corridor():
    cfg = ScalingConfig(d_safety=0.25)
    assert raw_scale(corridor(0.7), R, cfg) == pytest.approx((0.7 - 0.25) / 0.6, abs=1e-3)  # > 0.7


def test_with_the_robot_body_the_scale_falls_to_0_7_or_below_in_a_1_4_m_corridor():
    scenario = parse_scenario(
        {"name": "t", "leader": {"goal": [1, 0]}, "scaling": {"d_safety": 0.25}, "robot": {"footprint_radius": 0.15}}
    )
    cfg = ScalingConfig.from_scenario(scenario)
    assert (cfg.s_min, cfg.s_max, cfg.d_safety, cfg.footprint_radius) == (0.6, 1.0, 0.25, 0.15)
    assert raw_scale(corridor(0.7), R, cfg) <= 0.7
    assert raw_scale(corridor(0.7), R, cfg) == pytest.approx(0.6)  # (0.7 - 0.25 - 0.15) / 0.6 = 0.5, clamped


def test_shrinks_in_the_corridor_and_recovers_to_s_max_after_it():
    cfg = ScalingConfig(d_safety=0.25, footprint_radius=0.15, time_constant=0.2, max_rate=0.3)
    scaling = AdaptiveScaling(cfg, R)
    dt = 0.02
    trace = []
    for k in range(int(14 / dt)):
        t = k * dt
        scan = corridor(0.7) if 2.0 <= t < 7.0 else OPEN
        trace.append(scaling.update(scan, dt))
    s = np.array([x[0] for x in trace])
    t = dt * np.arange(len(s))
    assert np.all(s[t < 2.0] == 1.0)
    assert s[(t > 5.0) & (t < 7.0)].max() <= 0.7
    assert s[(t > 5.0) & (t < 7.0)].min() == pytest.approx(0.6, abs=1e-6)
    assert s[-1] == pytest.approx(1.0, abs=1e-6)
    assert np.abs(np.diff(s)).max() <= cfg.max_rate * dt + 1e-12


def test_rate_limit_and_time_constant():
    step = ScaleFilter(ScalingConfig(time_constant=0.0, max_rate=0.1))
    for _ in range(100):
        s, s_dot = step.update(0.6, 0.02)
    assert s == pytest.approx(0.8) and s_dot == pytest.approx(-0.1)
    lag = ScaleFilter(ScalingConfig(time_constant=0.5, max_rate=100.0))
    for _ in range(50):
        s, _ = lag.update(0.6, 0.01)
    assert s == pytest.approx(1.0 - 0.4 * (1.0 - math.exp(-1.0)), abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.one_of(st.floats(-5, 5), st.just(math.inf), st.just(-math.inf)), st.floats(1e-3, 0.5)),
        min_size=1,
        max_size=60,
    ),
    st.floats(0.0, 2.0),
    st.floats(0.01, 5.0),
    st.floats(0.1, 1.0),
)
def test_never_faster_than_the_rate_limit_and_always_within_bounds(steps, tau, rate, s_min):
    cfg = ScalingConfig(s_min=s_min, s_max=1.0, time_constant=tau, max_rate=rate)
    f = ScaleFilter(cfg)
    prev = f.s
    for s_raw, dt in steps:
        s, s_dot = f.update(s_raw, dt)
        assert abs(s - prev) <= rate * dt * (1 + 1e-9) + 1e-15
        assert abs(s_dot) <= rate * (1 + 1e-9)
        assert s_dot == pytest.approx((s - prev) / dt, abs=1e-9)
        assert s_min - 1e-12 <= s <= 1.0 + 1e-12
        prev = s


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(1.2, 9.0) | st.just(math.inf) | st.just(math.nan), min_size=N, max_size=N),
    st.integers(0, N - 1),
    st.floats(0.3, 1.2),
)
def test_raw_scale_is_the_clamped_minimum_of_eq28(ranges, at, nearest):
    """The nearest return anywhere in [0.3, 1.2] m puts s below, inside and above [s_min, s_max] alike."""
    ranges[at] = nearest
    cfg = ScalingConfig(d_safety=0.25, footprint_radius=0.15)
    s = raw_scale(fused(np.array(ranges)), R, cfg)
    unclamped = (nearest - 0.25 - 0.15) / R  # Eq. 28: (d_min - d_safety - footprint) / R
    event("clamped low" if unclamped < 0.6 else "clamped high" if unclamped > 1.0 else "inside")
    assert s == pytest.approx(min(max(unclamped, 0.6), 1.0))


def test_nan_bins_are_ignored_and_an_empty_scan_keeps_s_max():
    r = np.full(N, np.inf)
    r[10] = math.nan
    assert raw_scale(fused(r), R, ScalingConfig()) == 1.0
    r[20] = 0.55
    s_theta = scale_per_direction(fused(r), R, ScalingConfig(d_safety=0.25))
    assert s_theta[20] == pytest.approx(0.5) and np.isinf(s_theta[10])


def test_sector_covers_the_followers_directions_across_plus_minus_pi():
    cfg = ScalingConfig(footprint_radius=0.15, sector_margin=math.radians(10))
    behind = np.array([[-0.6, 0.0]])
    mask = sector_mask(ANGLES, behind, cfg)
    half = math.asin(0.15 / (0.6 * 0.6)) + math.radians(10)
    assert mask[0] and mask[-1]  # both sides of +-pi
    gap = np.abs(np.angle(np.exp(1j * (ANGLES - math.pi))))
    assert np.array_equal(mask, gap <= half)


def test_sector_mode_ignores_an_obstacle_between_the_followers():
    r = np.full(N, np.inf)
    r[np.abs(ANGLES - math.radians(60)) < math.radians(3)] = 0.6  # a pole at 60 deg; followers at 0, +-120 deg
    cfg = ScalingConfig(footprint_radius=0.15)
    modes = compare_modes(fused(r), R, TRIANGLE, cfg)
    assert modes["all"] == 0.6
    assert modes["sector"] == 1.0


def test_both_modes_agree_when_the_obstacle_is_on_a_follower():
    r = np.full(N, np.inf)
    r[np.abs(ANGLES - math.radians(120)) < math.radians(3)] = 0.9
    modes = compare_modes(fused(r), R, TRIANGLE, ScalingConfig(footprint_radius=0.15))
    assert modes["all"] == modes["sector"] == pytest.approx((0.9 - 0.4) / 0.6)


def test_wrong_configuration_is_refused_with_the_expectation():
    with pytest.raises(ValueError, match="s_min <= s_max"):
        ScalingConfig(s_min=1.2, s_max=1.0)
    with pytest.raises(ValueError, match="max_rate"):
        ScalingConfig(max_rate=0.0)
    with pytest.raises(ValueError, match="offsets"):
        raw_scale(OPEN, R, ScalingConfig(mode="sector"))
    with pytest.raises(ValueError, match="dt > 0"):
        ScaleFilter(ScalingConfig()).update(0.8, 0.0)
    with pytest.raises(ValueError, match="R > 0"):
        raw_scale(OPEN, 0.0, ScalingConfig())


def test_a_missing_scan_holds_the_last_target():
    scaling = AdaptiveScaling(ScalingConfig(time_constant=0.0, max_rate=10.0, footprint_radius=0.15), R)
    scaling.update(corridor(0.7), 0.1)
    s, _ = scaling.update(None, 0.1)
    assert s == pytest.approx(0.6)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=40),
    st.sampled_from(["triangle", "line", "v"]),
)
def test_all_directions_keep_every_follower_d_safety_clear_unless_clamped_at_s_min(points, shape):
    pts = np.array(points)
    cfg = ScalingConfig(d_safety=0.25, footprint_radius=0.15)
    offsets = make_shape(shape, 3, R).offsets
    s = raw_scale(synthesize_scan(pts, 0.0, N, 8.0), R, cfg)
    if s > cfg.s_min:
        gaps = np.hypot(*(pts[:, None, :] - s * offsets[None]).transpose(2, 0, 1)) - cfg.footprint_radius
        assert gaps.min() >= cfg.d_safety - 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(0.1, 2.0), st.floats(0.0, 1.5), st.floats(0.3, 3.0))
def test_raw_scale_is_eq28_clamped_to_whatever_bounds_are_configured(s_min, span, nearest):
    """s_min <= s <= s_max for any bounds, s_max above 1 (a formation allowed to grow) or below it."""
    cfg = ScalingConfig(s_min=s_min, s_max=s_min + span, d_safety=0.25, footprint_radius=0.15)
    r = np.full(N, np.inf)
    r[7] = nearest
    assert raw_scale(fused(r), R, cfg) == pytest.approx(min(max((nearest - 0.4) / R, cfg.s_min), cfg.s_max))


def test_a_scan_without_beams_limits_s_no_more_than_one_without_returns():
    """The minimum over no directions is +inf: s_max in both modes, as for a scan of +inf only."""
    cfg = ScalingConfig(s_max=0.9)
    expected = {"all": 0.9, "sector": 0.9}
    assert compare_modes(fused(np.array([])), R, TRIANGLE, cfg) == expected == compare_modes(OPEN, R, TRIANGLE, cfg)


def test_a_zero_width_sector_still_holds_the_followers_own_direction():
    """With no margin and point robots each sector is the direction phi_i itself, not nothing."""
    cfg = ScalingConfig(footprint_radius=0.0, sector_margin=0.0, mode="sector")
    ahead = LaserScan(0.0, "leader", 0.0, math.pi / 2, 0.0, 8.0, np.array([0.7, np.inf, np.inf, np.inf]))
    assert raw_scale(ahead, R, cfg, np.array([[R, 0.0]])) == pytest.approx((0.7 - cfg.d_safety) / R)


@pytest.mark.parametrize(("initial", "start"), [(None, 1.0), (0.8, 0.8), (1.5, 1.0), (0.2, 0.6)])
def test_before_the_first_scan_s_holds_its_initial_value_within_the_bounds(initial, start):
    """No scan yet says nothing about the space around the formation: s stays put, s_dot = 0."""
    scaling = AdaptiveScaling(ScalingConfig(s_min=0.6, s_max=1.0, time_constant=0.0, max_rate=10.0), R, initial)
    for _ in range(3):
        assert scaling.update(None, 0.1) == (start, 0.0)


def test_a_nan_target_is_refused_rather_than_making_s_nan_for_good():
    """A NaN s_raw would make the filter state, s and every desired pose NaN from then on."""
    f = ScaleFilter(ScalingConfig())
    with pytest.raises(ValueError, match="NaN"):
        f.update(math.nan, 0.02)
    assert (f.s, f.s_dot) == (1.0, 0.0)


def test_the_scenarios_sector_margin_is_in_degrees():
    """sector_margin_deg: 10 widens each follower's sector (about 25 deg for its body) by 10 deg, not 10 rad."""
    scenario = parse_scenario(
        {
            "name": "t",
            "leader": {"goal": [1, 0]},
            "scaling": {"mode": "sector", "sector_margin_deg": 10},
            "robot": {"footprint_radius": 0.15},
        }
    )
    cfg = ScalingConfig.from_scenario(scenario)
    for pole_deg, s in ((60, 1.0), (90, 0.6)):  # followers at 0 and +-120 deg: 60 deg off both, 30 deg off one
        r = np.full(N, np.inf)
        r[np.abs(ANGLES - math.radians(pole_deg)) < math.radians(2)] = 0.6
        assert raw_scale(fused(r), R, cfg, TRIANGLE) == s


def test_a_minus_inf_bin_is_an_obstacle_too_close_to_measure_and_puts_s_at_s_min():
    """REP-117: -inf is a surface nearer than range_min, the opposite of +inf (nothing), so s falls to s_min."""
    r = np.full(N, np.inf)
    r[90] = -np.inf
    cfg = ScalingConfig(s_min=0.6, s_max=1.0)
    assert raw_scale(fused(r), R, cfg) == 0.6
    assert compare_modes(fused(r), R, TRIANGLE, cfg)["all"] == 0.6


def test_from_scenario_takes_the_smoothing_and_every_other_scaling_key():
    """Every key of the scenario's scaling block reaches ScalingConfig, none falls back to its default."""
    block = {
        "s_min": 0.5,
        "s_max": 1.2,
        "d_safety": 0.3,
        "time_constant": 0.7,
        "max_rate": 0.9,
        "mode": "sector",
        "sector_margin_deg": 30,
    }
    scenario = parse_scenario(
        {"name": "t", "leader": {"goal": [1, 0]}, "scaling": block, "robot": {"footprint_radius": 0.2}}
    )
    cfg = ScalingConfig.from_scenario(scenario)
    assert (cfg.s_min, cfg.s_max, cfg.d_safety, cfg.time_constant, cfg.max_rate, cfg.mode) == (
        0.5,
        1.2,
        0.3,
        0.7,
        0.9,
        "sector",
    )
    assert cfg.sector_margin == pytest.approx(math.pi / 6) and cfg.footprint_radius == 0.2
    assert ScalingConfig.from_scenario(scenario, max_rate=0.1).max_rate == 0.1  # overrides win


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"s_min": 0.0}, "0 < s_min"),  # s = 0 would put every follower on the leader
        ({"s_max": math.inf}, "s_max=inf"),  # an unbounded scale in open space
        ({"sector_margin": math.nan}, r"sector_margin: expected a finite number >= 0, got nan"),
        ({"time_constant": -0.1}, r"time_constant: expected a finite number >= 0, got -0.1"),
        ({"mode": "both"}, "expected 'all' or 'sector'"),
        ({"max_rate": math.inf}, r"max_rate: expected a positive rate limit in 1/s, got inf"),  # as scenarios refuse
        ({"max_rate": math.nan}, r"max_rate: expected a positive rate limit in 1/s, got nan"),
    ],
)
def test_a_bad_scaling_parameter_is_refused_with_what_was_expected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ScalingConfig(**kwargs)


@pytest.mark.parametrize("dt", [math.inf, math.nan, -0.02])
def test_a_period_that_is_not_a_positive_finite_time_is_refused(dt):
    """An infinite dt would give s_dot = step / inf = 0 while s jumps."""
    with pytest.raises(ValueError, match=r"expected a period dt > 0 s, got"):
        ScaleFilter(ScalingConfig()).update(0.8, dt)


def test_a_nan_initial_scale_is_refused_rather_than_making_s_nan_for_good():
    """The clamp min(max(nan, s_min), s_max) keeps NaN: the filter, s and s_dot would be NaN from the start."""
    with pytest.raises(ValueError, match="initial s, got nan"):
        ScaleFilter(ScalingConfig(), math.nan)
    with pytest.raises(ValueError, match="initial s, got nan"):
        AdaptiveScaling(ScalingConfig(), R, math.nan)
