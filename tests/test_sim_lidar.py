"""The batch LiDAR: known distances in a box room, other robots seen, own body never hit, REP-117, one batch."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sim.lidar as lidar_mod
from csmc.scenario import parse_scenario
from csmc.types import LaserScan, LidarSpec, Pose2D, Twist2D
from sim.backend import PyBulletBackend

HX, HY = 2.0, 1.5  # inner half sizes of the room (m)
T = 0.1  # wall thickness


def scenario(walls: bool = True, n: int = 1, robot: dict | None = None):
    m = {
        "bounds": [[-3, -3], [3, 3]],
        "walls": [
            {"from": [-HX - T, HY + T / 2], "to": [HX + T, HY + T / 2], "thickness": T},
            {"from": [-HX - T, -HY - T / 2], "to": [HX + T, -HY - T / 2], "thickness": T},
            {"from": [HX + T / 2, -HY - T], "to": [HX + T / 2, HY + T], "thickness": T},
            {"from": [-HX - T / 2, -HY - T], "to": [-HX - T / 2, HY + T], "thickness": T},
        ]
        if walls
        else [],
    }
    followers = [{"radius": 0.6, "angle_deg": 360 * i / n} for i in range(n)]
    return parse_scenario(
        {
            "name": "room",
            "map": m,
            "leader": {"waypoints": [[1, 0]]},
            "formation": {"shape": "custom", "followers": followers},
            "robot": robot or {},
        }
    )


def room_distance(x: float, y: float, angle: np.ndarray) -> np.ndarray:
    """Analytic distance from (x, y) along world angles to the inner faces of the room."""
    c, s = np.cos(angle), np.sin(angle)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (HX - x) / c, np.where(c < 0, (-HX - x) / c, np.inf))
        ty = np.where(s > 0, (HY - y) / s, np.where(s < 0, (-HY - y) / s, np.inf))
    return np.minimum(tx, ty)


@settings(max_examples=5, deadline=None, derandomize=True)
@given(st.floats(-1.2, 1.2), st.floats(-0.8, 0.8), st.floats(-math.pi, math.pi))
def test_box_room_reads_the_known_wall_distances_within_the_noise(x, y, yaw):
    spec = LidarSpec(noise=0.01)
    b = PyBulletBackend(scenario(), starts=[Pose2D(x, y, yaw)], lidar=spec)
    try:
        scan = b.robots[0].read().scan
        pose = b.robots[0].read().pose
        origin, _ = b.robots[0].lidar_frame()
    finally:
        b.close()
    assert isinstance(scan, LaserScan) and len(scan.ranges) == 360
    assert (scan.range_min, scan.range_max) == (0.12, 8.0)
    want = room_distance(origin[0], origin[1], scan.angles + pose.theta)
    err = scan.ranges - want
    assert np.all(np.isfinite(scan.ranges))
    assert np.abs(err).max() < 5 * spec.noise  # every beam within 5 sigma
    assert abs(err.mean()) < 3 * spec.noise / math.sqrt(360)  # unbiased
    assert 0.8 * spec.noise < err.std() < 1.2 * spec.noise  # the noise is the one asked for


def test_noise_free_ranges_are_exact_and_rays_start_at_the_lidar_frame():
    b = PyBulletBackend(scenario(), starts=[Pose2D(0.4, -0.3, 0.7)], lidar=LidarSpec(noise=0.0))
    try:
        r = b.robots[0]
        origin, rot = r.lidar_frame()
        com = p.getLinkState(r.body, r.lidar_link, physicsClientId=b._cid)[0]
        scan, pose = r.read().scan, r.read().pose
    finally:
        b.close()
    # the lidar_link frame is the scan centre, 0.01 m above the housing's centre of mass
    assert origin[2] - com[2] == pytest.approx(0.01, abs=1e-6)
    assert np.allclose(origin[:2], (pose.x, pose.y), atol=1e-4)  # 0.16 m above the base, tilted by < 1 mrad
    want = room_distance(origin[0], origin[1], scan.angles + pose.theta)
    assert np.abs(scan.ranges - want).max() < 1e-3


def test_a_moving_robots_scan_starts_where_its_lidar_is_at_the_scans_stamp():
    """Turning at 3 rad/s while driving, the beams leave from the lidar_link frame of the step the scan is
    stamped with (the frame one step old would read up to 4 cm off at the room's far corners)."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0.0, 0.0, 0.0)], lidar=LidarSpec(noise=0.0))
    try:
        r = b.robots[0]
        r.command(Twist2D(0.3, 0.0, 3.0))
        for _ in range(50):  # t = 1.0 s, a LiDAR tick at this very step
            b.step(0.02)
        state = r.read()
        pos = p.getBasePositionAndOrientation(r.body, physicsClientId=b._cid)[0]
    finally:
        b.close()
    assert state.scan.stamp == b.now() and abs(state.twist.omega) > 2.5
    want = room_distance(pos[0], pos[1], state.scan.angles + state.pose.theta)  # the mast stands on the base's centre
    assert np.abs(state.scan.ranges - want).max() < 1e-3


def test_lidar_offset_and_noise_come_from_the_urdf_and_the_scenario():
    sc = scenario(walls=False)
    sc = sc.model_copy(update={"robot": sc.robot.model_copy(update={"lidar_noise": 0.03})})
    b = PyBulletBackend(sc, starts=[Pose2D(0, 0, 0)])
    try:
        assert b.lidar_offset == Pose2D(0.0, 0.0, 0.0)  # the mast stands on the base's centre
        assert b.lidar.spec.noise == 0.03
    finally:
        b.close()


def test_no_return_is_positive_infinity():
    b = PyBulletBackend(scenario(walls=False), starts=[Pose2D(0, 0, 0)])
    try:
        ranges = b.robots[0].read().scan.ranges
    finally:
        b.close()
    assert np.all(np.isposinf(ranges))  # REP-117; the noise does not touch infinities


def test_a_robot_beside_another_sees_it():
    starts = [Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, 0.6, 0.0)]
    b = PyBulletBackend(scenario(walls=False, n=2), starts=starts, lidar=LidarSpec(noise=0.0))
    try:
        a, other = b.robots
        scan, hits = a.read().scan, a.scan_hits
        scan_b = other.read().scan
    finally:
        b.close()
    left = int(np.argmin(np.abs(scan.angles - math.pi / 2)))
    assert hits[left] == other.body
    assert scan.ranges[left] == pytest.approx(0.6 - 0.035, abs=0.005)  # to the near side of its LiDAR housing
    seen = np.isfinite(scan.ranges)
    assert seen.sum() >= 5 and np.all(np.abs(scan.angles[seen] - math.pi / 2) < 0.2)
    right = int(np.argmin(np.abs(scan_b.angles + math.pi / 2)))
    assert scan_b.ranges[right] == pytest.approx(0.565, abs=0.005)


@settings(max_examples=5, deadline=None, derandomize=True)
@given(st.floats(-1.0, 1.0), st.floats(-0.6, 0.6), st.floats(-math.pi, math.pi))
def test_no_beam_ever_hits_its_own_body(x, y, yaw):
    """The first pass of every tick, before any own-body filter: no beam of the shipped robot meets its own body."""
    starts = [Pose2D(x, y, yaw), Pose2D(x + 0.45 * math.cos(yaw), y + 0.45 * math.sin(yaw), -yaw)]
    first_pass = []
    cast = lidar_mod.cast

    def spy(cid, origins, targets, hit=None):
        uids, frac = cast(cid, origins, targets, hit)
        if hit is None and len(origins) == 2 * 360:  # the tick's batch of both robots, not a short cast
            first_pass.append(uids.copy())
        return uids, frac

    lidar_mod.cast = spy  # hypothesis reruns the body, so no function-scoped monkeypatch
    try:
        b = PyBulletBackend(scenario(n=2), starts=starts)
        try:
            for _ in range(10):
                b.step(0.02)
            bodies = [r.body for r in b.robots]
            ranges = [r.read().scan.ranges for r in b.robots]
        finally:
            b.close()
    finally:
        lidar_mod.cast = cast
    assert len(first_pass) == 3  # the scan at t = 0 and the 10 Hz ticks at 0.1 and 0.2 s
    own = np.repeat(bodies, 360)
    for uids in first_pass:
        assert not np.any(uids == own)
        assert np.any(uids == own[::-1])  # each robot's beams do meet the other robot, 0.45 m away
    assert all(np.all(np.isfinite(r)) for r in ranges)  # the room is closed


def test_hits_on_the_own_body_id_are_filtered_and_re_cast():
    """Pretending the neighbour is the robot's own body: its beams pass it and read the wall behind."""
    starts = [Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, 0.6, 0.0)]
    b = PyBulletBackend(scenario(n=2), starts=starts, lidar=LidarSpec(noise=0.0))
    try:
        a, other = b.robots
        frame = a.lidar_frame()
        scans, hits = b.lidar.scan(0.0, [frame], [other.body], [a.name])
    finally:
        b.close()
    left = int(np.argmin(np.abs(scans[0].angles - math.pi / 2)))
    assert not np.any(hits[0] == other.body)
    assert scans[0].ranges[left] == pytest.approx(HY - frame[0][1], abs=1e-3)


def test_a_re_cast_beam_keeps_the_nearest_of_all_its_hits_however_many():
    """Twelve slabs along the beam, the nearest declared the robot's own body: Bullet lists a beam's hits in
    no order (here farthest first), so the re-cast must look at every hit to find the second slab."""
    slabs = [{"center": [0.5 + 0.4 * k, 0.0], "size": [0.05, 3.0]} for k in range(12)]
    sc = parse_scenario(
        {
            "name": "slabs",
            "map": {"bounds": [[-6, -6], [6, 6]], "boxes": slabs},
            "leader": {"waypoints": [[-1, 0]]},
            "formation": {"shape": "custom", "followers": [{"radius": 0.6, "angle_deg": 0}]},
        }
    )
    b = PyBulletBackend(sc, starts=[Pose2D(0.0, 0.0, 0.0)], lidar=LidarSpec(noise=0.0))
    try:
        frame = b.robots[0].lidar_frame()
        scans, hits = b.lidar.scan(0.0, [frame], [b.obstacles[0].body], [b.robots[0].name])
    finally:
        b.close()
    ahead = int(np.argmin(np.abs(scans[0].angles)))
    assert hits[0][ahead] == b.obstacles[1].body
    assert scans[0].ranges[ahead] == pytest.approx(0.9 - 0.025 - frame[0][0], abs=1e-3)  # the second slab's face


def test_one_batch_per_tick_for_all_robots_in_chunks(monkeypatch):
    calls: list[tuple[int, int]] = []
    real = p.rayTestBatch

    def counting(frm, to, **kw):
        assert kw["numThreads"] == 0
        calls.append((len(frm), kw["physicsClientId"]))
        return real(frm, to, **kw)

    monkeypatch.setattr(lidar_mod.p, "rayTestBatch", counting)
    b = PyBulletBackend(scenario(n=3), lidar=LidarSpec(beams=6000))  # 18000 rays: two chunks
    try:
        assert [n for n, _ in calls] == [16383, 18000 - 16383]
        calls.clear()
        stamps = []
        for _ in range(50):  # 1 s of 50 Hz control: 10 LiDAR ticks at 10 Hz
            b.step(0.02)
            stamps.append(b.robots[0].read().scan.stamp)
        assert len(calls) == 20 and b.lidar.batches == 11
        assert sorted(set(stamps)) == pytest.approx([0.1 * k for k in range(11)])  # t = 0 until the first tick
    finally:
        b.close()


def test_the_scenarios_lidar_keys_set_the_scans():
    sc = scenario(robot={"lidar_beams": 120, "lidar_range": [0.15, 1.8], "lidar_noise": 0.0})
    b = PyBulletBackend(sc, starts=[Pose2D(0.0, 0.0, 0.0)])
    try:
        scan = b.robots[0].read().scan
        assert len(scan.ranges) == 120 and (scan.range_min, scan.range_max) == (0.15, 1.8)
        ahead, left = scan.ranges[60], scan.ranges[90]  # beams at 0 and pi/2: walls 2.0 and 1.5 m away
        assert math.isinf(ahead) and left == pytest.approx(HY, abs=0.01)
    finally:
        b.close()


def test_a_wall_nearer_than_range_min_reads_minus_inf_not_its_far_face():
    sc = scenario(robot={"lidar_range": [0.3, 8.0], "lidar_noise": 0.0})
    x = HX - 0.25  # the wall's face 0.25 m ahead, inside range_min; the footprint still clear of it
    b = PyBulletBackend(sc, starts=[Pose2D(x, 0.0, 0.0)])
    try:
        scan = b.robots[0].read().scan
        a = scan.angles
        ahead = np.abs(a) < math.acos(0.25 / 0.3) - 0.02  # beams that meet the face within 0.3 m
        assert ahead.sum() > 10 and np.all(scan.ranges[ahead] == -np.inf)
        rest = np.abs(a) > math.acos(0.25 / 0.3) + 0.02
        expect = room_distance(x, 0.0, a[rest])
        assert np.all(np.isfinite(scan.ranges[rest]))
        np.testing.assert_allclose(scan.ranges[rest], expect, atol=0.01)
    finally:
        b.close()


@pytest.mark.parametrize(("gap", "footprint"), [(0.35, 0.15), (0.42, 0.15), (0.42, 0.01)])
def test_another_robot_nearer_than_range_min_reads_minus_inf(gap, footprint):
    """Side by side: each housing's near face (gap - 0.035 m) lies inside range_min (0.4 m). At 0.42 m the centres
    are farther apart than range_min, so only the other's extent in the clearance bound sends the beams in from
    the centre: its collision shapes' reach, since a footprint disc smaller than the housing read range_min."""
    sc = scenario(n=2, robot={"lidar_range": [0.4, 8.0], "lidar_noise": 0.0, "footprint_radius": footprint})
    b = PyBulletBackend(sc, starts=[Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, gap, 0.0)])
    try:
        left, right = (r.read().scan for r in b.robots)
        up, down = 270, 90  # beams at +pi/2 and -pi/2: towards each other's housing
        assert left.ranges[up] == -np.inf and right.ranges[down] == -np.inf
        assert left.ranges[down] == pytest.approx(HY, abs=0.01)  # and the walls away from each other
        assert right.ranges[up] == pytest.approx(HY - gap, abs=0.01)
    finally:
        b.close()


def test_a_robot_whose_pose_is_lost_reads_nan_and_leaves_the_others_close_check_alone():
    """A blown-up body (NaN pose) gets an invalid scan (REP-117: NaN), not 'nothing within range_max', and
    its NaN distance to the others must not switch off their too-close (-inf) check."""
    sc = scenario(n=3, robot={"lidar_range": [0.3, 8.0], "lidar_noise": 0.05})
    x = HX - 0.25  # robot 0's wall face 0.25 m ahead, inside range_min
    starts = [Pose2D(x, 0.0, 0.0), Pose2D(0.0, 0.8, 0.0), Pose2D(-1.0, -0.8, 0.0)]
    b = PyBulletBackend(sc, starts=starts)
    try:
        p.resetBasePositionAndOrientation(b.robots[2].body, (math.nan,) * 3, (0, 0, 0, 1), physicsClientId=b._cid)
        b._scan()
        near, other, lost = (r.scan for r in b.robots)
    finally:
        b.close()
    assert np.all(np.isnan(lost.ranges)) and not lost.returns()[0].any()
    ahead = np.abs(near.angles) < math.acos(0.25 / 0.3) - 0.02
    assert ahead.sum() > 10 and np.all(near.ranges[ahead] == -np.inf)
    assert np.all(np.isfinite(other.ranges))  # the closed room, the lost robot nowhere in it


def test_a_tilted_scan_reads_the_floor_as_a_return():
    """The ground plane is body 0, a body like any other: a robot pitched 10 degrees nose down sees it ahead."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0.0, 0.0, 0.0)], lidar=LidarSpec(noise=0.0))
    try:
        origin, rot = b.robots[0].lidar_frame()
        t = math.radians(10.0)
        pitch = np.array([[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]])
        scans, hits = b.lidar.scan(0.0, [(origin, rot @ pitch)], [b.robots[0].body], [b.robots[0].name])
    finally:
        b.close()
    ahead = int(np.argmin(np.abs(scans[0].angles)))
    assert b.plane == 0 and hits[0][ahead] == b.plane
    assert scans[0].ranges[ahead] == pytest.approx(origin[2] / math.sin(t), abs=1e-3)  # where the beam meets z = 0


def test_a_lidar_frame_whose_rotation_is_lost_reads_nan():
    """A finite origin with a NaN rotation is a lost frame too: its beams point nowhere, so REP-117 NaN, not +inf."""
    b = PyBulletBackend(scenario(), starts=[Pose2D(0.0, 0.0, 0.0)], lidar=LidarSpec(noise=0.0))
    try:
        origin, rot = b.robots[0].lidar_frame()
        scans, _ = b.lidar.scan(0.0, [(origin, np.full_like(rot, np.nan))], [b.robots[0].body], [b.robots[0].name])
    finally:
        b.close()
    assert np.all(np.isnan(scans[0].ranges))


def test_an_unknown_clearance_counts_as_too_close():
    """A clearance bound that is NaN proves nothing, so the beams are cast from the centre: a wall inside
    range_min reads -inf as it does with the backend's own bound."""
    sc = scenario(robot={"lidar_range": [0.3, 8.0], "lidar_noise": 0.0})
    b = PyBulletBackend(sc, starts=[Pose2D(HX - 0.25, 0.0, 0.0)])
    try:
        unknown = lidar_mod.Lidar(b._cid, b.lidar.spec, np.random.default_rng(0), lambda o: np.full(len(o), np.nan))
        r = b.robots[0]
        scans, _ = unknown.scan(0.0, [r.lidar_frame()], [r.body], [r.name])
    finally:
        b.close()
    ahead = np.abs(scans[0].angles) < math.acos(0.25 / 0.3) - 0.02
    assert ahead.sum() > 10 and np.all(scans[0].ranges[ahead] == -np.inf)
