"""Mecanum IK/FK of DESIGN.md and the direction-keeping wheel-speed limit."""

import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from csmc.kinematics import MecanumGeometry, encoder_twist, integrate_twist
from csmc.types import Twist2D

speed = st.floats(-2, 2, allow_nan=False)
G = MecanumGeometry(0.04, 0.1, 0.12)


def test_ik_matches_design_formulas():
    r, k = 0.04, 0.22
    w = G.inverse(Twist2D(0.3, -0.2, 0.5))
    assert w == pytest.approx(
        ((0.3 + 0.2 - k * 0.5) / r, (0.3 - 0.2 + k * 0.5) / r, (0.3 - 0.2 - k * 0.5) / r, (0.3 + 0.2 + k * 0.5) / r)
    )


@given(speed, speed, speed)
def test_fk_inverts_ik(vx, vy, w):
    out = G.forward(G.inverse(Twist2D(vx, vy, w)))
    assert out.as_tuple() == pytest.approx((vx, vy, w), abs=1e-9)


@given(speed, speed, speed, st.floats(1.0, 30.0))
def test_limit_keeps_direction_and_bounds_wheels(vx, vy, w, limit):
    twist, wheels = G.limit(Twist2D(vx, vy, w), limit)
    assert max(abs(x) for x in wheels) <= limit * (1 + 1e-12)
    orig = np.array([vx, vy, w])
    got = np.array(twist.as_tuple())
    if np.linalg.norm(orig) > 0:
        f = got @ orig / (orig @ orig)
        assert 0 < f <= 1 + 1e-12
        np.testing.assert_allclose(got, f * orig, atol=1e-12)


huge = st.floats(-1.7e308, 1.7e308, allow_nan=False, allow_infinity=False)


@given(huge, huge, huge, st.sampled_from([G, MecanumGeometry(0.04, 0.6, 0.6)]))  # k >= 1: inf - inf in the IK
@example(1e308, -1e308, 1.7e308, MecanumGeometry(0.04, 0.6, 0.6))  # every wheel nan, which isinf misses
@example(0.0, 0.0, 1e308, G)  # overflows, and its direction alone (0, 0, 1) is within the limit: scaled up to it
def test_a_twist_whose_ik_overflows_is_limited_not_turned_into_nan(vx, vy, w, geometry):
    ik = np.array(geometry.inverse(Twist2D(vx, vy, w)))  # Python floats: inf or nan on overflow, no error
    beyond = not np.all(np.abs(ik) <= 20.0)
    twist, wheels = geometry.limit(Twist2D(vx, vy, w), 20.0)
    assert all(math.isfinite(x) for x in wheels) and twist.is_finite()
    peak = max(abs(x) for x in wheels)
    assert peak <= 20.0 * (1 + 1e-12)
    if beyond:  # the largest command in the twist's direction, no smaller
        assert peak == pytest.approx(20.0)
        m, n = max(abs(vx), abs(vy), abs(w)), max(map(abs, twist.as_tuple()))
        np.testing.assert_allclose(np.array(twist.as_tuple()) / n, np.array([vx, vy, w]) / m, atol=1e-9)


def test_a_non_finite_twist_is_refused_by_the_limit():
    with pytest.raises(ValueError, match="limit: expected a finite twist"):
        G.limit(Twist2D(math.nan, 0.0, 0.0), 20.0)


@given(speed, speed, speed)
def test_noiseless_encoder_odometry_is_the_twist(vx, vy, w):
    out = encoder_twist(G, G.inverse(Twist2D(vx, vy, w)), 0.0, np.random.default_rng(0))
    assert out.as_tuple() == pytest.approx((vx, vy, w), abs=1e-9)


def test_encoder_noise_is_per_wheel_at_the_rim():
    rng = np.random.default_rng(3)
    wheels = G.inverse(Twist2D(0.3, -0.1, 0.5))
    out = np.array([encoder_twist(G, wheels, 0.02, rng).as_tuple() for _ in range(20_000)])
    assert out.mean(axis=0) == pytest.approx((0.3, -0.1, 0.5), abs=1e-3)
    assert out.std(axis=0) == pytest.approx((0.01, 0.01, 0.01 / G.k), rel=0.05)  # sigma / 2, sigma / (2 k)


def test_bad_geometry():
    with pytest.raises(ValueError, match="wheel_radius"):
        MecanumGeometry(0.0)


def test_integrate_twist_arc():
    x, y, th = integrate_twist(0, 0, 0, 1.0, 0.0, math.pi / 2, 1.0)  # quarter circle of radius 2/pi
    assert (x, y, th) == pytest.approx((2 / math.pi, 2 / math.pi, math.pi / 2))


@given(speed, speed, st.floats(-1e-6, 1e-6), st.floats(0.01, 2.0))
def test_integrate_twist_is_accurate_for_tiny_yaw_rates(vx, vy, w, dt):
    """Against an independent fine Euler integration: no cancellation as omega -> 0."""
    x = y = th = 0.0
    n = 2000
    for _ in range(n):
        c, s = math.cos(th + w * dt / n / 2), math.sin(th + w * dt / n / 2)
        x, y, th = x + (c * vx - s * vy) * dt / n, y + (s * vx + c * vy) * dt / n, th + w * dt / n
    assert integrate_twist(0, 0, 0, vx, vy, w, dt) == pytest.approx((x, y, th), abs=1e-9)


@given(speed, speed, speed, st.floats(1.0, 30.0))
def test_the_limited_twist_is_the_one_its_wheels_give(vx, vy, w, limit):
    """The twist a controller sends and the wheels the backend drives agree (IK); a twist beyond the limit is scaled
    until its fastest wheel is exactly at it."""
    twist, wheels = G.limit(Twist2D(vx, vy, w), limit)
    assert G.inverse(twist) == pytest.approx(wheels, rel=1e-12, abs=1e-12)
    if max(map(abs, G.inverse(Twist2D(vx, vy, w)))) > limit:
        assert max(map(abs, wheels)) == pytest.approx(limit, rel=1e-12)


@pytest.mark.parametrize("limit", [0.0, -20.0, math.nan, math.inf])
def test_a_wheel_speed_limit_not_above_zero_or_not_finite_is_refused(limit):
    """A negative limit turned the twist round (f < 0), NaN gave a NaN twist, and 0 with a zero twist divided by 0."""
    for twist in (Twist2D(0.3, 0.0, 0.0), Twist2D()):
        with pytest.raises(ValueError, match=rf"limit: expected a wheel speed limit > 0 rad/s, got {limit!r}"):
            G.limit(twist, limit)


@pytest.mark.parametrize("noise", [-0.01, math.nan, math.inf])
def test_encoder_noise_that_is_negative_or_not_finite_is_refused(noise):
    with pytest.raises(ValueError, match=rf"encoder_twist: expected a noise std >= 0 m/s, got {noise!r}"):
        encoder_twist(G, (1.0, 1.0, 1.0, 1.0), noise, np.random.default_rng(0))


@pytest.mark.parametrize("key", ["wheel_radius", "lx", "ly"])
@pytest.mark.parametrize("value", [0.0, -0.1, math.nan, math.inf])
def test_every_length_of_the_geometry_must_be_positive_and_finite(key, value):
    """lx + ly = k divides omega in the FK: a non-positive half track (ly = -lx gives k = 0) is refused by name."""
    with pytest.raises(ValueError, match=rf"MecanumGeometry\.{key}: expected a positive length in m, got {value!r}"):
        MecanumGeometry(**{key: value})


@given(speed, speed, speed, st.floats(-math.pi, math.pi), st.floats(-5, 5), st.floats(-5, 5), st.floats(0.01, 2.0))
def test_integrate_twist_is_the_same_motion_from_any_start_pose(vx, vy, w, th0, x0, y0, dt):
    """Left invariance of the exponential map: from (x0, y0, th0) the motion is the one from the origin, turned by
    th0 and moved by (x0, y0), since the twist is in the body frame."""
    bx, by, bth = integrate_twist(0.0, 0.0, 0.0, vx, vy, w, dt)
    c, s = math.cos(th0), math.sin(th0)
    got = integrate_twist(x0, y0, th0, vx, vy, w, dt)
    assert got == pytest.approx((x0 + c * bx - s * by, y0 + s * bx + c * by, th0 + bth), abs=1e-9)
