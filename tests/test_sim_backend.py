"""The pybullet backend's contract: registry, clocks, determinism, odometry, collisions, start checks, limits."""

from __future__ import annotations

import math
import re

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmc.robot import Backend, Robot, backend_factory, create_backend
from csmc.robot_description import load_geometry
from csmc.scenario import StartSpec, load_scenario, parse_scenario
from csmc.types import Pose2D, Twist2D
from csmc.worldmap import StartBlockedError
from sim.backend import PyBulletBackend
from sim.collisions import ContactCounter
from sim.robot import yaw_of
from sim.world import PRISM_TOLERANCE, StartPoseError, build, mesh_overshoot, prism
from tests.conftest import odometry_twists


def scenario(n: int = 1, robot: dict | None = None, **map_keys):
    followers = [{"radius": 0.6, "angle_deg": 360 * i / n} for i in range(n)]
    data = {
        "name": "t",
        "leader": {"waypoints": [[1, 0]]},
        "formation": {"shape": "custom", "followers": followers},
        "robot": robot or {},
    }
    if map_keys:
        data["map"] = {"bounds": [[-5, -5], [5, 5]], **map_keys}
    return parse_scenario(data)


def test_registered_as_pybullet_and_satisfies_the_protocols():
    assert backend_factory("pybullet") is PyBulletBackend
    b = create_backend("pybullet", load_scenario("open-field"), seed=0)
    try:
        assert isinstance(b, Backend) and all(isinstance(r, Robot) for r in b.robots)
        assert [r.name for r in b.robots] == ["follower0", "follower1", "follower2"]
        assert b.geometry == load_geometry()
        assert b.collisions == 0
        info = p.getConnectionInfo(physicsClientId=b._cid)
        assert info["connectionMethod"] == p.DIRECT  # headless unless gui=True
    finally:
        b.close()
        b.close()  # closing twice is harmless


class FakeClock:
    """sim.backend's time module for a test: the wall clock moves only by sleeps and by `work` (a tick's compute)."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def perf_counter(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s

    def work(self, s: float) -> None:
        self.now += s


def test_realtime_keeps_the_run_to_the_wall_clock_by_waiting_and_catches_up_after_a_slow_tick(monkeypatch):
    """realtime=True (a window's default) waits out each tick's lead, so the run is never ahead of the wall clock;
    after a tick slower than real time it waits no more until the wall clock is caught up."""
    import sim.backend as backend_mod

    clock = FakeClock()
    monkeypatch.setattr(backend_mod, "time", clock)
    b = PyBulletBackend(scenario(3), realtime=True)
    tick = 5 / 240  # a control step of 1/48 s is 5 physics steps exactly: the physics clock moves by it each tick
    try:
        start = clock.now
        for _ in range(10):
            clock.work(0.005)  # a quarter of the tick
            b.step(1 / 48)
            assert clock.now - start == pytest.approx(b.now(), abs=1e-9)  # on the wall clock: waited the rest
        assert clock.sleeps == pytest.approx([tick - 0.005] * 10, abs=1e-9)
        clock.work(0.07)  # one slow tick, 0.07 - tick behind after it
        b.step(1 / 48)
        clock.sleeps.clear()
        for _ in range(3):  # tick - 0.005 caught up a tick: still behind after 3 ticks, so no wait
            clock.work(0.005)
            b.step(1 / 48)
        assert clock.sleeps == []
        clock.work(0.005)
        b.step(1 / 48)
        assert clock.sleeps == pytest.approx([4 * (tick - 0.005) - (0.07 - tick)], abs=1e-9)
        assert clock.now - start == pytest.approx(b.now(), abs=1e-9)
    finally:
        b.close()
    unpaced = PyBulletBackend(scenario(3))
    try:
        clock.sleeps.clear()
        for _ in range(5):
            unpaced.step(0.02)
        assert clock.sleeps == []  # headless runs unpaced by default
    finally:
        unpaced.close()


def test_engine_settings_of_the_issue(monkeypatch):
    sent = {}
    real = p.setPhysicsEngineParameter

    def spy(**kw):
        sent.update(kw)
        return real(**kw)

    monkeypatch.setattr(p, "setPhysicsEngineParameter", spy)  # pybullet does not report these two back
    b = PyBulletBackend(scenario())
    try:
        assert sent["enableConeFriction"] == 0
        assert sent["deterministicOverlappingPairs"] == 1
        params = p.getPhysicsEngineParameters(physicsClientId=b._cid)  # what pybullet reports back
        assert params["fixedTimeStep"] == pytest.approx(1 / 240)
        assert params["numSolverIterations"] == b.solver_iterations == 8
        r = b.robots[0]
        assert len(r.rollers) == 48
        for j in r.rollers:  # passive: the default velocity motor has no force left
            assert p.getJointState(r.body, j, physicsClientId=b._cid)[3] == 0.0
        assert r.wheel_torque == [pytest.approx(0.4)] * 4
    finally:
        b.close()
    other = PyBulletBackend(scenario(), solver_iterations=3)  # the option, not the constant, reaches the engine
    try:
        assert p.getPhysicsEngineParameters(physicsClientId=other._cid)["numSolverIterations"] == 3
    finally:
        other.close()


def _suspended(b: PyBulletBackend):
    """The backend's first robot held 0.5 m up by a fixed constraint: wheels and rollers turn freely in the air."""
    r, cid = b.robots[0], b._cid
    pos, orn = p.getBasePositionAndOrientation(r.body, physicsClientId=cid)
    p.createConstraint(
        r.body, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), (pos[0], pos[1], 0.5), physicsClientId=cid
    )
    for _ in range(240):
        p.stepSimulation(physicsClientId=cid)
    return r, cid


def test_the_hub_motors_torque_limit_binds_on_a_wheel_in_the_air():
    """On the ground traction caps the torque below the motor's 0.4 N m; a free wheel told to jump to speed gets
    exactly the limit, and its first step's speed change is that torque over the wheel's inertia."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    try:
        r, cid = _suspended(b)
        before = [s[1] for s in p.getJointStates(r.body, r.hubs, physicsClientId=cid)]
        r.command(Twist2D(0.6, 0.0, 0.0))  # 15 rad/s at every hub
        p.stepSimulation(physicsClientId=cid)
        after = p.getJointStates(r.body, r.hubs, physicsClientId=cid)
    finally:
        b.close()
    assert [abs(s[3]) for s in after] == [pytest.approx(0.4, rel=1e-6)] * 4
    # hub 1.2e-5 plus 12 rollers at 0.028 m: about 1.3e-4 kg m^2 about the axle, so ~12 rad/s in 1/240 s
    gained = [abs(s[1] - w) for s, w in zip(after, before, strict=True)]
    assert all(8.0 < g < 14.0 for g in gained), gained


def test_passive_rollers_spin_freely():
    """No motor and no damping brakes a roller: one set spinning at 60 rad/s in the air keeps its speed."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    try:
        r, cid = _suspended(b)
        roller = r.rollers[0]
        p.resetJointState(r.body, roller, 0.0, 60.0, physicsClientId=cid)
        for _ in range(240):
            p.stepSimulation(physicsClientId=cid)
        speed = p.getJointState(r.body, roller, physicsClientId=cid)[1]
    finally:
        b.close()
    assert 0.98 * 60.0 <= speed <= 60.0 + 1e-6


def test_robots_stand_settled_at_t0_and_odometry_starts_at_the_true_pose():
    b = PyBulletBackend(scenario(robot={"odometry_noise": 0.05}), starts=[Pose2D(0.3, -0.2, 0.7)])
    try:
        r = b.robots[0]
        s = r.read()
        z0 = p.getBasePositionAndOrientation(r.body, physicsClientId=b._cid)[0][2]
        for _ in range(50):
            b.step(0.02)
        z1 = p.getBasePositionAndOrientation(r.body, physicsClientId=b._cid)[0][2]
    finally:
        b.close()
    assert s.odometry.as_tuple() == pytest.approx(s.pose.as_tuple(), abs=1e-9)
    assert abs(z1 - z0) < 20e-6  # on its rollers already, not still dropping from the spawn height


def test_pybullet_uses_the_urdf_masses_and_inertias():
    import yourdfpy

    from csmc.robot_description import default_urdf_path

    links = {
        link.name: link.inertial
        for link in yourdfpy.URDF.load(str(default_urdf_path()), build_scene_graph=False, load_meshes=False).robot.links
    }
    b = PyBulletBackend(scenario())
    try:
        body, cid = b.robots[0].body, b._cid
        for j in range(-1, p.getNumJoints(body, physicsClientId=cid)):
            name = "base_link" if j < 0 else p.getJointInfo(body, j, physicsClientId=cid)[12].decode()
            mass, _, diag = p.getDynamicsInfo(body, j, physicsClientId=cid)[:3]
            assert mass == pytest.approx(links[name].mass, rel=1e-6), name
            assert diag == pytest.approx(np.diag(links[name].inertia), rel=1e-6), name
    finally:
        b.close()


def test_physics_clock_runs_apart_from_control_and_never_drifts():
    b = PyBulletBackend(scenario())
    try:
        counts = []
        for _ in range(50):
            before = b._steps
            b.step(0.02)
            counts.append(b._steps - before)
        assert set(counts) == {4, 5} and sum(counts[:5]) == 24  # 4.8 physics steps per 50 Hz tick
        assert b._steps == 240 and b.now() == pytest.approx(1.0, abs=1e-12)
        assert b.robots[0].read().stamp == b.now()
    finally:
        b.close()


@pytest.mark.parametrize(("physics", "control"), [(240, 96), (600, 48)])
def test_the_control_clock_meets_half_steps_as_ties_however_long_the_run(physics, control):
    """At 2.5 and 12.5 physics steps a tick every second deadline is a tie, which goes up: k ticks end at step
    ceil(k n) exactly. A float sum of the ticks drifts off that (first at tick 263,419 and 80,973): 300,000 ticks,
    some 26 to 104 hours of control, without the physics."""
    rates = {"physics": physics, "control": control, "lidar": 10}
    b = PyBulletBackend(scenario().model_copy(update={"rates": scenario().rates.model_copy(update=rates)}))
    try:
        twice = 2 * physics // control  # 5 or 25 physics steps per two ticks
        deadlines = [b.control_deadline(1.0 / control) for _ in range(300_000)]
    finally:
        b.close()
    assert deadlines == [(k * twice + 1) // 2 for k in range(1, 300_001)]


@pytest.mark.parametrize(
    ("physics", "control", "lidar", "every"),
    [(240, 50, 50, 1), (240, 50, 25, 2), (240, 50, 10, 5), (240, 96, 96, 1), (240, 96, 19.2, 5), (600, 240, 48, 5)],
)
def test_each_scan_is_taken_at_the_physics_step_nearest_its_time_as_control_ticks_are(physics, control, lidar, every):
    """A LiDAR at the control rate (or a divisor of it) gives every (or every n-th) control tick a scan taken
    at that tick's own physics step: none is overwritten unread or read twice, also where a control tick
    is a half-integer number of physics steps (2.5 at 240/96 Hz) and the two clocks meet at ties."""
    rates = {"physics": physics, "control": control, "lidar": lidar}
    sc = scenario().model_copy(update={"rates": scenario().rates.model_copy(update=rates)})
    b = PyBulletBackend(sc)
    ticks = 10 * control
    try:
        fresh = []
        for k in range(ticks):
            b.step(1.0 / control)
            if b.robots[0].read().scan.stamp == b.now():
                fresh.append(k)
        assert fresh == list(range(every - 1, ticks, every))
        assert b._lidar_ticks == 1 + ticks // every and b.now() == pytest.approx(10.0, abs=1e-12)
    finally:
        b.close()


def noisy():
    return scenario(n=3, robot={"actuator_noise": 0.3, "odometry_noise": 0.02})


def trajectory(seed: int, steps: int = 60) -> list:
    b = PyBulletBackend(noisy(), seed=seed)
    out = []
    try:
        for k in range(steps):
            for i, r in enumerate(b.robots):
                r.command(Twist2D(0.3 * math.cos(k / 10 + i), 0.2, 0.5 * math.sin(k / 7)))
            b.step(0.02)
            for r in b.robots:
                s = r.read()
                out.append((s.pose.as_tuple(), s.twist.as_tuple(), s.odometry.as_tuple(), s.scan.ranges.tobytes()))
    finally:
        b.close()
    return out


def test_same_seed_same_trajectory_bit_for_bit():
    a, b = trajectory(7), trajectory(7)
    assert a == b
    c = trajectory(8)
    assert c != a


def _noise_run(seed: int, actuator: float = 0.0, odometry: float = 0.0, lidar: float = 0.0) -> tuple:
    """Truth, odometry and scans of one robot driven for 0.3 s (LiDAR ticks at 0, 0.1, 0.2 and 0.3 s)."""
    robot = {"actuator_noise": actuator, "odometry_noise": odometry, "lidar_noise": lidar}
    b = PyBulletBackend(scenario(robot=robot, walls=[{"from": [2.0, -2.0], "to": [2.0, 2.0]}]), seed=seed)
    truth, odom, scans = [], [], []
    try:
        r = b.robots[0]
        for _ in range(15):
            r.command(Twist2D(0.3, 0.1, 0.5))
            b.step(0.02)
            s = r.read()
            truth.append(s.pose.as_tuple())
            odom.append(s.odometry.as_tuple())
            scans.append(s.scan.ranges.tobytes())
    finally:
        b.close()
    return truth, odom, scans


def test_each_noise_follows_the_seed_and_draws_from_its_own_stream():
    """The seed picks the actuator, odometry and LiDAR noise alike, and each draws from a stream of its own: the
    encoders' or the LiDAR's noise never changes where the robot drives, and the actuators' noise does."""
    for kind, moves in (("odometry", (False, True, False)), ("lidar", (False, False, True))):
        a, b = _noise_run(1, **{kind: 0.05}), _noise_run(2, **{kind: 0.05})
        assert [x == y for x, y in zip(a, b, strict=True)] == [not m for m in moves], kind
    driven = _noise_run(1, actuator=0.5)
    assert driven[0] != _noise_run(2, actuator=0.5)[0]
    assert _noise_run(1, actuator=0.5, odometry=0.05)[0] == driven[0]  # the encoders draw from another stream


def test_actuator_noise_is_drawn_for_each_wheel_apart():
    """Each hub's target gets its own draw: four wheels sharing one draw would be a bias in vx, not noise."""
    b = PyBulletBackend(scenario(robot={"actuator_noise": 0.3}), seed=5)
    try:
        r = b.robots[0]
        targets = []
        for _ in range(400):
            r.command(Twist2D())
            targets.append(r.wheel_targets)
    finally:
        b.close()
    t = np.array(targets)
    assert t.std(axis=0) == pytest.approx([0.3] * 4, rel=0.15)
    off_diagonal = np.corrcoef(t.T)[~np.eye(4, dtype=bool)]
    assert np.abs(off_diagonal).max() < 0.2


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_the_heading_is_where_the_body_x_axis_points_in_the_plane(roll, pitch, yaw):
    """yaw_of reads the heading of a tilted body as the direction of its x axis seen from above."""
    q = p.getQuaternionFromEuler((roll, pitch, yaw))
    x_axis = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 0]
    assert math.remainder(yaw_of(q) - math.atan2(x_axis[1], x_axis[0]), math.tau) == pytest.approx(0.0, abs=1e-9)


def test_odometry_integrates_the_wheels_and_drifts_only_with_noise():
    for noise, lo, hi in ((0.0, 0.0, 0.05), (0.05, 0.01, 1.0)):
        b = PyBulletBackend(scenario(robot={"odometry_noise": noise}), starts=[Pose2D(0, 0, 0)])
        try:
            r = b.robots[0]
            r.command(Twist2D(0.3, 0.1, 0.3))
            for _ in range(150):
                b.step(0.02)
            s = r.read()
        finally:
            b.close()
        moved = math.hypot(s.pose.x, s.pose.y)
        gap = math.hypot(s.pose.x - s.odometry.x, s.pose.y - s.odometry.y)
        assert moved > 0.5
        assert lo <= gap / moved <= hi, (noise, gap, moved)


def test_odometry_heading_stays_wrapped_and_with_the_truth_past_half_a_turn():
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    try:
        r = b.robots[0]
        r.command(Twist2D(0.0, 0.0, 2.0))
        for _ in range(125):  # 2.5 s at 2 rad/s: about 5 rad, past pi
            b.step(0.02)
        s = r.read()
    finally:
        b.close()
    assert -math.pi < s.odometry.theta <= math.pi and -math.pi < s.pose.theta <= math.pi
    assert s.pose.theta < -0.5  # it did turn past pi (5 rad reads as 5 - 2 pi)
    assert abs(math.remainder(s.odometry.theta - s.pose.theta, math.tau)) < 0.03 * 5.0  # the rollers' slip, 1-3 %


def test_odometry_twist_is_what_the_odometry_pose_integrates():
    runs = []
    for e in (0, 0.05):
        b = PyBulletBackend(scenario(n=2, robot={"odometry_noise": e}), seed=3)
        try:
            runs.append(odometry_twists(b))
        finally:
            b.close()
    assert max(gap for gap, _ in runs) < 1e-12
    noise = runs[1][1] - runs[0][1]  # the same physics: only the encoders' noise differs
    assert 0.02 < noise[..., :2].std() < 0.03  # std odometry_noise / 2 in vx and vy


def test_wheel_speed_limit_scales_the_whole_command():
    b = PyBulletBackend(scenario(robot={"max_wheel_speed": 10.0}))
    try:
        r = b.robots[0]
        r.command(Twist2D(2.0, 1.0, 0.0))
        w = np.array(r.wheel_targets)
        assert np.abs(w).max() == pytest.approx(10.0)
        v = b.geometry.forward(tuple(w))
        assert v.vy / v.vx == pytest.approx(0.5)  # direction kept
        with pytest.raises(ValueError, match="finite twist"):
            r.command(Twist2D(math.nan, 0.0, 0.0))
    finally:
        b.close()


def test_stop_zeroes_the_hub_targets_and_the_robot_comes_to_rest():
    """stop() is the runner's safe end: a robot left on its last targets would drive on after the run."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    try:
        r = b.robots[0]
        r.command(Twist2D(0.4, 0.0, 0.0))
        for _ in range(10):
            b.step(0.02)
        assert r.read().twist.vx > 0.2
        r.stop()
        for _ in range(25):
            b.step(0.02)
        assert r.wheel_targets == (0.0, 0.0, 0.0, 0.0)
        assert abs(r.read().twist.vx) < 0.01
    finally:
        b.close()


def test_noisy_wheel_targets_never_exceed_the_motors_no_load_speed():
    b = PyBulletBackend(scenario(robot={"max_wheel_speed": 34.5, "actuator_noise": 1.0}), seed=4)
    try:
        r = b.robots[0]
        targets = []
        for k in range(50):
            r.command(Twist2D(2.0 * math.cos(k), 2.0 * math.sin(k), 0.0))  # every command at the wheel limit
            targets.append(r.wheel_targets)
    finally:
        b.close()
    assert np.abs(targets).max() == pytest.approx(r.wheel_cap)  # the noise pushes past it, the clip holds
    assert np.all(np.abs(targets) <= r.wheel_cap)


def test_a_speed_step_on_the_ground_is_traction_limited_within_the_motor_limit():
    """On the ground the rollers' grip, not the motor, limits a 0 -> 0.6 m/s step: the hubs spin the wheels up to
    the commanded rim speed within a control tick, and the body, slipping on them, takes a few ticks to follow,
    then holds the commanded speed."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    try:
        r = b.robots[0]
        r.command(Twist2D(0.6, 0.0, 0.0))
        b.step(0.02)
        rims = [abs(s[1]) * b.geometry.wheel_radius for s in p.getJointStates(r.body, r.hubs, physicsClientId=b._cid)]
        speeds = [r.read().twist.vx]
        for _ in range(24):
            b.step(0.02)
            speeds.append(r.read().twist.vx)
    finally:
        b.close()
    assert min(rims) > 0.95 * 0.6  # the motors: 0.4 N m on a wheel's 1.2e-5 kg m^2 and its rollers
    assert speeds[0] < 0.5 * 0.6  # the body: mu g = 7.8 m/s^2 at most, 0.16 m/s in 20 ms
    assert speeds[-1] == pytest.approx(0.6, rel=0.05)


def test_robots_driven_into_each_other_count_one_collision():
    starts = [Pose2D(0.0, 0.0, 0.0), Pose2D(0.5, 0.0, 0.0)]
    b = PyBulletBackend(scenario(n=2), starts=starts)
    try:
        for _ in range(25):
            b.step(0.02)
        assert b.collisions == 0  # standing on rollers is no collision
        b.robots[0].command(Twist2D(0.3, 0.0, 0.0))
        for _ in range(150):  # 3 s pushing: resting contact counts once
            b.step(0.02)
        assert b.collisions == 1
        assert b.contacts.onsets == [tuple(sorted((b.robots[0].body, b.robots[1].body)))]
    finally:
        b.close()


def test_a_robot_into_a_wall_counts_one_collision_per_onset():
    wall = [{"from": [1.0, -2.0], "to": [1.0, 2.0], "thickness": 0.1}]
    b = PyBulletBackend(scenario(walls=wall), starts=[Pose2D(0.0, 0.0, 0.0)])
    try:
        r = b.robots[0]
        for cmd, ticks in (((0.3, 0, 0), 150), ((-0.3, 0, 0), 50), ((0.3, 0, 0), 100)):
            r.command(Twist2D(*cmd))
            for _ in range(ticks):
                b.step(0.02)
        assert b.collisions == 2
        assert b.contacts.onsets[0] == tuple(sorted((r.body, b.obstacles[0].body)))
    finally:
        b.close()


@settings(max_examples=8, deadline=None, derandomize=True)
@given(st.sampled_from(["walls", "boxes", "cylinders"]), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1))
def test_a_start_inside_an_obstacle_is_refused_naming_both(kind, dx, dy):
    start = Pose2D(0.0, 0.0, 0.0)
    obstacle = {
        "walls": {"from": [dx - 1, dy], "to": [dx + 1, dy], "thickness": 0.1},
        "boxes": {"center": [dx, dy], "size": [0.3, 0.3]},
        "cylinders": {"center": [dx, dy], "radius": 0.1},
    }[kind]
    with pytest.raises(StartBlockedError, match=rf"t: follower0 starts at .* clearance to map\.{kind}\[0\]"):
        PyBulletBackend(scenario(**{kind: [obstacle]}), starts=[start])


def test_robots_starting_on_top_of_each_other_are_refused():
    with pytest.raises(StartBlockedError, match="follower0 and follower1 start 0.200 m apart"):
        PyBulletBackend(scenario(n=2), starts=[Pose2D(0, 0, 0), Pose2D(0.2, 0, 0)])


def test_a_clear_start_next_to_an_obstacle_is_accepted():
    box = [{"center": [0.6, 0.0], "size": [0.4, 0.4]}]  # 0.4 m from the robot's centre: clear
    b = PyBulletBackend(scenario(boxes=box), starts=[Pose2D(0.0, 0.0, 0.0)])
    try:
        b.step(0.2)
        pose = b.robots[0].read().pose
        assert math.hypot(pose.x, pose.y) < 0.005 and b.collisions == 0  # placed where asked, touching nothing
    finally:
        b.close()


@pytest.mark.parametrize("gap", [0.0015, 0.0005])
def test_a_start_within_the_meshes_margin_of_a_wall_is_refused_saying_so(gap):
    """Bullet's obstacle meshes stand MESH_MARGIN (1 mm) proud of their faces, and a robot resting against a wall
    stays that far off it: a base box (half width 0.12 m) 1.5 mm clear of a box starts and touches nothing,
    0.5 mm clear it already touches, and the refusal says why."""
    from sim.backend import MESH_MARGIN

    box = [{"center": [0.0, 0.12 + gap + 0.2], "size": [0.6, 0.4]}]
    sc = scenario(robot={"footprint_radius": 0.1}, boxes=box)  # the disc clear either way: the exact check decides
    if gap < MESH_MARGIN:
        with pytest.raises(StartPoseError, match=r"by 0\.0005 m .*mesh stands 1 mm proud of its faces"):
            PyBulletBackend(sc, starts=[Pose2D(0.0, 0.0, 0.0)])
        return
    b = PyBulletBackend(sc, starts=[Pose2D(0.0, 0.0, 0.0)])
    try:
        b.step(0.5)
        assert b.collisions == 0 and not b.contacts.touching
    finally:
        b.close()


def test_collision_shapes_that_overlap_where_the_discs_do_not_are_refused():
    corner = [{"center": [0.155, 0.13], "radius": 0.02}]  # 0.03 m clear of the disc, over the footprint box's corner
    with pytest.raises(StartPoseError, match=r"^t: follower0 starts overlapping map\.cylinders\[0\] by 0\.0"):
        PyBulletBackend(scenario(cylinders=corner), starts=[Pose2D(0, 0, 0)])
    turned = [Pose2D(0, 0, math.pi / 4), Pose2D(0.31, 0, math.pi / 4)]  # discs clear (0.30), boxes' corners not
    with pytest.raises(StartPoseError, match="^t: follower0 starts overlapping follower1"):
        PyBulletBackend(scenario(n=2), starts=turned)


def test_an_overlap_of_collision_shapes_is_refused_by_its_deepest_point_naming_the_start_noise():
    """A manifold's first point may be its shallowest: a disc over the base box's corner (half extents 0.145 x 0.12 m,
    urdf/mecanum.urdf) overlaps it by its radius less its centre's distance to the corner."""
    (cx, cy), r = (0.17, 0.14), 0.04
    depth = r - math.hypot(cx - 0.145, cy - 0.12)
    with pytest.raises(StartPoseError, match=r"follower0 starts overlapping map.cylinders\[0\] by") as err:
        PyBulletBackend(scenario(cylinders=[{"center": [cx, cy], "radius": r}]), starts=[Pose2D(0, 0, 0)])
    reported = float(re.search(r"by (\d\.\d+) m", str(err.value)).group(1))
    assert reported == pytest.approx(depth, abs=0.0016), "within a cylinder prism's overshoot"
    slot = {"center": [0.6 + cx, cy], "radius": r}  # the same, at follower0's slot, its start moved 1 mm
    noisy = scenario(cylinders=[slot]).model_copy(update={"start": StartSpec(position_noise=0.001)})
    with pytest.raises(StartPoseError, match=r"or lower start.position_noise \(0.001 m moved the slots\)"):
        PyBulletBackend(noisy)


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        ({"gui": 1}, TypeError, "gui: expected True or False, got 1"),
        ({"solver_iterations": 0}, ValueError, "solver_iterations: expected a whole number >= 1, got 0"),
        ({"solver_iterations": 2.5}, ValueError, "expected a whole number >= 1, got 2.5"),
        ({"solver_iterations": "8"}, ValueError, "expected a whole number >= 1, got '8'"),
        ({"lidar": "x"}, TypeError, "lidar: expected a csmc.types.LidarSpec, got str"),
        ({"starts": []}, ValueError, "starts: expected at least one start pose"),
        ({"starts": [(0, 0, 0)]}, TypeError, r"starts\[0\]: expected a csmc.types.Pose2D, got \(0, 0, 0\)"),
        ({"starts": [Pose2D(math.nan, 0, 0)]}, StartBlockedError, "follower0 starts at .*; expected a finite pose"),
    ],
)
def test_bad_options_are_refused_before_any_physics_saying_what_was_expected(monkeypatch, options, error, match):
    monkeypatch.setattr(p, "connect", lambda *_: pytest.fail("connected with bad options"))
    with pytest.raises(error, match=match):
        PyBulletBackend(scenario(), **options)


@pytest.mark.parametrize(
    ("env", "match"),
    [
        ({}, r"no X display \(DISPLAY is unset\); expected a desktop session"),
        ({"WAYLAND_DISPLAY": "wayland-0"}, r"no X display \(DISPLAY is unset\)"),  # the GUI is X11 only
        ({"DISPLAY": ":99"}, r"(cannot open the X display|libX11 is not installed to open) DISPLAY=':99'"),  # no server
    ],
)
def test_a_gui_without_a_reachable_x_display_is_refused_instead_of_exiting(monkeypatch, env, match):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(p, "connect", lambda *_: pytest.fail("pybullet's GUI client would exit the process"))
    with pytest.raises(RuntimeError, match=match):
        PyBulletBackend(scenario(), gui=True)


@pytest.mark.parametrize("stage", ["sim.backend.PyBulletRobot", "sim.backend.ContactCounter", "sim.lidar.Lidar.scan"])
def test_a_failure_while_the_world_is_built_disconnects_its_client(monkeypatch, stage):
    """Whatever fails after p.connect, up to and including the first scan, leaves no physics client behind."""
    clients = []
    real = p.connect
    monkeypatch.setattr(p, "connect", lambda *a, **k: clients.append(real(*a, **k)) or clients[-1])

    def fail(*_a, **_k):
        raise KeyboardInterrupt(stage)  # BaseException too: a Ctrl-C while the first batch runs

    monkeypatch.setattr(stage, fail)
    with pytest.raises(KeyboardInterrupt, match=stage):
        PyBulletBackend(scenario())
    assert len(clients) == 1 and not p.isConnected(physicsClientId=clients[0])


def test_wheel_speeds_beyond_the_motors_no_load_speed_and_endless_steps_are_refused():
    with pytest.raises(
        ValueError, match=r"^t: robot.max_wheel_speed 40 rad/s: expected at most .* 34.5 rad/s in .*mecanum.urdf$"
    ):
        PyBulletBackend(scenario(robot={"max_wheel_speed": 40.0}))
    b = PyBulletBackend(scenario())
    try:
        with pytest.raises(ValueError, match="step: expected a finite dt > 0 s, got inf"):
            b.step(math.inf)
    finally:
        b.close()


@pytest.mark.parametrize("radius", [0.05, 0.4, 3.0, 100.0])
def test_cylinders_reach_beyond_the_map_disc_by_at_most_the_mesh_overshoot(radius):
    spec = scenario(cylinders=[{"center": [0.0, 0.0], "radius": radius}]).map
    cid = p.connect(p.DIRECT)
    try:
        build(cid, spec)
        a = np.linspace(0.0, 2 * math.pi, 3601)
        far = 2 * radius * np.column_stack((np.cos(a), np.sin(a), np.full_like(a, 0.2 / radius)))
        hits = p.rayTestBatch(far, far * [0, 0, 1], physicsClientId=cid)  # inward, at the scan plane
        reach = np.array([math.hypot(*h[3][:2]) for h in hits]) - radius
    finally:
        p.disconnect(physicsClientId=cid)
    assert reach.min() > -1e-5  # circumscribed: never inside the map's disc
    assert reach.max() <= mesh_overshoot(spec) + 1e-5
    assert reach.max() > 0.9 * mesh_overshoot(spec)  # the bound is the corners' own reach, not slack
    assert mesh_overshoot(spec) <= PRISM_TOLERANCE  # more sides for a bigger cylinder


@settings(max_examples=30, deadline=None)
@given(st.integers(3, 64), st.floats(0.01, 5.0), st.floats(0.01, 2.0), st.floats(-math.pi, math.pi))
def test_prism_triangles_are_wound_outward(n, radius, height, turn):
    """Every face of an obstacle's prism, sides and caps, has its right-hand normal pointing out of the solid."""
    polygon = [
        (radius * math.cos(turn + math.tau * k / n), radius * math.sin(turn + math.tau * k / n)) for k in range(n)
    ]
    verts, tris = prism(polygon, height)
    v = np.array(verts)
    faces = v[np.array(tris).reshape(-1, 3)]
    normals = np.cross(faces[:, 1] - faces[:, 0], faces[:, 2] - faces[:, 0])
    outward = np.einsum("ij,ij->i", normals, faces.mean(axis=1) - v.mean(axis=0))
    assert len(faces) == 2 * n + 2 * (n - 2) and np.all(outward > 0)


def test_a_cylinder_too_big_for_a_prism_a_world_too_far_out_and_too_low_a_physics_rate_are_refused():
    huge = scenario(cylinders=[{"center": [0.0, 3504.0], "radius": 3500.0}])
    with pytest.raises(
        ValueError, match=r"^t: map\.cylinders\[0\]: radius 3500 m: expected at most 3399 m under pybullet"
    ):
        PyBulletBackend(huge)
    far = parse_scenario({"name": "far", "leader": {"start": [1e7, 0, 0], "waypoints": [[1e7 + 6, 0]]}})
    with pytest.raises(
        ValueError, match=r"far: the leader's path reaches 1e\+07 m from the origin: expected within 10000 m"
    ):
        PyBulletBackend(far)
    wide = parse_scenario({"name": "wide", "leader": {"waypoints": [[6, 0]]}, "scaling": {"s_max": 1e300}})
    with pytest.raises(
        ValueError, match=r"wide: follower0's start reaches 6e\+299 m from the origin: expected within 10000 m"
    ):
        PyBulletBackend(wide)
    box = scenario(boxes=[{"center": [3.0, 4.0], "size": [1.0, 3e4]}])  # its centre near, its far end 15 km out
    with pytest.raises(ValueError, match=r"t: map.boxes\[0\] reaches 15004 m from the origin"):
        PyBulletBackend(box)
    wall = scenario(walls=[{"from": [0.0, 3.0], "to": [2e4, 3.0]}])
    with pytest.raises(ValueError, match=r"t: map.walls\[0\] reaches 20000 m from the origin: expected within 10000 m"):
        PyBulletBackend(wall)
    far_sight = scenario(robot={"lidar_range": [0.12, 1e9]})
    with pytest.raises(
        ValueError, match=r"t: robot.lidar_range up to 1e\+09 m: expected at most 10000 m under pybullet"
    ):
        PyBulletBackend(far_sight)
    slow = scenario().model_copy(update={"rates": scenario().rates.model_copy(update={"physics": 60.0})})
    with pytest.raises(ValueError, match=r"t: rates\.physics 60 Hz: expected at least 240 Hz under pybullet"):
        PyBulletBackend(slow)


def test_bullet_never_finds_a_body_nearer_than_the_horizon_bound_allows():
    """The horizon's slack is a lower bound on Bullet's own distances: to each obstacle (the map's exact
    distance less the margins and the reach) and between robots (the gap less two reaches)."""
    walls = [{"from": [-1.0, 0.8], "to": [1.0, 0.8], "thickness": 0.1}]
    boxes = [{"center": [-0.7, -0.6], "size": [0.3, 0.4], "yaw": 30.0}]
    cylinders = [{"center": [0.7, -0.6], "radius": 0.25}]
    b = PyBulletBackend(
        scenario(n=2, walls=walls, boxes=boxes, cylinders=cylinders), starts=[Pose2D(0, 0, 0), Pose2D(0, -0.6, 0)]
    )
    rng = np.random.default_rng(5)
    cid, (r0, r1) = b._cid, b.robots
    tight = math.inf
    try:
        for _ in range(300):
            x, y, yaw = rng.uniform(-1.2, 1.2), rng.uniform(-1.0, 0.7), rng.uniform(-math.pi, math.pi)
            p.resetBasePositionAndOrientation(r0.body, (x, y, 0.05), p.getQuaternionFromEuler((0, 0, yaw)), cid)
            other = r1.truth()[0]
            for o in b.obstacles:
                for c in p.getClosestPoints(r0.body, o.body, 0.3, physicsClientId=cid):
                    bound = b.world.distance(np.array([x, y])) - b._map_margin - b._reach
                    assert c[8] >= bound, (x, y, yaw, o.key)
                    tight = min(tight, c[8] - bound)
            for c in p.getClosestPoints(r0.body, r1.body, 0.3, physicsClientId=cid):
                assert c[8] >= math.hypot(x - other.x, y - other.y) - 2 * b._reach, (x, y, yaw)
    finally:
        b.close()
    assert tight < 0.01  # and a close one: the margins are not slack for its own sake


def test_a_lone_robot_far_from_everything_makes_no_contact_query(monkeypatch):
    b = PyBulletBackend(scenario(), starts=[Pose2D(0, 0, 0)])
    calls = []
    monkeypatch.setattr(b.contacts, "update", lambda: calls.append(b.now()))
    try:
        b.robots[0].command(Twist2D(0.3, 0.0, 0.0))
        for _ in range(50):
            b.step(0.02)
    finally:
        b.close()
    assert calls == []


def test_robots_meeting_corner_first_at_full_wheel_speed_count_every_onset(monkeypatch):
    """Two robots turned 45 degrees strafe into each other at the motors' no-load speed, and one drives into
    a wall: the watched count equals a count at every physics step."""
    walls = [{"from": [-2.0, 1.2], "to": [2.0, 1.2], "thickness": 0.1}]
    starts = [Pose2D(-0.6, 0, math.pi / 4), Pose2D(0.6, 0, math.pi / 4), Pose2D(0, 0.6, 0)]
    b = PyBulletBackend(scenario(n=3, walls=walls, robot={"max_wheel_speed": 34.5}), starts=starts)
    every_step = ContactCounter(b._cid, [r.body for r in b.robots], [o.body for o in b.obstacles], b.plane)
    real = p.stepSimulation

    def step(*a, **kw):
        real(*a, **kw)
        every_step.update()

    monkeypatch.setattr(p, "stepSimulation", step)
    try:
        for k in range(60):
            v = 1.4 if k % 20 < 12 else -1.4  # in, out and in again: several onsets
            c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
            b.robots[0].command(Twist2D(c * v, -s * v, 0.0))  # world +x in the robot's turned frame
            b.robots[1].command(Twist2D(-c * v, s * v, 0.0))
            b.robots[2].command(Twist2D(0.0, v, 0.0))
            b.step(0.02)
    finally:
        b.close()
    assert b.collisions == every_step.count >= 4


def test_a_corner_first_approach_is_seen_at_the_physics_step_the_contact_begins(monkeypatch):
    """The footprint's corner, the point at the robot's reach, leads it into a wall at the motors' no-load speed:
    from each start the watched counter's contacts are those of a count at every physics step, step by step,
    even where the contact begins within a control tick the horizon let start unwatched."""
    corner = math.atan2(0.12, 0.145)  # the footprint's corner, seen from the centre
    walls = [{"from": [1.0, -2.0], "to": [1.0, 2.0], "thickness": 0.1}]
    real = p.stepSimulation
    for x0 in np.arange(0.25, 0.30, 0.007):
        b = PyBulletBackend(scenario(walls=walls, robot={"max_wheel_speed": 34.5}), starts=[Pose2D(x0, 0, -corner)])
        every_step = ContactCounter(b._cid, [r.body for r in b.robots], [o.body for o in b.obstacles], b.plane)
        behind = []

        def step(*a, b=b, every_step=every_step, behind=behind, **kw):
            behind.append(b.contacts.touching != every_step.touching)  # both as of the step before
            real(*a, **kw)
            every_step.update()

        monkeypatch.setattr(p, "stepSimulation", step)
        try:
            b.robots[0].command(Twist2D(2.0 * math.cos(corner), 2.0 * math.sin(corner), 0.0))  # world +x
            for _ in range(35):
                b.step(0.02)
        finally:
            monkeypatch.setattr(p, "stepSimulation", real)
            b.close()
        assert every_step.count == 1 and not any(behind), x0


def test_no_point_of_the_body_outruns_the_contact_horizons_speed_when_a_full_speed_drive_turns_to_a_spin():
    """The horizon divides the slack by the fastest any point of the body can move. Switched at the motors' no-load
    speed from a full-speed drive to a full-speed spin, the body carries its momentum while the spin builds: its
    fastest point, |v| + |omega| reach (an upper bound), runs past what the wheels' IK alone gives,
    r w max(1, reach / k) (1.41 times it here), and must stay within the horizon's speed, TRANSIENT (1.5) times
    that (docs/sim.md)."""
    b = PyBulletBackend(scenario(robot={"max_wheel_speed": 34.5, "max_speed": 5, "max_omega": 50}))
    cid, r, g = b._cid, b.robots[0], b.geometry
    kinematic = g.wheel_radius * r.wheel_cap * max(1.0, b._reach / (g.lx + g.ly))
    peak = 0.0
    try:
        assert r.wheel_cap == 34.5  # the shipped hubs' no-load speed, which the scenario lets the IK reach
        for drive in (Twist2D(5, 0, 0), Twist2D(-5, 0, 0), Twist2D(0, 5, 0), Twist2D(0, -5, 0)):
            for spin in (Twist2D(0, 0, 50), Twist2D(0, 0, -50)):
                for twist in (Twist2D(), drive, spin):
                    r.command(twist)
                    for _ in range(120 if twist == Twist2D() else 240):
                        p.stepSimulation(physicsClientId=cid)
                        lin, ang = p.getBaseVelocity(r.body, physicsClientId=cid)
                        peak = max(peak, math.hypot(lin[0], lin[1]) + abs(ang[2]) * b._reach)
    finally:
        b.close()
    assert 1.1 * kinematic < peak <= b._contact_speed, (peak, kinematic, b._contact_speed)


def _scripted_counter(monkeypatch, steps):
    """A ContactCounter of robot 1, wall 7 and ground 0 over scripted contact points, one list per physics step
    (tuples as getContactPoints gives them: a, b, link a, link b, ..., distance); the gap query finds nothing."""
    import sim.collisions as collisions

    script = iter(steps)
    monkeypatch.setattr(collisions.p, "getContactPoints", lambda physicsClientId: next(script))
    monkeypatch.setattr(collisions.p, "getClosestPoints", lambda a, b, distance, physicsClientId: [])
    counter = ContactCounter(0, [1], [7], 0)
    counts = []
    for _ in steps:
        counter.update()
        counts.append(counter.count)
    return counter, counts


def _wall_point(d):
    return (0, 7, 1, -1, -1, None, None, None, d)


def test_a_contact_that_chatters_within_the_release_gap_counts_once(monkeypatch):
    """Resting contact flickers around zero distance; only a gap beyond RELEASE ends it, so a new onset is a new
    collision. Ground points, and a robot's own links, never count."""
    import sim.collisions as collisions

    rest = [(0, 1, 0, 3, -1, None, None, None, -1e-4), (0, 1, 1, 2, 5, None, None, None, -1e-3)]  # ground, own links
    gaps = [-1e-3, 5e-4, -2e-4, 1e-3, 3e-3, None, -1e-3, 1.5e-3, -1e-4]
    counter, counts = _scripted_counter(monkeypatch, [rest if d is None else [*rest, _wall_point(d)] for d in gaps])
    assert counts == [1, 1, 1, 1, 1, 1, 2, 2, 2] and counter.onsets == [(1, 7), (1, 7)]
    assert collisions.RELEASE > 1.5e-3


def test_the_nearest_of_a_pairs_contact_points_decides(monkeypatch):
    """Bullet reports several points per pair (a manifold): one penetrating point is a contact, whatever the rest."""
    manifolds = [[5e-3, -1e-3, 4e-3], [4e-3, 3e-3], [6e-3, 7e-3, -2e-4]]
    _, counts = _scripted_counter(monkeypatch, [[_wall_point(d) for d in m] for m in manifolds])
    assert counts == [1, 1, 2]  # touching, apart beyond RELEASE (nearest 3 mm), touching again


def test_a_contact_at_exactly_zero_counts_and_obstacles_touching_each_other_do_not(monkeypatch):
    """distance <= 0 is a contact (a body resting exactly on a face is touching it); a point between two obstacles
    is no robot's collision."""
    import sim.collisions as collisions

    script = iter([[(0, 7, 8, -1, -1, None, None, None, -1e-3)], [(0, 1, 7, -1, -1, None, None, None, 0.0)]])
    monkeypatch.setattr(collisions.p, "getContactPoints", lambda physicsClientId: next(script))
    monkeypatch.setattr(collisions.p, "getClosestPoints", lambda a, b, distance, physicsClientId: [])
    counter = ContactCounter(0, [1], [7, 8], 0)
    counter.update()
    assert counter.count == 0 and counter.touching == set()
    counter.update()
    assert counter.count == 1 and counter.onsets == [(1, 7)]


@pytest.mark.parametrize("against", ["robot", "wall"])
def test_real_shapes_chattering_within_the_release_gap_count_once(against):
    """Bullet reports no contact point at a positive gap for these shapes, so the counter measures the gap itself:
    a body that comes within 2 mm and touches again is one collision; one that leaves beyond it is a new one."""
    wall = {"walls": [{"from": [-2.0, 0.5], "to": [2.0, 0.5], "thickness": 0.1}]} if against == "wall" else {}
    b = PyBulletBackend(scenario(n=2, **wall), starts=[Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, -1.0, 0.0)])
    try:
        cid, moving, other = b._cid, b.robots[0].body, b.robots[1].body
        z = p.getBasePositionAndOrientation(moving, physicsClientId=cid)[0][2]
        face = 0.45 - 0.12 if against == "wall" else -1.0 + 0.24  # the wall's face, or the other robot's box side
        if against == "robot":
            p.resetBasePositionAndOrientation(other, (0.0, -1.0, z), (0, 0, 0, 1), physicsClientId=cid)
        counts = []
        for gap_mm in (1.5, -0.3, 1.2, -0.2, 0.8, -0.1, 1.5, -0.3, 3.0, -0.2):
            y = face - gap_mm / 1e3 if against == "wall" else face + gap_mm / 1e3
            y -= 1e-3 if against == "wall" else 0.0  # Bullet reports the mesh 1.0 mm early (MESH_MARGIN)
            p.resetBasePositionAndOrientation(moving, (0.0, y, z), (0, 0, 0, 1), physicsClientId=cid)
            p.performCollisionDetection(physicsClientId=cid)
            b.contacts.update()
            counts.append(b.contacts.count)
    finally:
        b.close()
    assert counts == [0, 1, 1, 1, 1, 1, 1, 1, 1, 2], counts
