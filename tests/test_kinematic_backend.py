"""The kinematic backend: lag, wheel limits, odometry, seeded determinism, and the registry."""

import math

import numpy as np
import pytest

from csmc.kinematics import MecanumGeometry
from csmc.robot import Backend, Robot, UnknownBackendError, available_backends, create_backend
from csmc.robot_description import load_geometry
from csmc.types import Pose2D, Twist2D
from tests.conftest import make_scenario, odometry_twists


def test_registered_through_entry_points_and_protocols():
    assert "kinematic" in available_backends()
    backend = create_backend("kinematic", make_scenario(), seed=0)
    assert isinstance(backend, Backend) and all(isinstance(r, Robot) for r in backend.robots)
    with pytest.raises(UnknownBackendError, match="expected one of .*kinematic"):
        create_backend("warp-drive", make_scenario(), seed=0)


def test_first_order_lag_time_constant():
    scenario = make_scenario(robot={"velocity_lag": 0.1}, start={})
    b = create_backend("kinematic", scenario, seed=0)
    b.robots[0].command(Twist2D(0.2, 0.0, 0.0))
    for _ in range(5):
        b.step(0.02)
    assert b.robots[0].read().twist.vx == pytest.approx(0.2 * (1 - math.exp(-1)), rel=1e-9)
    assert b.now() == pytest.approx(0.1)


def test_wheel_speed_limit_keeps_direction():
    scenario = make_scenario(robot={"velocity_lag": 0.0, "max_wheel_speed": 10.0}, start={})
    b = create_backend("kinematic", scenario, seed=0)
    b.robots[0].command(Twist2D(1.0, 1.0, 0.0))  # needs 2 / r, about 50 rad/s, on FR and RL
    b.step(0.02)
    tw = b.robots[0].read().twist
    r = b.geometry.wheel_radius
    assert b.geometry == load_geometry() and r != MecanumGeometry().wheel_radius  # the URDF's rolling radius
    assert tw.vx == pytest.approx(10.0 * r / 2) and tw.vy == pytest.approx(10.0 * r / 2)


def _trajectory(seed, **robot):
    scenario = make_scenario(robot={"actuator_noise": 0.5, "odometry_noise": 0.02, **robot})
    b = create_backend("kinematic", scenario, seed=seed)
    out = []
    for k in range(100):
        for r in b.robots:
            r.command(Twist2D(0.2, 0.1 * math.sin(k / 10), 0.3))
        b.step(0.02)
        out.append([(s.pose.as_tuple(), s.odometry.as_tuple()) for s in (r.read() for r in b.robots)])
    return np.array(out)


def test_deterministic_for_a_seed_and_noisy_odometry():
    a, b, c = _trajectory(5), _trajectory(5), _trajectory(6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    drift = np.abs(a[-1, :, 0] - a[-1, :, 1]).max()
    assert 0 < drift < 0.5


def test_odometry_twist_is_what_the_odometry_pose_integrates():
    runs = [
        odometry_twists(create_backend("kinematic", make_scenario(robot={"odometry_noise": e}), seed=3))
        for e in (0, 0.05)
    ]
    assert max(gap for gap, _ in runs) < 1e-12
    noise = runs[1][1] - runs[0][1]  # the same motion: only the encoders' noise differs
    assert 0.02 < noise[..., :2].std() < 0.03  # std odometry_noise / 2 in vx and vy (docs/core.md)


@pytest.mark.parametrize("twist", [Twist2D(math.nan, 0, 0), Twist2D(0, math.inf, 0), Twist2D(0, 0, math.nan)])
def test_non_finite_command_is_refused(twist):
    b = create_backend("kinematic", make_scenario(), seed=0)
    with pytest.raises(ValueError, match="finite twist"):
        b.robots[0].command(twist)


@pytest.mark.parametrize("dt", [0.0, -0.02, math.nan, math.inf])
def test_a_step_that_does_not_move_time_forward_is_refused(dt):
    b = create_backend("kinematic", make_scenario(), seed=0)
    with pytest.raises(ValueError, match=r"step: expected a finite dt > 0 s"):
        b.step(dt)
    assert b.now() == 0.0


def test_an_option_the_backend_does_not_take_is_named():
    from csmc.robot import BackendOptionError

    with pytest.raises(
        BackendOptionError, match=r"backend 'kinematic' does not take option\(s\) robots; expected only: .*lidar"
    ):
        create_backend("kinematic", make_scenario(), seed=0, robots="robots.yaml")
    walls = {"bounds": [[-6, -4], [26, 3]], "walls": [{"from": [-5, 1.0], "to": [25, 1.0]}]}
    scanned, blind = (
        create_backend("kinematic", make_scenario(map=walls, start={}), seed=0, **kw) for kw in ({}, {"lidar": False})
    )
    assert all(r.read().scan is not None for r in scanned.robots)  # a map: LiDAR by default
    assert all(r.read().scan is None for r in blind.robots)  # the option turns it off


def test_scans_follow_the_scenarios_lidar():
    walls = {
        "bounds": [[-6, -4], [26, 3]],
        "walls": [{"from": [-5, 1.0], "to": [25, 1.0]}, {"from": [-5, -3.0], "to": [25, -3.0]}],
    }
    scenario = make_scenario(
        map=walls, robot={"lidar_beams": 90, "lidar_range": [0.2, 2.5], "lidar_noise": 0.05}, start={}
    )
    b = create_backend("kinematic", scenario, seed=0)
    scans = [r.read().scan for r in b.robots]
    for scan in scans:
        assert len(scan.ranges) == 90 and scan.angle_increment == pytest.approx(2 * math.pi / 90)
        assert (scan.range_min, scan.range_max) == (0.2, 2.5)
        finite = scan.ranges[np.isfinite(scan.ranges)]
        assert len(finite) and (finite >= 0.2).all() and (finite <= 2.5).all()
        assert np.isinf(scan.ranges).any()  # along the corridor nothing is within 2.5 m


def _starts_scenario():
    """A wall far off listed first and a post beside follower0's slot at (0.6, 0), so the nearest is not labels[0]."""
    return make_scenario(
        map={
            "bounds": [[-2, -4], [22, 4]],
            "walls": [{"from": [-1, -3.5], "to": [5, -3.5]}],
            "cylinders": [{"center": [0.6, 0.2], "radius": 0.1}],
        },
        start={},
    )


def test_a_start_whose_footprint_touches_an_obstacle_is_refused_naming_it_and_the_clearance():
    """The centre is clear (0.1 m from the post's surface), the 0.15 m footprint is not: -0.050 m clearance."""
    from csmc.worldmap import StartBlockedError

    with pytest.raises(
        StartBlockedError,
        match=r"follower0 starts at \(0.60, 0.00\) with -0.050 m clearance to "
        r"map.cylinders\[0\] at \[0.6, 0.2\]",
    ):
        create_backend("kinematic", _starts_scenario(), seed=0)
    clear = [Pose2D(0.6, -0.06, 0.0), *_starts_scenario().follower_starts()[1:]]  # 0.16 m from the post's surface
    assert create_backend("kinematic", _starts_scenario(), seed=0, starts=clear).robots[0].read().pose == clear[0]


@pytest.mark.parametrize(("gap", "refused"), [(0.2, True), (0.29, True), (0.31, False)])
def test_starts_closer_than_two_footprint_radii_are_refused(gap, refused):
    """Two 0.15 m footprints overlap below 0.3 m between centres."""
    from csmc.worldmap import StartBlockedError

    starts = [Pose2D(0.0, 0.0, 0.0), Pose2D(gap, 0.0, 0.0), Pose2D(-1.0, 0.0, 0.0)]
    if not refused:
        assert len(create_backend("kinematic", make_scenario(), seed=0, starts=starts).robots) == 3
        return
    with pytest.raises(StartBlockedError, match=rf"follower0 and follower1 start {gap:.3f} m apart"):
        create_backend("kinematic", make_scenario(), seed=0, starts=starts)


def test_the_lag_acts_on_every_component_and_the_pose_moves_by_its_integral():
    """From rest, each component is v (1 - exp(-t / tau)); over a step the pose moves v (dt - tau (1 - exp(-dt / tau))),
    that integral, not the end-of-step or the commanded twist times dt."""
    tau, dt = 0.1, 0.05
    b = create_backend("kinematic", make_scenario(robot={"velocity_lag": tau}, start={}), seed=0)
    before = [r.read().pose for r in b.robots]
    assert all(p.theta == 0.0 for p in before)
    b.robots[0].command(Twist2D(0.2, -0.1, 0.0))
    b.robots[1].command(Twist2D(0.0, 0.0, 0.5))
    b.step(dt)
    reached, moved = 1 - math.exp(-dt / tau), dt - tau * (1 - math.exp(-dt / tau))
    straight, turning = (r.read() for r in b.robots[:2])
    assert straight.twist.as_tuple() == pytest.approx((0.2 * reached, -0.1 * reached, 0.0), abs=1e-12)
    assert turning.twist.as_tuple() == pytest.approx((0.0, 0.0, 0.5 * reached), abs=1e-12)
    assert straight.pose.x - before[0].x == pytest.approx(0.2 * moved, rel=1e-9)
    assert straight.pose.y - before[0].y == pytest.approx(-0.1 * moved, rel=1e-9)
    assert turning.pose.theta == pytest.approx(0.5 * moved, rel=1e-9)
    assert straight.stamp == b.now() == pytest.approx(dt)


def test_each_robot_gets_its_own_actuator_noise():
    """Seeded wheel noise is drawn per robot: the same command from rest moves no two robots the same way."""
    b = create_backend("kinematic", make_scenario(robot={"actuator_noise": 0.5, "velocity_lag": 0.0}, start={}), seed=0)
    before = [r.read().pose for r in b.robots]
    for r in b.robots:
        r.command(Twist2D(0.2, 0.0, 0.0))
    b.step(0.02)
    steps = {
        (round(r.read().pose.x - p.x, 12), round(r.read().pose.y - p.y, 12))
        for r, p in zip(b.robots, before, strict=True)
    }
    assert len(steps) == len(b.robots)


def test_scans_carry_the_scenarios_range_noise():
    """robot.lidar_noise is a std dev in m: scans with it differ from the noiseless ones by about that much."""
    walls = {
        "bounds": [[-6, -4], [26, 3]],
        "walls": [{"from": [-5, 1.0], "to": [25, 1.0]}, {"from": [-5, -3.0], "to": [25, -3.0]}],
    }
    clean, noisy = (
        np.array(
            [
                r.read().scan.ranges
                for r in create_backend(
                    "kinematic", make_scenario(map=walls, start={}, robot={"lidar_noise": e}), seed=0
                ).robots
            ]
        )
        for e in (0.0, 0.05)
    )
    inside = np.isfinite(clean) & (clean > 0.5) & (clean < 7.5)  # away from the clip at the range limits
    assert inside.sum() > 300
    assert np.std(noisy[inside] - clean[inside]) == pytest.approx(0.05, rel=0.15)


def test_a_backend_registered_at_run_time_is_listed_in_order_and_its_keyword_options_are_checked(monkeypatch):
    """`csmc backends` and the unknown-backend error list run-time registrations too, sorted; a factory's
    keyword-only options are options even without a default, and scenario and seed are never named as options."""
    from csmc import robot
    from csmc.robot import BackendOptionError, register_backend

    monkeypatch.setattr(robot, "_registered", {})
    got = {}

    def factory(scenario, *, seed, port, gui=False):
        got.update(seed=seed, port=port, gui=gui)
        return create_backend("kinematic", scenario, seed=seed)

    register_backend("aaa-test", factory)
    register_backend("zzz-test", factory)
    names = available_backends()
    assert {"aaa-test", "zzz-test", "kinematic"} <= set(names) and names == sorted(set(names))
    create_backend("zzz-test", make_scenario(), seed=4, port="p")
    assert got == {"seed": 4, "port": "p", "gui": False}
    with pytest.raises(BackendOptionError) as refused:
        create_backend("zzz-test", make_scenario(), seed=0, port="p", robots="r.yaml")
    assert refused.value.unknown == ["robots"]
    expected = str(refused.value).split("expected only: ")[1].split(" (")[0]
    assert sorted(expected.split(", ")) == ["gui", "port"], str(refused.value)


def test_a_factory_whose_signature_cannot_be_read_gets_its_options_unchecked(monkeypatch):
    """The option check reads the factory's signature; without one it must pass the options on, not fail."""
    from csmc import robot
    from csmc.robot import register_backend

    class Opaque:
        @property
        def __signature__(self):
            raise ValueError("no signature")

        def __call__(self, scenario, **options):
            self.options = options
            return create_backend("kinematic", scenario, seed=options.pop("seed"))

    monkeypatch.setattr(robot, "_registered", {})
    factory = Opaque()
    register_backend("opaque-test", factory)
    create_backend("opaque-test", make_scenario(), seed=1, anything=2)
    assert factory.options == {"anything": 2}
