"""Formation shapes and Eq. 2-4 with scale, checked against numerical differentiation of Eq. 2."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from csmc.formation import Formation, FormationError, make_shape
from csmc.kinematics import integrate_twist
from csmc.types import LeaderState, Pose2D, Twist2D

finite = st.floats(-3, 3, allow_nan=False)


def _leader_at(t, x0, y0, th0, vx, vy, w, s0, ds):
    """A leader moving with constant body twist, its scale changing linearly: exact pose at t."""
    return LeaderState(t, Pose2D(*integrate_twist(x0, y0, th0, vx, vy, w, t)), Twist2D(vx, vy, w), s0 + ds * t, ds)


@settings(max_examples=60, deadline=None)
@given(finite, finite, finite, finite, finite, finite, st.floats(0.5, 1.5), st.floats(-0.3, 0.3))
def test_eq3_eq4_match_numerical_derivative_of_eq2(x0, y0, th0, vx, vy, w, s0, ds):
    """Also in the middle of a shape switch, where s dp_i/dt adds to v_d."""
    v5 = make_shape("v", 5, 0.8)
    for formation in (Formation(v5), Formation(v5, make_shape("polygon", 5, 0.5), switch_at=0.2, switch_duration=1.5)):
        t, h = 0.7, 1e-6
        now = formation.desired(_leader_at(t, x0, y0, th0, vx, vy, w, s0, ds), t)
        ahead = formation.desired(_leader_at(t + h, x0, y0, th0, vx, vy, w, s0, ds), t + h)
        behind = formation.desired(_leader_at(t - h, x0, y0, th0, vx, vy, w, s0, ds), t - h)
        th_l = th0 + w * t
        for (q, v_d), (qa, _), (qb, _) in zip(now, ahead, behind, strict=True):
            qdot = np.array([qa.x - qb.x, qa.y - qb.y, qa.theta - qb.theta]) / (2 * h)
            c, s = math.cos(th_l), math.sin(th_l)
            expected = np.array([c * qdot[0] + s * qdot[1], -s * qdot[0] + c * qdot[1], qdot[2]])  # Eq. 4
            np.testing.assert_allclose(v_d.as_tuple(), expected, atol=1e-5)
            assert q.theta == pytest.approx(th_l)


def test_eq2_is_the_paper_formula():
    shape = make_shape("custom", followers=[(0.6, math.radians(150)), (0.6, math.radians(-150)), (0.3, 0.0)])
    leader = LeaderState(0.0, Pose2D(1.0, 2.0, 0.4), Twist2D(0.2, 0.05, 0.3), 0.8, 0.0)
    for (r, phi), (q, v) in zip(
        zip(shape.radius, shape.angle, strict=True), Formation(shape).desired(leader, 0.0), strict=True
    ):
        assert q.x == pytest.approx(1.0 + 0.8 * r * math.cos(0.4 + phi))
        assert q.y == pytest.approx(2.0 + 0.8 * r * math.sin(0.4 + phi))
        assert v.vx == pytest.approx(0.2 - 0.8 * r * 0.3 * math.sin(phi))  # Eq. 4 with s r
        assert v.vy == pytest.approx(0.05 + 0.8 * r * 0.3 * math.cos(phi))
        assert v.omega == pytest.approx(0.3)


@pytest.mark.parametrize(("name", "n"), [("triangle", 3), ("line", 4), ("column", 5), ("v", 5), ("polygon", 7)])
def test_shapes_have_nominal_radius_and_distinct_slots(name, n):
    shape = make_shape(name, n, 0.6)
    assert shape.n == n
    assert shape.nominal_radius == pytest.approx(0.6)
    off = shape.offsets
    d = np.linalg.norm(off[:, None] - off[None], axis=-1)
    assert d[np.triu_indices(n, 1)].min() > 0.1


def test_line_is_abreast_and_column_is_in_file():
    assert np.allclose(make_shape("line", 3, 0.6).offsets[:, 0], 0.0)
    assert np.allclose(make_shape("column", 3, 0.6).offsets[:, 1], 0.0)
    v = make_shape("v", 4, 0.6)
    np.testing.assert_allclose(np.degrees(v.angle), [150, -150, 150, -150])  # a V trails the leader, arms at 150
    np.testing.assert_allclose(v.radius, [0.3, 0.3, 0.6, 0.6])  # in ranks, the last at R


def test_a_switching_formation_has_the_larger_nominal_radius():
    """Eq. 28 scales by R: the switch must not take the formation beyond the R the scaling assumes."""
    small, big = make_shape("triangle", 3, 0.4), make_shape("line", 3, 0.9)
    assert Formation(small, big, switch_at=1.0, switch_duration=1.0).nominal_radius == pytest.approx(0.9)
    assert Formation(big, small, switch_at=1.0, switch_duration=1.0).nominal_radius == pytest.approx(0.9)


def test_switch_is_smooth_and_reaches_target():
    a, b = make_shape("triangle", 3, 0.6), make_shape("line", 3, 0.6)
    f = Formation(a, b, switch_at=1.0, switch_duration=2.0)
    np.testing.assert_allclose(f.offsets(0.5)[0], a.offsets)
    np.testing.assert_allclose(f.offsets(3.5)[0], f.target.offsets)  # b's slots, assigned (test below)
    assert np.allclose(f.offsets(1.0)[1], 0) and np.allclose(f.offsets(3.0)[1], 0)
    h = 1e-6
    for t in (1.3, 2.0, 2.9):
        numeric = (f.offsets(t + h)[0] - f.offsets(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(f.offsets(t)[1], numeric, atol=1e-6)


def _closest_pass(f, times):
    """The least distance between two slots over the sampled times, and the spacings of the end shapes."""
    gaps = []
    for t in times:
        o = f.offsets(t)[0]
        gaps.append(np.hypot(*(o[:, None] - o[None]).transpose(2, 0, 1))[np.triu_indices(f.n, 1)].min())
    return min(gaps)


def test_a_switch_assigns_target_slots_so_no_two_followers_meet():
    """Triangle to line in the listed order takes followers 1 and 2 through one point; the assignment does not."""
    a, b = make_shape("triangle", 3, 0.6), make_shape("line", 3, 0.6)
    blend = np.linspace(0, 1, 2001)[:, None, None] * (b.offsets - a.offsets) + a.offsets
    d12 = np.hypot(*(blend[:, 1] - blend[:, 2]).T)
    assert d12.min() < 1e-3  # the listed order: a crossing
    f = Formation(a, b, switch_at=1.0, switch_duration=2.0)
    assert sorted(map(tuple, f.target.offsets.round(12))) == sorted(map(tuple, b.offsets.round(12)))
    assert _closest_pass(f, np.linspace(1.0, 3.0, 2001)) > 0.5  # the slots stay well apart


def test_a_triangle_switched_to_itself_turned_half_a_turn_keeps_its_slots_apart():
    """docs/core.md's case: in the listed order each slot goes through the leader, all three there halfway. Assigned,
    each goes 60 degrees round along a chord; the three stay an equilateral triangle about the leader, smallest
    halfway, at radius R cos 30 deg: sides 1.5 R."""
    a = make_shape("triangle", 3, 0.6)
    turned = make_shape("custom", followers=[(0.6, phi + math.pi) for phi in a.angle])
    np.testing.assert_allclose((a.offsets + turned.offsets) / 2, 0.0, atol=1e-12)  # the listed order: all meet
    f = Formation(a, turned, switch_at=1.0, switch_duration=2.0)
    assert _closest_pass(f, np.linspace(1.0, 3.0, 2001)) == pytest.approx(1.5 * 0.6)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(2, 6).flatmap(
        lambda n: st.tuples(
            st.lists(st.tuples(st.floats(0, 2), st.floats(-math.pi, math.pi)), min_size=n, max_size=n),
            st.lists(st.tuples(st.floats(0, 2), st.floats(-math.pi, math.pi)), min_size=n, max_size=n),
        )
    )
)
def test_switch_keeps_slots_apart_by_the_end_spacing_over_sqrt2(slots):
    """CAPT's bound (Turpin et al. 2014): the least pass is at least the ends' least spacing / sqrt(2)."""
    try:
        a, b = (make_shape("custom", followers=s) for s in slots)
    except FormationError:
        assume(False)
    spacing = min(_closest_pass(Formation(a), [0.0]), _closest_pass(Formation(b), [0.0]))
    f = Formation(a, b, switch_at=0.0, switch_duration=1.0)
    assert _closest_pass(f, np.linspace(0.0, 1.0, 401)) >= spacing / math.sqrt(2) - 1e-9


def test_bad_shapes():
    with pytest.raises(FormationError, match="triangle formation: expected 3"):
        make_shape("triangle", 4)
    with pytest.raises(FormationError, match="unknown formation shape 'hexagon'"):
        make_shape("hexagon", 3)
    with pytest.raises(FormationError, match="positive"):
        make_shape("line", 3, -1.0)
    with pytest.raises(FormationError, match="expected 3 followers in the target"):
        Formation(make_shape("triangle"), make_shape("line", 4))


@pytest.mark.parametrize(
    ("slots", "pair"),
    [
        ([(1.0, 0.0), (1.0, 2.0), (1.0, 0.0)], "0 and 2"),
        ([(0.5, 0.0), (1.0, math.pi), (1.0, -math.pi)], "1 and 2"),  # one place, angles a turn apart
        ([(0.0, 0.0), (0.0, 1.0)], "0 and 1"),  # both at the leader
        ([(1.0, 0.0), (1.0, 0.0005)], "0 and 1"),  # 0.5 mm apart
    ],
)
def test_coincident_slots_are_refused(slots, pair):
    with pytest.raises(FormationError, match=f"the slots of followers {pair} are .* mm apart; expected every follower"):
        make_shape("custom", followers=slots)


def test_a_switch_starts_at_the_shape_and_is_halfway_at_mid_time():
    """The blend runs from switch_at, not from t = 0: p_i is continuous there, halfway at the middle, rate 15/8 / T."""
    a, b = make_shape("triangle", 3, 0.6), make_shape("polygon", 3, 0.9)  # the same angles: the listed order stays
    f = Formation(a, b, switch_at=4.0, switch_duration=2.0)
    np.testing.assert_allclose(f.offsets(4.0 + 1e-9)[0], a.offsets, atol=1e-8)
    np.testing.assert_allclose(f.offsets(5.0)[0], (a.offsets + b.offsets) / 2)
    np.testing.assert_allclose(f.offsets(5.0)[1], 30 / 16 / 2.0 * (b.offsets - a.offsets))  # 30 u^2 (1 - u)^2 / T
    np.testing.assert_allclose(f.offsets(6.0 - 1e-9)[0], b.offsets, atol=1e-8)


@pytest.mark.parametrize(("name", "n"), [("polygon", 3), ("line", 1), ("v", 2)])
def test_a_named_shape_of_radius_zero_is_refused_for_its_radius(name, n):
    """R = 0 puts every slot at the leader (Eq. 28 divides by R): the error names the radius, not the slots."""
    with pytest.raises(FormationError, match=r"formation radius: expected a positive number of m, got 0\.0"):
        make_shape(name, n, 0.0)


@pytest.mark.parametrize("name", ["polygon", "line", "column", "v"])
def test_a_named_shape_without_followers_is_refused(name):
    with pytest.raises(FormationError, match=rf"formation '{name}': expected at least one follower, got 0"):
        make_shape(name, 0, 0.6)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"switch_at": math.nan, "switch_duration": 2.0}, r"switch time: expected a number of s, got nan"),
        ({"switch_at": 1.0, "switch_duration": math.nan}, r"switch duration: expected >= 0 s, got nan"),
        ({"switch_at": 1.0, "switch_duration": -1.0}, r"switch duration: expected >= 0 s, got -1\.0"),
    ],
)
def test_a_switch_time_or_duration_that_is_not_a_number_is_refused(options, message):
    """NaN fails every comparison: it passed the `< 0` check and every offset after the switch read NaN."""
    with pytest.raises(FormationError, match=message):
        Formation(make_shape("triangle"), make_shape("line", 3), **options)


@pytest.mark.parametrize(
    ("followers", "message"),
    [
        ([(0.6, 0.0, 1.0), (0.6, 2.0, 3.0)], r"expected \(radius, angle\) pairs, got \[\(0\.6, 0\.0, 1\.0\)"),
        ([(0.6, 0.0), (0.6, 1.0, 2.0)], r"pairs, got \[\(0\.6, 0\.0\), \(0\.6, 1\.0, 2\.0\)\]"),  # ragged
        ([(0.6, "left")], r"expected \(radius, angle\) pairs, got \[\(0\.6, 'left'\)\]"),
        ([(0.6, 0.0), (-0.5, 1.0)], r"got follower 1 at radius -0\.5, angle 1\.0 rad"),
        ([(0.6, 0.0), (0.6, 2.0), (math.inf, 0.0)], r"got follower 2 at radius inf, angle 0\.0 rad"),
        ([(0.6, math.nan)], r"got follower 0 at radius 0\.6, angle nan rad"),
    ],
)
def test_bad_custom_slots_are_refused_naming_the_follower(followers, message):
    """Two (r, phi, extra) triples read as three slots before; a bad radius or angle is named with its follower."""
    with pytest.raises(FormationError, match=rf"custom formation: .*{message}"):
        make_shape("custom", followers=followers)
