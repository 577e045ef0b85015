"""Mecanum IK/FK of DESIGN.md and the direction-keeping wheel-speed limit."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from csmc.kinematics import MecanumGeometry, integrate_twist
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


def test_bad_geometry():
    with pytest.raises(ValueError, match="wheel_radius"):
        MecanumGeometry(0.0)


def test_integrate_twist_arc():
    x, y, th = integrate_twist(0, 0, 0, 1.0, 0.0, math.pi / 2, 1.0)  # quarter circle of radius 2/pi
    assert (x, y, th) == pytest.approx((2 / math.pi, 2 / math.pi, math.pi / 2))
