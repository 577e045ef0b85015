"""CSMC, SMC and flocking: Eq. 9 and Eq. 10 checked independently, invariances, safety, closed loop."""

import math
from dataclasses import asdict, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from csmc.comm import Comm
from csmc.controllers import CONTROLLERS, CommandLimits, FollowerController, make_controllers
from csmc.formation import Formation, make_shape
from csmc.graph import build_topology
from csmc.runner import run
from csmc.types import LeaderState, Pose2D, RobotState, Twist2D
from tests.conftest import make_scenario

DT = 0.02
LIMITS = CommandLimits()
small = st.floats(-1, 1, allow_nan=False)


def _tick(controllers, topo, states, leader, formation, t=0.0):
    desired = formation.desired(leader, t)
    msgs = [c.observe(s, leader, d) for c, s, d in zip(controllers, states, desired, strict=True)]
    inbox = Comm(topo).exchange(msgs)
    return [c.command(inbox[i]) for i, c in enumerate(controllers)], msgs


def _state(i, x, y, th, vx=0.0, vy=0.0, w=0.0):
    return RobotState(f"r{i}", 0.0, Pose2D(x, y, th), Twist2D(vx, vy, w))


@settings(max_examples=50, deadline=None)
@given(st.lists(small, min_size=12, max_size=12))
def test_eq9_matches_numerical_derivative_of_eq7(p):
    """Leader and follower move with constant body twists; d/dt of e_f (Eq. 7) equals Eq. 9."""
    lvx, lvy, lw, fvx, fvy, fw, fx, fy, fth, lth, s0, ds = p
    formation = Formation(make_shape("triangle", 3, 0.6))
    topo = build_topology("complete", 3)
    ctrl = make_controllers("csmc", topo, LIMITS, DT)[0]

    def pose_at(t, x0, y0, th0, vx, vy, w):
        from csmc.kinematics import integrate_twist

        return Pose2D(*integrate_twist(x0, y0, th0, vx, vy, w, t))

    def e_f_at(t):
        lead = LeaderState(t, pose_at(t, 0.0, 0.0, lth, lvx, lvy, lw), Twist2D(lvx, lvy, lw), 1 + 0.2 * s0 + ds * t, ds)
        f = pose_at(t, fx, fy, fth, fvx, fvy, fw)
        msg = ctrl.observe(RobotState("f", t, f, Twist2D(fvx, fvy, fw)), lead, formation.desired(lead, t)[0])
        return np.array(msg.e_f), msg

    t, h = 0.5, 1e-6
    e, msg = e_f_at(t)
    numeric = (e_f_at(t + h)[0] - e_f_at(t - h)[0]) / (2 * h)
    if abs(e[2]) > math.pi - 1e-3:
        return  # the wrapped heading error jumps at +-pi
    ex, ey, _ = msg.e_f
    model = np.array([fw * ey, -fw * ex, 0.0]) + np.array(msg.v_d_prime) - np.array([fvx, fvy, fw])
    np.testing.assert_allclose(numeric, model, atol=1e-5)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["complete", "ring", "chain", "star"]), st.integers(2, 6), st.data())
def test_consensus_error_zero_iff_tracking_errors_zero(name, n, data):
    topo = build_topology(name, n)
    formation = Formation(make_shape("polygon", n, 0.7))
    leader = LeaderState(0.0, Pose2D(1.0, -2.0, 0.3), Twist2D(0.2, 0.0, 0.1))
    desired = formation.desired(leader, 0.0)
    exact = [_state(i, q.x, q.y, q.theta) for i, (q, _) in enumerate(desired)]
    ctrls = make_controllers("csmc", topo, LIMITS, DT)
    _tick(ctrls, topo, exact, leader, formation)
    assert all(c.e_c == (0.0, 0.0, 0.0) for c in ctrls)
    k = data.draw(st.integers(0, n - 1))
    moved = list(exact)
    moved[k] = _state(k, exact[k].pose.x + 0.05, exact[k].pose.y, exact[k].pose.theta)
    ctrls = make_controllers("csmc", topo, LIMITS, DT)
    _tick(ctrls, topo, moved, leader, formation)
    e_f = np.zeros((n, 3))
    c, s = math.cos(moved[k].pose.theta), math.sin(moved[k].pose.theta)
    e_f[k] = [-0.05 * c, 0.05 * s, 0.0]  # Q(theta_f) (-0.05, 0, 0)
    expected = np.kron(topo.l_ff, np.eye(3)) @ e_f.ravel()  # Eq. 10 computed with the Kronecker product
    np.testing.assert_allclose(np.ravel([c.e_c for c in ctrls]), expected, atol=1e-12)


def _world(seed, n=3):
    rng = np.random.default_rng(seed)
    leader = LeaderState(
        0.0, Pose2D(*rng.uniform(-2, 2, 2), rng.uniform(-3, 3)), Twist2D(*rng.uniform(-0.3, 0.3, 3)), 0.9, 0.05
    )
    formation = Formation(make_shape("polygon", n, 0.6))
    states = [
        _state(i, q.x + dx, q.y + dy, q.theta + dth, *rng.uniform(-0.2, 0.2, 3))
        for i, ((q, _), (dx, dy, dth)) in enumerate(
            zip(formation.desired(leader, 0.0), rng.uniform(-0.3, 0.3, (n, 3)), strict=True)
        )
    ]
    return leader, formation, states


def _transform(pose, a, tx, ty):
    c, s = math.cos(a), math.sin(a)
    return Pose2D(c * pose.x - s * pose.y + tx, s * pose.x + c * pose.y + ty, pose.theta + a)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(CONTROLLERS)), st.integers(0, 10_000), st.floats(-math.pi, math.pi), small, small)
def test_world_rotation_and_translation_leave_body_commands_unchanged(name, seed, a, tx, ty):
    """Scans are in the sensor frame, so they stay as they are: flocking must turn them with the robot."""
    topo = build_topology("complete", 3)
    leader, formation, states = _world(seed)
    states = [replace(s, scan=_scan(_post(360, 0.3, 40 * i - 60))) for i, s in enumerate(states)]
    ref = []
    moved = []
    for world_leader, world_states in (
        (leader, states),
        (
            LeaderState(0.0, _transform(leader.pose, a, tx, ty), leader.velocity, leader.scale, leader.scale_rate),
            [RobotState(s.name, 0.0, _transform(s.pose, a, tx, ty), s.twist, s.scan) for s in states],
        ),
    ):
        ctrls = make_controllers(name, topo, LIMITS, DT)
        out = []
        for k in range(3):  # several ticks, so neighbours' last commands and integrals matter
            cmds, _ = _tick(ctrls, topo, world_states, world_leader, formation, k * DT)
            out.append([u.as_tuple() for u in cmds])
        (ref if not ref else moved).append(out)
    np.testing.assert_allclose(ref[0], moved[0], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(sorted(CONTROLLERS)), st.integers(0, 10_000), st.permutations(range(4)))
def test_permuting_robot_indices_permutes_commands(name, seed, perm):
    rng = np.random.default_rng(seed)
    n = 4
    adjacency = (rng.random((n, n)) < 0.5).astype(float)
    np.fill_diagonal(adjacency, 0)
    leader, formation, states = _world(seed, n)
    topo = build_topology(adjacency, n)
    shape = formation.shape
    perm = list(perm)
    p_topo = build_topology(adjacency[np.ix_(perm, perm)], n)
    p_formation = Formation(type(shape)(shape.radius[perm], shape.angle[perm]))
    p_states = [states[j] for j in perm]
    base = make_controllers(name, topo, LIMITS, DT)
    permuted = make_controllers(name, p_topo, LIMITS, DT)
    for k in range(3):
        cmds, _ = _tick(base, topo, states, leader, formation, k * DT)
        p_cmds, _ = _tick(permuted, p_topo, p_states, leader, p_formation, k * DT)
        np.testing.assert_allclose([cmds[j].as_tuple() for j in perm], [u.as_tuple() for u in p_cmds], atol=1e-12)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_bad_input_gives_zero_twist_and_a_fault(name, bad):
    topo = build_topology("complete", 3)
    leader, formation, states = _world(1)
    states[1] = _state(1, bad, 0.0, 0.0)
    ctrls = make_controllers(name, topo, LIMITS, DT)
    cmds, msgs = _tick(ctrls, topo, states, leader, formation)
    assert cmds[1] == Twist2D() and ctrls[1].fault is not None and ctrls[1].fault_count == 1
    assert not msgs[1].valid
    assert all(u.is_finite() for u in cmds)
    cmds, _ = _tick(ctrls, topo, _world(1)[2], leader, formation)
    assert ctrls[1].fault is None and cmds[1] != Twist2D()


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(CONTROLLERS)), st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=9, max_size=9))
def test_commands_are_always_finite_and_within_limits(name, p):
    topo = build_topology("complete", 3)
    leader = LeaderState(0.0, Pose2D(), Twist2D(0.3, 0, 0.2))
    formation = Formation(make_shape("triangle"))
    states = [_state(i, p[3 * i], p[3 * i + 1], p[3 * i + 2]) for i in range(3)]
    ctrls = make_controllers(name, topo, LIMITS, DT)
    for _ in range(3):
        cmds, _ = _tick(ctrls, topo, states, leader, formation)
        for u in cmds:
            assert u.is_finite()
            assert math.hypot(u.vx, u.vy) <= LIMITS.max_speed + 1e-9 and abs(u.omega) <= LIMITS.max_omega + 1e-9
            assert max(map(abs, LIMITS.geometry.inverse(u))) <= LIMITS.max_wheel_speed + 1e-9


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_closed_loop_converges_from_a_perturbed_start(name):
    scenario = make_scenario(controller=name, duration=25)
    result = run(scenario, "kinematic")
    e_d = np.linalg.norm(
        np.diff(result.log.arrays()["poses"][..., :2] - result.log.arrays()["targets"][..., :2], axis=0), axis=-1
    )
    err = np.linalg.norm(result.log.arrays()["poses"][..., :2] - result.log.arrays()["targets"][..., :2], axis=-1)
    heading = np.abs(
        np.angle(np.exp(1j * (result.log.arrays()["poses"][..., 2] - result.log.arrays()["targets"][..., 2])))
    )
    assert err[0].mean() > 0.08 and heading[0].max() > 0.05  # it did start perturbed
    assert err[-50:].max() < 0.03, f"{name} did not converge: final errors {err[-1]}"
    assert heading[-50:].max() < 0.02, f"{name}: headings did not converge: {heading[-1]}"
    assert np.isfinite(e_d).all() and result.faults == 0


def test_csmc_integral_stays_within_its_bound():
    scenario = make_scenario(
        controller="csmc", duration=15, gains={"csmc": {"i_max": 0.02}}, start={"position_noise": 0.4}
    )
    seen = []
    from csmc.controllers.csmc import CSMC

    original = CSMC._control

    def spy(self, own, peers):
        u = original(self, own, peers)
        seen.append(list(self.integral))
        return u

    CSMC._control = spy
    try:
        run(scenario, "kinematic")
    finally:
        CSMC._control = original
    seen = np.abs(np.array(seen))
    assert seen.max() <= 0.02 + 1e-15
    assert seen.max() == pytest.approx(0.02)  # the bound was reached, so the clamp was exercised


def _scan(ranges):
    """A 360-degree LaserScan of `ranges`, beam k at -180 + k * 360 / n degrees."""
    from csmc.types import LaserScan

    return LaserScan(0.0, "lidar", -math.pi, 2 * math.pi / len(ranges), 0.05, 8.0, np.asarray(ranges, float))


def _flocking_command(ranges=None, radius=None, gains=None, sensor_offset=None, velocity=(0.0, 0.0)):
    """Follower 0's first flocking command at its slot with `ranges`; `velocity` is its own (integrated) p_i."""
    topo = build_topology("complete", 3)
    formation = Formation(make_shape("triangle", 3, radius) if radius else make_shape("triangle"))
    leader = LeaderState(0.0, Pose2D(), Twist2D())
    desired = formation.desired(leader, 0.0)
    scan = None if ranges is None else _scan(ranges)
    states = [RobotState(f"r{i}", 0.0, q, Twist2D(), scan if i == 0 else None) for i, (q, _) in enumerate(desired)]
    ctrls = make_controllers("flocking", topo, LIMITS, DT, gains, sensor_offset)
    ctrls[0]._v = velocity
    return _tick(ctrls, topo, states, leader, formation)[0][0]


def _wall(beams, distance, facing_deg):
    """Ranges of a straight wall `distance` away, its normal at `facing_deg` from the sensor's x axis."""
    a = -math.pi + 2 * math.pi * np.arange(beams) / beams - math.radians(facing_deg)
    with np.errstate(divide="ignore"):
        return np.where(np.cos(a) > 1e-9, distance / np.cos(a), np.inf)


def _post(beams, distance, facing_deg):
    """Ranges of one return `distance` away at `facing_deg`, nothing elsewhere."""
    r = np.full(beams, np.inf)
    r[round((facing_deg + 180) * beams / 360) % beams] = distance
    return r


def test_flocking_takes_returns_off_its_neighbours_for_alpha_agents_not_beta_agents():
    """A neighbour 0.43 m away is spaced by the alpha-lattice; its LiDAR return is no obstacle on top of it."""
    body = 0.433 - 0.15  # the near face of a 0.15 m body 0.433 m away (side of the 0.25 m triangle)
    toward_neighbour, toward_nothing = 150, 90  # follower 1 lies at 150 degrees from follower 0
    assert _flocking_command(_post(360, body, toward_neighbour), 0.25) == _flocking_command(None, 0.25)
    pushed = _flocking_command(_post(360, body, toward_nothing), 0.25)
    assert pushed.vy < _flocking_command(None, 0.25).vy - 1e-3  # a real obstacle there pushes away


def test_flocking_beta_agents_push_away_from_scan_returns_within_d_beta():
    assert _flocking_command(_post(360, 0.3, 0)).vx < -1e-3  # an obstacle 0.3 m ahead pushes the follower back
    assert _flocking_command(_post(360, 0.8, 0)) == _flocking_command(np.full(360, np.inf))  # beyond d_beta = 0.5 m
    too_close = _flocking_command(_post(360, -math.inf, 0))  # REP-117: too close to measure, within range_min
    assert too_close == _flocking_command(_post(360, 0.05, 0)) and too_close.vx < -1e-4


@pytest.mark.parametrize("facing", [0, 180, 90])  # 180: the wall straddles the scan's seam (beam 0 at -180 deg)
def test_flocking_sees_a_wall_as_one_beta_agent_whatever_the_beam_count(facing):
    """Olfati-Saber's beta-agent is the agent's projection on the obstacle: one per wall, not one per beam."""
    post = _flocking_command(_post(360, 0.3, facing))
    assert post != _flocking_command(None)
    for beams in (96, 360, 1440):  # each has a beam along the wall's normal
        assert _flocking_command(_wall(beams, 0.3, facing)) == pytest.approx(post, abs=1e-12)


def test_flocking_counts_each_obstacle_once():
    """Walls ahead and behind push equally and cancel; a range step smaller than obstacle_gap is one obstacle."""
    free = _flocking_command(None)
    both = _flocking_command(np.minimum(_wall(360, 0.3, 0), _wall(360, 0.3, 180)))
    assert both.vx == pytest.approx(free.vx, abs=1e-9) and _flocking_command(_wall(360, 0.3, 0)).vx < free.vx - 1e-3
    near, stepped = _post(360, 0.25, 0), np.full(360, np.inf)
    stepped[170:180] = 0.45  # the beams just right of the near return meet a farther surface, 0.2 m behind it
    stepped = np.minimum(stepped, near)
    assert _flocking_command(stepped) == _flocking_command(near)  # 0.2 m < obstacle_gap: one obstacle
    split = _flocking_command(stepped, gains={"obstacle_gap": 0.1})
    assert split.vx < _flocking_command(near, gains={"obstacle_gap": 0.1}).vx - 1e-6  # two obstacles push more


def test_flocking_places_returns_from_the_lidar_mount():
    """A LiDAR 0.1 m ahead of the base centre that reads 0.2 m sees what a centred one reads at 0.3 m."""
    mounted = _flocking_command(_post(360, 0.2, 0), sensor_offset=Pose2D(0.1, 0.0, 0.0))
    assert mounted == pytest.approx(_flocking_command(_post(360, 0.3, 0)), abs=1e-12)
    assert mounted != _flocking_command(_post(360, 0.2, 0))


WIDE = CommandLimits(max_speed=1e3, max_omega=1e3, max_wheel_speed=1e9)  # no limit binds: the raw control law


def _sliding_mode_reference(msgs, topo, u_prev, integral, gains, consensus):
    """Eq. 10-20 for all followers at once, in matrix form, from the messages' e_f, omega_f and v'_d."""
    e_f = np.array([m.e_f for m in msgs])
    w = np.array([m.omega_f for m in msgs])
    v = np.array([m.v_d_prime for m in msgs])
    c = np.asarray(gains.c)
    g = v + e_f / c + np.column_stack((w * e_f[:, 1], -w * e_f[:, 0], np.zeros(len(w))))  # Eq. 14-16 bracket
    if consensus:
        a, d = topo.adjacency, topo.in_degree
        e_c = topo.l_ff @ e_f  # Eq. 10: (L_ff kron I3) e_f, row by row
    else:
        a, d, e_c = np.zeros_like(topo.adjacency), np.ones(topo.n), e_f
    step = np.clip(integral + e_c * DT, -gains.i_max, gains.i_max)
    integral = np.where(np.abs(e_c) < gains.epsilon, 0.0, step)  # Eq. 20
    sigma = c * e_c + integral  # Eq. 12
    u = g - (a @ (g - u_prev)) / d[:, None] + (gains.k / d)[:, None] * sigma / (np.abs(sigma) + gains.delta)
    return u, integral, e_c


@pytest.mark.parametrize("name", ["csmc", "smc"])
def test_sliding_mode_commands_match_eq_10_to_20_computed_by_hand(name):
    """Three ticks on a weighted directed graph (D_i of 2 and 2.5), a turning leader and a moving formation."""
    from csmc.controllers import SlidingModeGains

    adjacency = [[0, 0.5, 0, 1], [1, 0, 1, 0], [0, 2, 0, 0], [0, 0, 1, 0]]
    topo = build_topology(adjacency, 4, [1.0, 0.0, 0.5, 1.0])
    gains = SlidingModeGains(c=(0.4, 0.5, 0.7), k=0.08, delta=0.03, epsilon=0.06, i_max=0.012)
    ctrls = make_controllers(name, topo, WIDE, DT, asdict(gains))
    u_prev, integral = np.zeros((4, 3)), np.zeros((4, 3))
    reset = clamped = False
    for k in range(3):
        leader, formation, states = _world(7 + k, 4)
        cmds, msgs = _tick(ctrls, topo, states, leader, formation, k * DT)
        before = integral
        u, integral, e_c = _sliding_mode_reference(msgs, topo, u_prev, integral, gains, name == "csmc")
        np.testing.assert_allclose([q.as_tuple() for q in cmds], u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([c.e_c for c in ctrls], e_c, atol=1e-14)
        u_prev = u
        reset |= bool(((np.abs(e_c) < gains.epsilon) & (before != 0)).any())
        clamped |= bool((np.abs(integral) == gains.i_max).any())
    assert reset and clamped  # the dead zone emptied an integral, and the bound held one
    assert set(topo.in_degree.tolist()) == {2.0, 2.5}  # D_i != 1: the 1/D_i and K/D_i scalings mattered
    assert any(abs(m.omega_f) > 0.05 for m in msgs)  # the omega_f cross terms mattered


def test_base_wraps_the_heading_error_and_reports_the_limited_command_as_u():
    topo = build_topology("complete", 3)
    leader = LeaderState(0.0, Pose2D(0.0, 0.0, 3.1), Twist2D())
    formation = Formation(make_shape("triangle"))
    desired = formation.desired(leader, 0.0)
    states = [RobotState(f"r{i}", 0.0, Pose2D(q.x + 2.0, q.y, -3.1), Twist2D()) for i, (q, _) in enumerate(desired)]
    ctrls = make_controllers("csmc", topo, LIMITS, DT)
    cmds, msgs = _tick(ctrls, topo, states, leader, formation)
    assert msgs[0].e_f[2] == pytest.approx(6.2 - 2 * math.pi)  # 3.1 - (-3.1), wrapped
    assert math.hypot(cmds[0].vx, cmds[0].vy) == pytest.approx(LIMITS.max_speed)  # 2 m off: the limit binds
    assert all(c.last_command == u.as_tuple() for c, u in zip(ctrls, cmds, strict=True))  # the u_j neighbours see


def _first_command(name, topo, world, edit):
    """Follower 0's first command from fresh controllers, after `edit(inbox, msgs)` changed what reached it."""
    leader, formation, states = world
    ctrls = make_controllers(name, topo, WIDE, DT)
    msgs = [c.observe(s, leader, d) for c, s, d in zip(ctrls, states, formation.desired(leader, 0.0), strict=True)]
    inbox = Comm(topo).exchange(msgs)[0]
    edit(inbox, msgs)
    return ctrls[0].command(inbox)


@pytest.mark.parametrize("name", ["csmc", "flocking"])  # smc hears no one (N_i empty): nothing to count
def test_an_invalid_neighbour_message_counts_as_no_message(name):
    """A message marked invalid (its sender's inputs were not finite) must not steer follower 0 at all."""
    topo, world = build_topology("complete", 3), _world(3)
    invalid = _first_command(name, topo, world, lambda inbox, _: inbox.update({1: replace(inbox[1], valid=False)}))
    absent = _first_command(name, topo, world, lambda inbox, _: inbox.pop(1))
    assert absent != _first_command(name, topo, world, lambda inbox, _: None), "follower 1's message is heard"
    assert invalid == absent


def test_zero_dead_zone_and_zero_heading_gain_are_accepted():
    from csmc.controllers import FlockingGains, SlidingModeGains

    assert SlidingModeGains(epsilon=0.0).epsilon == 0.0 and FlockingGains(k_theta=0.0).k_theta == 0.0


def test_flocking_beta_damping_brakes_motion_toward_an_obstacle_only():
    """u_beta's velocity term (Eq. 53, p_hat - p): the component of p_i toward the obstacle is damped."""
    ahead = _post(360, 0.3, 0)
    toward = _flocking_command(ahead, velocity=(0.3, 0.0)).vx - _flocking_command(None, velocity=(0.3, 0.0)).vx
    still = _flocking_command(ahead).vx - _flocking_command(None).vx
    across = _flocking_command(ahead, velocity=(0.0, 0.3)).vx - _flocking_command(None, velocity=(0.0, 0.3)).vx
    assert toward < still - 1e-3 and across == pytest.approx(still, abs=1e-9)


def test_flocking_refuses_a_above_b_whose_sigmoid_moves_the_lattice_equilibrium():
    """With a > b, phi(0) = ((a + b) sigma_1(c) + a - b) / 2 > 0: a pair would rest off the lattice distance."""
    from csmc.controllers.flocking import FlockingGains, phi_alpha

    with pytest.raises(ValueError, match=r"gains.a: expected at most gains.b .* got a = 5.0, b = 1.0"):
        FlockingGains(a=5.0, b=1.0)
    for a, b in ((1.0, 5.0), (5.0, 5.0)):  # the bound itself is accepted, and phi(0) = 0 there
        assert phi_alpha(1.0, 10.0, 1.0, FlockingGains(a=a, b=b)) == pytest.approx(0.0, abs=1e-12)


def test_bump_and_phi_alpha_by_hand():
    """rho_h and phi_alpha (Olfati-Saber Eq. 10, 15-16) at points worked out by hand, with a != b."""
    from csmc.controllers.flocking import FlockingGains, bump, phi_alpha

    assert bump(0.1, 0.2) == 1.0 and bump(0.6, 0.2) == pytest.approx(0.5) and bump(1.0, 0.2) == 0.0
    assert bump(1.5, 0.2) == 0.0 and bump(0.2 + 0.8 / 3, 0.2) == pytest.approx(0.75)  # (1 + cos(pi / 3)) / 2
    g = FlockingGains(a=2.0, b=8.0)
    c = 6.0 / math.sqrt(64.0)  # |a - b| / sqrt(4 a b)
    for z in (0.3, 1.0, 2.0):
        phi = 0.5 * ((2.0 + 8.0) * (z - 1.0 + c) / math.sqrt(1 + (z - 1.0 + c) ** 2) + (2.0 - 8.0))
        assert phi_alpha(z, 10.0, 1.0, g) == pytest.approx(phi)  # z / r_alpha < h_alpha: the bump is 1
    assert phi_alpha(1.0, 10.0, 1.0, g) == pytest.approx(0.0, abs=1e-12)  # the lattice distance: no force
    assert phi_alpha(9.9, 10.0, 1.0, g) == pytest.approx(bump(0.99, 0.2) * 0.5 * (10 * _s1(8.9 + c) - 6))


def _s1(z):
    return z / math.sqrt(1 + z * z)


def test_a_wall_stays_one_beta_agent_with_a_beam_dropping_out_or_range_noise():
    """REP-117 NaN (no reading) at the wall's foot, or 1 cm noise (many shallow minima): one agent near the foot."""
    clean, holed = _wall(360, 0.3, 0), _wall(360, 0.3, 0)
    holed[180] = np.nan
    noisy = clean + np.random.default_rng(5).normal(0.0, 0.01, 360)
    push, push_holed, push_noisy = (_flocking_command(r).vx - _flocking_command(None).vx for r in (clean, holed, noisy))
    assert push_holed == pytest.approx(push, rel=0.02)
    assert push_noisy == pytest.approx(push, rel=0.25)  # one agent near the foot, 1 cm nearer or farther


@given(st.floats(0.0, 1e3), st.floats(1e-300, 1e3))
@example(z=429.93437220068245, eps=897.4805713755904)  # a float's ** 0.5 and numpy's sqrt differed in the last bit
def test_the_sigma_norm_keeps_its_digits_for_any_epsilon(z, eps):
    """(sqrt(1 + eps z^2) - 1) / eps, Olfati-Saber's Eq. 8, without its cancellation at small eps."""
    from fractions import Fraction

    from csmc.controllers.flocking import sigma_norm

    exact_sq = 1 + Fraction(eps) * Fraction(z) ** 2  # sqrt to float precision, then the rest exactly
    root = Fraction(math.sqrt(exact_sq))
    root -= (root * root - exact_sq) / (2 * root)  # one Newton step: far below a float's precision
    exact = float((root - 1) / Fraction(eps)) if z else 0.0
    assert sigma_norm(z, eps) == pytest.approx(exact, rel=1e-12, abs=1e-300)
    assert sigma_norm(np.array([z]), eps)[0] == sigma_norm(z, eps)


def _os_sigma_norm(z, eps):
    """Olfati-Saber's sigma-norm as he writes it, (sqrt(1 + eps z^2) - 1) / eps (fine at eps = 0.1)."""
    return (math.sqrt(1 + eps * z * z) - 1) / eps


def _os_bump(z, h):
    """Olfati-Saber's rho_h: 1 on [0, h), (1 + cos(pi (z - h) / (1 - h))) / 2 on [h, 1], 0 beyond."""
    if z < h:
        return 1.0
    return 0.5 * (1 + math.cos(math.pi * (z - h) / (1 - h))) if z <= 1 else 0.0


def _olfati_saber_u(g, q, p, alphas, betas, q_r, p_r):
    """Algorithm 3's u_i = u_alpha + u_beta + u_gamma for an agent at q with velocity p (world frame).

    alphas: (q_j, p_j, d_ij) of each neighbour; betas: return points, each the nearest point of a wall,
    so p_hat = (I - a a^T) p with a the unit vector toward it.
    """
    eps = g.epsilon
    c = abs(g.a - g.b) / math.sqrt(4 * g.a * g.b)
    u = np.zeros(2)
    for q_j, p_j, d in alphas:
        r_alpha, d_alpha = _os_sigma_norm(g.kappa * d, eps), _os_sigma_norm(d, eps)
        diff = q_j - q
        z = _os_sigma_norm(math.hypot(*diff), eps)
        a_ij = _os_bump(z / r_alpha, g.h_alpha)
        phi = 0.5 * ((g.a + g.b) * _s1(z - d_alpha + c) + g.a - g.b)
        u += g.c1_alpha * a_ij * phi * diff / math.sqrt(1 + eps * diff @ diff) + g.c2_alpha * a_ij * (p_j - p)
    d_beta = _os_sigma_norm(g.d_beta, eps)
    for y in betas:
        diff = y - q
        z = _os_sigma_norm(math.hypot(*diff), eps)
        b_ik = _os_bump(z / d_beta, g.h_beta)
        a_k = diff / math.hypot(*diff)
        p_hat = p - (a_k @ p) * a_k
        u += g.c1_beta * b_ik * (_s1(z - d_beta) - 1) * diff / math.sqrt(1 + eps * diff @ diff)
        u += g.c2_beta * b_ik * (p_hat - p)
    e = q - q_r
    return u - g.c1_gamma * e / math.sqrt(1 + e @ e) - g.c2_gamma * (p - p_r)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_flocking_commands_match_olfati_saber_algorithm_3_computed_by_hand(seed):
    """Two ticks of three followers around a turning, scaling leader, follower 0 with one LiDAR return within d_beta:
    lattice at the slots' distances s |p_i - p_j|, gamma-agent at q_d with velocity dq_d/dt (Eq. 2-4), heading
    omega_l + k_theta (theta_l - theta_i), p_i the integrated u, the command p_i in the body frame."""
    from csmc.controllers import FlockingGains

    rng = np.random.default_rng(seed)
    slots = [(0.6, 0.0), (0.5, 2.2), (0.7, -2.0)]  # three different edge lengths
    formation = Formation(make_shape("custom", followers=slots))
    topo = build_topology("complete", 3)
    lx, ly, lth = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3)
    lv = rng.uniform(-0.3, 0.3, 3)
    s, s_dot = rng.uniform(0.7, 1.1), rng.uniform(-0.1, 0.1)
    leader = LeaderState(0.0, Pose2D(lx, ly, lth), Twist2D(*lv), s, s_dot)
    rot = np.array([[math.cos(lth), -math.sin(lth)], [math.sin(lth), math.cos(lth)]])
    offsets = np.array([(r * math.cos(phi), r * math.sin(phi)) for r, phi in slots])
    q_r = np.array([lx, ly]) + s * offsets @ rot.T  # Eq. 2 with scale
    p_r = (lv[:2] + lv[2] * s * offsets @ np.array([[0.0, 1.0], [-1.0, 0.0]]) + s_dot * offsets) @ rot.T  # Eq. 4
    q = q_r + rng.uniform(-0.15, 0.15, (3, 2))
    th = lth + rng.uniform(-0.5, 0.5, 3)
    twist = rng.uniform(-0.3, 0.3, (3, 3))
    p_meas = np.array(
        [
            [math.cos(t) * vx - math.sin(t) * vy, math.sin(t) * vx + math.cos(t) * vy]
            for t, (vx, vy, _) in zip(th, twist, strict=True)
        ]
    )
    beam, reach = int(rng.integers(360)), rng.uniform(0.1, 0.45)
    bearing = th[0] - math.pi + beam * 2 * math.pi / 360
    post = q[0] + reach * np.array([math.cos(bearing), math.sin(bearing)])
    assume(min(math.hypot(*(post - q[j])) for j in (1, 2)) > 0.2 + 1e-6)  # not on a neighbour (neighbour_radius)
    ranges = np.full(360, np.inf)
    ranges[beam] = reach
    states = [
        RobotState(f"r{i}", 0.0, Pose2D(*q[i], th[i]), Twist2D(*twist[i]), _scan(ranges) if i == 0 else None)
        for i in range(3)
    ]
    g = FlockingGains()
    ctrls = make_controllers("flocking", topo, WIDE, DT)
    p = np.zeros((3, 2))
    for k in range(2):
        cmds, _ = _tick(ctrls, topo, states, leader, formation, k * DT)
        for i in range(3):
            alphas = [(q[j], p_meas[j], s * math.hypot(*(offsets[i] - offsets[j]))) for j in range(3) if j != i]
            p[i] = p[i] + DT * _olfati_saber_u(g, q[i], p[i], alphas, [post] if i == 0 else [], q_r[i], p_r[i])
            c, sn = math.cos(th[i]), math.sin(th[i])
            expected = (c * p[i, 0] + sn * p[i, 1], -sn * p[i, 0] + c * p[i, 1], lv[2] + g.k_theta * (lth - th[i]))
            np.testing.assert_allclose(cmds[i].as_tuple(), expected, rtol=1e-9, atol=1e-12)


def test_a_saturated_flocking_follower_brakes_as_soon_as_it_reaches_its_slot():
    """p_i is the clamped command, no wind-up: at q_r with p_r = 0, Algorithm 3 gives p_i (1 - c2_gamma dt)."""
    from csmc.controllers import FlockingGains

    topo = build_topology([[0.0]], 1)
    formation = Formation(make_shape("custom", followers=[(0.6, 0.0)]))
    leader = LeaderState(0.0, Pose2D(), Twist2D())
    ctrls = make_controllers("flocking", topo, LIMITS, DT)
    for _ in range(100):  # 5.6 m behind its slot: the speed limit binds
        cmds, _ = _tick(ctrls, topo, [_state(0, -5.0, 0.0, 0.0)], leader, formation)
    assert cmds[0].vx == pytest.approx(LIMITS.max_speed)
    at_slot = _tick(ctrls, topo, [_state(0, 0.6, 0.0, 0.0)], leader, formation)[0][0]
    assert at_slot.as_tuple() == pytest.approx(
        (LIMITS.max_speed * (1 - FlockingGains().c2_gamma * DT), 0.0, 0.0), abs=1e-12
    )


def test_flocking_takes_a_return_beyond_neighbour_radius_of_a_neighbour_for_an_obstacle():
    """neighbour_radius (0.2 m) is a neighbour's body: a return 0.25 m from its centre is a beta-agent and pushes."""
    post = _post(360, 0.25 * math.sqrt(3) - 0.25, 150)  # toward follower 1 (0.433 m away), 0.25 m short of it
    free, pushed = _flocking_command(None, 0.25), _flocking_command(post, 0.25)
    assert pushed.vx > free.vx + 1e-3 and pushed.vy < free.vy - 1e-3  # away from 150 degrees
    assert _flocking_command(post, 0.25, gains={"neighbour_radius": 0.26}) == free


def _observe_with_one_value(ctrl, leader, q_d, v_d, state, k, value):
    """observe() with the k-th of its thirteen inputs (pose, twist, q_d, v_d, leader stamp) replaced by `value`."""
    values = [*state.pose.as_tuple(), *state.twist.as_tuple(), *q_d.as_tuple(), *v_d.as_tuple(), leader.stamp]
    values[k] = value
    state = RobotState(state.name, state.stamp, Pose2D(*values[0:3]), Twist2D(*values[3:6]))
    leader = replace(leader, stamp=values[12])
    return ctrl.observe(state, leader, (Pose2D(*values[6:9]), Twist2D(*values[9:12])))


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("k", range(13))
def test_each_non_finite_input_invalidates_the_message_and_zeroes_the_command(name, k):
    """Any one non-finite input is bad input: neighbours must not get it as a valid message (Eq. 7-9 would carry it)."""
    topo = build_topology("complete", 3)
    leader, formation, states = _world(5)
    (q_d, v_d) = formation.desired(leader, 0.0)[0]
    ctrl = make_controllers(name, topo, LIMITS, DT)[0]
    assert _observe_with_one_value(ctrl, leader, q_d, v_d, states[0], k, 0.5).valid and ctrl.fault is None
    msg = _observe_with_one_value(ctrl, leader, q_d, v_d, states[0], k, math.nan)
    assert not msg.valid and ctrl.fault is not None and ctrl.fault_count == 1
    assert ctrl.command({}) == Twist2D() and ctrl.last_command == (0.0, 0.0, 0.0)


class _Fixed(FollowerController):
    """A control law that returns a given (vx, vy, omega), to exercise the base class's safety net alone."""

    def __init__(self, u):
        super().__init__(0, build_topology("complete", 3), LIMITS, DT)
        self.u = u

    def _control(self, own, peers):
        return self.u


@pytest.mark.parametrize("u", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, math.nan), (0.0, 0.0, -math.inf)])
def test_a_non_finite_component_of_any_control_law_is_a_fault_and_a_zero_twist(u):
    """The limits would clamp an infinite omega to max_omega and pass NaN on: the net must catch every component."""
    leader, formation, states = _world(2)
    ctrl = _Fixed((0.1, 0.0, 0.1))
    ctrl.observe(states[0], leader, formation.desired(leader, 0.0)[0])
    assert ctrl.command({}) == Twist2D(0.1, 0.0, 0.1) and ctrl.fault is None
    ctrl.u = u
    ctrl.observe(states[0], leader, formation.desired(leader, 0.0)[0])
    assert ctrl.command({}) == Twist2D() and ctrl.last_command == (0.0, 0.0, 0.0)
    assert "non-finite command" in ctrl.fault and ctrl.fault_count == 1


@pytest.mark.parametrize("name", ["csmc", "flocking"])  # smc hears no one (N_i empty): nothing to ignore
def test_a_message_from_a_follower_that_is_not_a_neighbour_is_ignored(name):
    """Decentralised: follower 0 of a chain hears only follower 1, whatever else reaches its inbox."""
    topo, world, heard = build_topology("chain", 3), _world(4), []
    assert topo.neighbours(0) == [1]
    plain = _first_command(name, topo, world, lambda inbox, _: heard.append(set(inbox)))
    assert plain != _first_command(name, topo, world, lambda inbox, _: inbox.clear()), "follower 1 is heard"
    assert heard == [{1}] and plain == _first_command(name, topo, world, lambda inbox, msgs: inbox.update({2: msgs[2]}))


@pytest.mark.parametrize(
    ("given", "key"),
    [
        ({"c": (0.5, 0.5, 0.5, 0.5)}, "gains.c"),
        ({"c": (0.5, 0.5)}, "gains.c"),
        ({"delta": 0.0}, "gains.delta"),
        ({"k": 0.0}, "gains.k"),
        ({"i_max": 0.0}, "gains.i_max"),
        ({"epsilon": -0.01}, "gains.epsilon"),
    ],
)
def test_sliding_mode_gains_refuse_a_value_the_law_cannot_use_naming_it(given, key):
    """delta = 0 makes Eq. 18 0/0 at sigma = 0, and a fourth weight in C would be dropped without a word."""
    from csmc.controllers import SlidingModeGains

    with pytest.raises(ValueError, match=rf"^{key}: expected"):
        SlidingModeGains(**given)
