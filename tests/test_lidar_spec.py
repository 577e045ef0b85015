"""LidarSpec: the one LiDAR model both backends scan with; its noise keeps REP-117 and the range limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from csmc.types import LaserScan, LidarSpec

RANGES = hnp.arrays(float, st.integers(1, 50), elements=st.one_of(st.floats(0.12, 8.0), st.just(np.inf)))


@given(RANGES, st.floats(0.0, 2.0), st.integers(0, 2**32 - 1))
def test_noise_keeps_infinities_and_the_range_limits(ranges, noise, seed):
    spec = LidarSpec(noise=noise)
    out = spec.with_noise(ranges, np.random.default_rng(seed))
    assert out.shape == ranges.shape
    assert np.array_equal(np.isinf(out), np.isinf(ranges))
    finite = out[np.isfinite(out)]
    assert (finite >= spec.range_min).all() and (finite <= spec.range_max).all()
    if noise == 0.0:
        assert np.array_equal(out, ranges)


def test_noise_is_seeded_and_has_the_stated_spread():
    ranges = np.full(20_000, 4.0)
    a = LidarSpec(noise=0.01).with_noise(ranges, np.random.default_rng(1))
    assert np.array_equal(a, LidarSpec(noise=0.01).with_noise(ranges, np.random.default_rng(1)))
    assert np.std(a - ranges) == pytest.approx(0.01, rel=0.05)


@pytest.mark.parametrize(
    ("kwargs", "expect"),
    [
        ({"beams": 0}, "lidar beams: expected a whole number >= 1"),
        ({"beams": 2.5}, "lidar beams: expected a whole number >= 1, got 2.5"),
        ({"range_min": 2.0, "range_max": 1.0}, "lidar range: expected 0 < range_min < range_max"),
        ({"range_max": float("inf")}, "lidar range: expected 0 < range_min < range_max < inf"),
        ({"noise": float("nan")}, "lidar noise: expected a std dev >= 0"),
        ({"noise": -0.01}, "lidar noise: expected a std dev >= 0 in m, got -0.01"),
    ],
)
def test_an_impossible_lidar_is_refused(kwargs, expect):
    with pytest.raises(ValueError, match=expect):
        LidarSpec(**kwargs)


def test_returns_follow_rep_117():
    ranges = np.array([1.0, np.inf, -np.inf, np.nan, 0.05, 9.0, 0.12, 8.0])
    keep, r = LaserScan(0.0, "lidar", -np.pi, np.pi / 4, 0.12, 8.0, ranges).returns()
    assert keep.tolist() == [True, False, True, False, False, False, True, True]
    assert r[keep].tolist() == [1.0, 0.12, 0.12, 8.0]  # -inf: a surface within range_min, taken at range_min
