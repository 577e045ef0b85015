"""LiDAR fusion: known geometry in the leader frame, own robots removed, exact bins at +-pi, invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from csmc.perception.fusion import (
    FusionConfig,
    bin_index,
    filter_cloud,
    fuse_scans,
    project_scans,
    remove_robots,
    synthesize_scan,
)
from csmc.scenario import MapSpec
from csmc.types import LaserScan, LidarSpec, Pose2D
from csmc.worldmap import WorldMap, synthetic_scan

N_BEAMS = 360
FOOTPRINT = 0.15


def raycast(spec: dict, pose: Pose2D, n: int = N_BEAMS, range_max: float = 8.0) -> LaserScan:
    """A noiseless scan from `pose` (beam 0 at -pi)."""
    return synthetic_scan(WorldMap(MapSpec.model_validate(spec)), pose, spec=LidarSpec(n, range_max=range_max))


def formation_scans(spec: dict, poses: list[Pose2D]) -> list[LaserScan]:
    """Each robot's scan of the map with the other robots in it as discs: followers see each other."""
    out = []
    for i, p in enumerate(poses):
        others = [{"center": [q.x, q.y], "radius": FOOTPRINT} for j, q in enumerate(poses) if j != i]
        out.append(raycast({**spec, "cylinders": spec.get("cylinders", []) + others}, p))
    return out


def world_pose(leader: Pose2D, r: float, phi: float, heading: float = 0.0) -> Pose2D:
    c, s = math.cos(leader.theta), math.sin(leader.theta)
    ox, oy = r * math.cos(phi), r * math.sin(phi)
    return Pose2D(leader.x + c * ox - s * oy, leader.y + s * ox + c * oy, leader.theta + heading)


# A corridor along world x: wall faces at y = +-0.75, open at both ends within range.
CORRIDOR = {
    "bounds": [[-20, -20], [20, 20]],
    "walls": [
        {"from": [-3, 0.8], "to": [3, 0.8], "thickness": 0.1},
        {"from": [-3, -0.8], "to": [3, -0.8], "thickness": 0.1},
    ],
}
LEADER = Pose2D(0.3, 0.0, 0.0)
TRIANGLE = [world_pose(LEADER, 0.6, phi, h) for phi, h in ((0.0, 0.1), (2.0944, -0.4), (-2.0944, 0.7))]


@pytest.fixture(scope="module")
def corridor_fused():
    return fuse_scans(formation_scans(CORRIDOR, TRIANGLE), TRIANGLE, LEADER, 12.5)


def test_corridor_walls_at_their_known_leader_frame_distance(corridor_fused):
    # every fused point lies on a wall face, |y| = 0.75 in the leader frame (leader on the centre line)
    assert np.allclose(np.abs(corridor_fused.points[:, 1]), 0.75, atol=1e-3)
    scan = corridor_fused.scan
    inc = scan.angle_increment
    finite = np.flatnonzero(np.isfinite(scan.ranges))
    assert len(finite) > 200
    for k in finite:
        # the nearest return of bin k is a wall distance 0.75 / |sin a| for some a inside the bin
        a = scan.angles[k] + np.linspace(-inc / 2, inc / 2, 41)
        wall = 0.75 / np.abs(np.sin(a))
        assert wall.min() - 2e-3 <= scan.ranges[k] <= wall.max() + 2e-3
    for side in (math.pi / 2, -math.pi / 2):
        k = int(np.argmin(np.abs(scan.angles - side)))
        assert scan.ranges[k] == pytest.approx(0.75, abs=2e-3)
    assert scan.stamp == 12.5 and scan.frame == "leader" and len(scan.ranges) == 360


def test_own_robots_are_not_obstacles(corridor_fused):
    robots = np.array([[p.x - LEADER.x, p.y - LEADER.y] for p in TRIANGLE])
    d = np.hypot(*(corridor_fused.points[:, None, :] - robots[None]).transpose(2, 0, 1))
    assert d.min() > FOOTPRINT + 0.05
    # the per-robot clouds (for inspection) are unfiltered: each robot sees the other two
    for i, pts in enumerate(corridor_fused.robot_points):
        others = np.delete(robots, i, axis=0)
        assert np.hypot(*(pts[:, None, :] - others[None]).transpose(2, 0, 1)).min() < FOOTPRINT + 1e-3
    # straight ahead the corridor is open, and follower 0 sits there: no return, not its body at 0.45 m
    ahead = int(np.argmin(np.abs(corridor_fused.scan.angles)))
    assert np.isinf(corridor_fused.scan.ranges[ahead])


def test_without_the_self_filter_the_followers_would_shrink_the_formation():
    scans = formation_scans(CORRIDOR, TRIANGLE)
    raw = fuse_scans(scans, TRIANGLE, LEADER, 0.0, FusionConfig(footprint_radius=0.0, self_margin=0.0))
    assert raw.scan.ranges.min() == pytest.approx(0.6 - FOOTPRINT, abs=0.01)


def test_leader_frame_follows_the_leader_heading():
    leader = Pose2D(1.0, -0.2, math.pi / 2)  # facing +y: the +x wall is on the leader's right
    spec = {"bounds": [[-9, -9], [9, 9]], "walls": [{"from": [2.05, -3], "to": [2.05, 3], "thickness": 0.1}]}
    poses = [world_pose(leader, 0.5, phi) for phi in (0.0, 2.0944, -2.0944)]
    scan = fuse_scans(formation_scans(spec, poses), poses, leader, 0.0).scan
    k = int(np.nanargmin(scan.ranges))
    assert scan.angles[k] == pytest.approx(-math.pi / 2, abs=scan.angle_increment)
    assert scan.ranges[k] == pytest.approx(1.0, abs=2e-3)


def test_bins_cover_minus_pi_to_pi_exactly():
    n = 360
    inc = 2 * math.pi / n
    assert bin_index(np.array([-math.pi]), n)[0] == 0
    assert bin_index(np.array([math.pi]), n)[0] == 0  # +pi is the same direction as -pi
    assert bin_index(np.array([math.pi - 1e-9]), n)[0] == n - 1
    assert bin_index(np.array([-math.pi + inc + 1e-12]), n)[0] == 1
    scan = synthesize_scan(np.zeros((0, 2)), 0.0, n, 8.0)
    assert scan.angles[0] == pytest.approx(-math.pi + inc / 2)
    assert scan.angles[-1] == pytest.approx(math.pi - inc / 2)
    assert np.array_equal(bin_index(scan.angles, n), np.arange(n))


def test_points_at_plus_and_minus_pi_land_in_the_same_bin_and_empty_bins_are_inf():
    pts = np.array([[-2.0, 0.0], [-1.0, -0.0], [-3.0, 1e-9], [1.0, 0.0]])
    scan = synthesize_scan(pts, 4.0, 8, 8.0)
    assert scan.ranges[0] == 1.0  # (-1, -0) is -pi, (-2, 0) is +pi: one bin, nearest kept
    assert scan.ranges[7] == pytest.approx(3.0)  # just below +pi
    assert scan.ranges[4] == 1.0  # angle 0 is in [0, pi/4)
    assert np.isinf(scan.ranges[[1, 2, 3, 5, 6]]).all()


@given(st.floats(-math.pi, math.pi, exclude_max=True), st.integers(1, 2000))
def test_every_angle_falls_in_the_bin_that_contains_it(a, n):
    k = int(bin_index(np.array([a]), n)[0])
    inc = 2 * math.pi / n
    assert 0 <= k < n
    lo = -math.pi + k * inc
    assert lo - 1e-9 <= a < lo + inc + 1e-9 or (k == 0 and a > math.pi - 1e-9)


def test_invalid_returns_are_dropped():
    r = np.array([np.nan, np.inf, 0.01, 9.0, 2.0, -1.0])
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, r)
    pts = project_scans([scan], [Pose2D()], Pose2D())[0]
    assert pts.shape == (1, 2) and np.allclose(pts[0], (2.0 * math.cos(0.4), 2.0 * math.sin(0.4)))
    assert len(filter_cloud([pts], FusionConfig(outlier_neighbors=0))) == 1


def test_range_crop_around_the_leader():
    pts = np.array([[1.0, 0.0], [0.0, 5.5], [-7.0, 0.0], [4.0, 4.0]])  # the last: in the box, beyond 5 m
    cfg = FusionConfig(max_range=5.0, outlier_neighbors=0)
    kept = filter_cloud([pts], cfg)
    assert kept.shape == (1, 2)
    assert np.isinf(synthesize_scan(np.array([[0.0, 5.5]]), 0.0, 4, 5.0).ranges).all()


def test_outlier_removal_drops_a_stray_return_but_keeps_a_thin_pole():
    spec = {
        "bounds": [[-9, -9], [9, 9]],
        "walls": [{"from": [-4, 3.05], "to": [4, 3.05]}, {"from": [-4, -3.05], "to": [4, -3.05]}],
        "cylinders": [{"center": [2.0, 1.0], "radius": 0.05}],
    }
    leader = Pose2D()
    poses = [world_pose(leader, 0.6, phi) for phi in (0.0, 2.0944, -2.0944)]
    scans = formation_scans(spec, poses)
    r = scans[0].ranges.copy()
    k = int(np.argmin(np.abs(scans[0].angles + 0.6)))
    r[k] = 1.6  # a mixed-pixel return in free space, 1.6 m out at -34 degrees
    scans[0] = LaserScan(0.0, "lidar", scans[0].angle_min, scans[0].angle_increment, 0.05, 8.0, r)
    fused = fuse_scans(scans, poses, leader, 0.0)
    ang = scans[0].angles[k]
    stray = np.array([0.6 + 1.6 * math.cos(ang), 1.6 * math.sin(ang)])
    assert np.hypot(*(fused.points - stray).T).min() > 0.2
    pole = np.hypot(fused.points[:, 0] - 2.0, fused.points[:, 1] - 1.0)
    assert (pole < 0.06).sum() >= 3
    kept_without = fuse_scans(scans, poses, leader, 0.0, FusionConfig(outlier_neighbors=0))
    assert np.hypot(*(kept_without.points - stray).T).min() < 0.05


def test_by_default_outlier_removal_keeps_nearly_all_of_a_clean_scene(corridor_fused):
    """The corridor's scans hold no stray return: the default filter may thin the walls' sparse far ends, by < 5%."""
    raw = fuse_scans(formation_scans(CORRIDOR, TRIANGLE), TRIANGLE, LEADER, 0.0, FusionConfig(outlier_neighbors=0))
    assert len(corridor_fused.points) >= 0.95 * len(raw.points)


def test_voxel_down_sampling_thins_the_cloud_but_keeps_the_nearest_range(corridor_fused):
    scans = formation_scans(CORRIDOR, TRIANGLE)
    thin = fuse_scans(scans, TRIANGLE, LEADER, 0.0, FusionConfig(voxel_size=0.2))
    assert len(thin.points) < 0.5 * len(corridor_fused.points)
    assert np.nanmin(thin.scan.ranges) == pytest.approx(0.75, abs=0.2)


def test_sensor_offset_moves_the_returns():
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, np.array([1.0]))
    mounted = project_scans([scan], [Pose2D(1.0, 1.0, math.pi / 2)], Pose2D(), Pose2D(0.1, 0.0, math.pi))[0]
    # sensor 0.1 m ahead facing backwards: the return is 0.9 m behind the robot, and the robot faces +y
    assert np.allclose(mounted[0], (1.0, 1.0 - 0.9))
    side = project_scans([scan], [Pose2D(1.0, 1.0, math.pi / 2)], Pose2D(), Pose2D(0.1, 0.2, math.pi / 2))[0]
    # sensor 0.1 m ahead and 0.2 m left, facing left: the return is 1.2 m left of and 0.1 m ahead of the robot,
    # which faces +y, so at (1 - 1.2, 1 + 0.1) in the world
    assert np.allclose(side[0], (1.0 - 1.2, 1.0 + 0.1))


def test_wrong_inputs_name_the_problem():
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, np.array([1.0]))
    with pytest.raises(ValueError, match="one pose per scan"):
        fuse_scans([scan, scan], [Pose2D()], Pose2D(), 0.0)
    for bins in (0, 360.0, True, "360"):  # a float failed later, in numpy's bincount of the synthesized scan
        with pytest.raises(ValueError, match=f"n_bins: expected a whole number >= 1 of angular bins, got {bins!r}"):
            FusionConfig(n_bins=bins)
    assert FusionConfig(n_bins=np.int64(90)).n_bins == 90


def test_a_robot_that_lost_its_pose_contributes_no_returns_and_removes_no_points():
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, np.array([1.0]))
    alone = fuse_scans([scan], [Pose2D()], Pose2D(), 0.0)
    lost = fuse_scans([scan, scan], [Pose2D(), Pose2D(math.nan, 0.0, 0.0)], Pose2D(), 0.0)
    assert len(lost.robot_points[1]) == 0 and np.array_equal(lost.points, alone.points) and len(alone.points) == 1
    # a pose with any part lost is no pose: at the return's own position, it still removes nothing
    beside = fuse_scans([scan, scan], [Pose2D(), Pose2D(1.0, 0.0, math.nan)], Pose2D(), 0.0)
    assert np.array_equal(beside.points, alone.points)


@st.composite
def worlds(draw):
    """Random robot poses near the leader, each with a random 90-beam scan (some beams without return)."""
    n = draw(st.integers(1, 4))
    xy = st.floats(-1.5, 1.5)
    poses = [Pose2D(draw(xy), draw(xy), draw(st.floats(-math.pi, math.pi))) for _ in range(n)]
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    scans = []
    for _ in range(n):
        r = rng.uniform(0.3, 6.0, 90)
        r[rng.random(90) < 0.2] = np.inf
        scans.append(LaserScan(0.0, "lidar", -math.pi, 2 * math.pi / 90, 0.05, 8.0, r))
    leader = Pose2D(draw(xy), draw(xy), draw(st.floats(-math.pi, math.pi)))
    return scans, poses, leader, draw(st.permutations(range(n)))


@settings(max_examples=40, deadline=None)
@given(worlds())
def test_fusion_does_not_depend_on_robot_order(world):
    scans, poses, leader, order = world
    a = fuse_scans(scans, poses, leader, 1.0)
    b = fuse_scans([scans[i] for i in order], [poses[i] for i in order], leader, 1.0)
    assert np.allclose(a.scan.ranges, b.scan.ranges, rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(worlds(), st.floats(-10, 10), st.floats(-10, 10), st.floats(-math.pi, math.pi))
def test_moving_the_whole_world_rigidly_leaves_the_fused_scan_unchanged(world, tx, ty, rot):
    scans, poses, leader, _ = world
    c, s = math.cos(rot), math.sin(rot)

    def move(p: Pose2D) -> Pose2D:
        return Pose2D(c * p.x - s * p.y + tx, s * p.x + c * p.y + ty, p.theta + rot)

    a = fuse_scans(scans, poses, leader, 1.0)
    b = fuse_scans(scans, [move(p) for p in poses], move(leader), 1.0)
    np.testing.assert_allclose(a.points, b.points, rtol=0, atol=1e-9)
    edge = (np.arctan2(a.points[:, 1], a.points[:, 0]) + math.pi) / a.scan.angle_increment  # bins start at -pi
    assume(np.all(np.abs(edge - np.round(edge)) > 1e-6))  # a point on a bin edge may round to either bin
    assert np.allclose(a.scan.ranges, b.scan.ranges, rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_raycast_hits_lie_on_surfaces_with_free_space_before_them(x, y, heading):
    """Independent of the ray caster: the signed distance is 0 at each hit and positive along the beam."""
    spec = {
        "bounds": [[-5, -5], [5, 5]],
        "walls": [{"from": [-3, 2.5], "to": [3, 2.5]}],
        "boxes": [{"center": [2.5, -1.0], "size": [0.6, 0.4], "yaw": 30}],
        "cylinders": [{"center": [-2.5, -1.5], "radius": 0.4}],
    }
    world = WorldMap(MapSpec.model_validate(spec))
    if world.distance(np.array([x, y])) <= 0.01:
        return
    scan = synthetic_scan(world, Pose2D(x, y, heading))
    a = scan.angles + heading
    u = np.column_stack((np.cos(a), np.sin(a)))
    hit = np.isfinite(scan.ranges)
    assert hit.any()
    ends = np.array([x, y]) + scan.ranges[hit, None] * u[hit]
    np.testing.assert_allclose(world.distance(ends), 0.0, atol=1e-9)
    for f in (0.25, 0.5, 0.9, 0.99):
        assert np.all(world.distance(np.array([x, y]) + f * scan.ranges[hit, None] * u[hit]) > 0)
    far = np.array([x, y]) + 7.9 * u[~hit]
    assert np.all(world.distance(np.linspace(np.array([x, y]), far, 40, axis=0).reshape(-1, 2)) > 0)


def test_a_synthetic_scan_reads_minus_inf_where_a_surface_is_nearer_than_range_min():
    world = WorldMap(MapSpec.model_validate({"bounds": [[-3, -3], [3, 3]], "walls": [{"from": [1, -2], "to": [1, 2]}]}))
    x = 1 - 0.05 - 0.25  # the wall's face 0.25 m ahead
    scan = synthetic_scan(world, Pose2D(x, 0.0, 0.0), spec=LidarSpec(range_min=0.3))
    ahead = np.abs(scan.angles) < np.arccos(0.25 / 0.3) - 0.02
    assert ahead.sum() > 10 and np.all(scan.ranges[ahead] == -np.inf)
    beyond = np.abs(scan.angles) > np.arccos(0.25 / 0.3) + 0.02
    assert np.all((scan.ranges[beyond] >= 0.3) | np.isposinf(scan.ranges[beyond]))


def test_a_point_on_a_robots_margin_circle_is_that_robot():
    """Points within footprint_radius + self_margin of a robot are the robot, points on the circle included."""
    pts = np.array([[1.5, 0.0], [1.0, -0.5], [1.5 + 1e-9, 0.0]])  # 0.5 m from the robot, twice; just beyond
    assert np.array_equal(remove_robots(pts, np.array([[1.0, 0.0]]), 0.5), pts[2:])


def test_a_return_exactly_at_max_range_is_kept_as_laserscan_counts_range_max():
    """The crop keeps d <= max_range, as LaserScan.returns() and synthesize_scan take range_max as a return."""
    pts = np.array([[5.0, 0.0], [0.0, -5.0], [3.0, 4.0]])
    cfg = FusionConfig(max_range=5.0, outlier_neighbors=0)
    kept = filter_cloud([pts], cfg)
    assert len(kept) == 3
    keep, r = synthesize_scan(kept, 0.0, 8, cfg.max_range).returns()
    assert keep.sum() == 3 and np.all(r[keep] == 5.0)


def test_the_default_crop_keeps_the_farthest_return_the_default_lidar_gives():
    """FusionConfig() must not discard what a LidarSpec() sensor at the leader reports, out to its range_max."""
    far = LidarSpec().range_max
    scan = LaserScan(0.0, "lidar", 0.0, math.pi, 0.05, far, np.array([far, 0.5 * far]))  # ahead and behind
    fused = fuse_scans([scan], [Pose2D()], Pose2D(), 0.0)
    assert len(fused.points) == 2 and fused.scan.ranges[np.isfinite(fused.scan.ranges)].max() == far


def test_the_outlier_std_ratio_sets_how_far_out_a_return_must_lie_to_be_dropped():
    """A lone return z standard deviations above the mean neighbour distance goes when z > ratio, stays otherwise."""
    wall = np.column_stack((np.linspace(-1.0, 1.0, 41), np.full(41, 0.75)))
    lone = np.array([0.0, -0.5])  # 1.25 m off the wall
    cloud = np.vstack((wall, lone))
    k = FusionConfig().outlier_neighbors
    nearest = np.sort(np.hypot(*(cloud[:, None] - cloud[None]).transpose(2, 0, 1)), axis=1)[:, :k]  # itself first
    mean = nearest.mean(axis=1)
    z = (mean[-1] - mean.mean()) / mean.std(ddof=1)
    assert z > 3
    for ratio, kept in ((0.9 * z, False), (1.1 * z, True)):
        out = filter_cloud([cloud], FusionConfig(outlier_std_ratio=ratio))
        assert bool(np.all(out == lone, axis=1).any()) is kept


def test_one_outlier_neighbour_is_refused_as_open3d_would_drop_every_point():
    """With k = 1 a point's only neighbour is itself, mean distance 0, which open3d drops: the cloud would vanish."""
    with pytest.raises(ValueError, match=r"outlier_neighbors: expected 0 .* or at least 2 .* got 1"):
        FusionConfig(outlier_neighbors=1)


def test_a_boxs_yaw_is_in_degrees_and_its_signed_distance_exact():
    """A 2 x 0.2 m box turned 90 degrees stands along y: (0, 0.9) is 0.1 m inside it, (0.3, 0) 0.2 m off its side."""
    world = WorldMap(
        MapSpec.model_validate(
            {"bounds": [[-3, -3], [3, 3]], "boxes": [{"center": [0, 0], "size": [2.0, 0.2], "yaw": 90}]}
        )
    )
    np.testing.assert_allclose(
        world.distance(np.array([[0.0, 0.9], [0.3, 0.0], [0.0, 1.5]])), [-0.1, 0.2, 0.5], atol=1e-12
    )
    scan = synthetic_scan(world, Pose2D(1.0, 0.0, 0.0), spec=LidarSpec(4))  # beams at -180, -90, 0, 90 degrees
    assert scan.ranges[0] == pytest.approx(0.9)  # behind: the box's face at x = 0.1


def test_a_minus_inf_beam_is_a_return_at_range_min_in_the_leader_frame():
    """REP-117: -inf is a surface too close to measure, so no farther than range_min; +inf and NaN are nothing."""
    scan = LaserScan(0.0, "lidar", 0.0, math.pi / 2, 0.05, 8.0, np.array([-np.inf, np.inf, np.nan, 2.0]))
    pts = project_scans([scan], [Pose2D(1.0, 2.0, math.pi / 2)], Pose2D(1.0, 0.0, 0.0))[0]
    # the robot sits 2 m left of the leader facing left: beam 0 (its ahead) is the leader's +y, beam 3 its right
    np.testing.assert_allclose(pts, [[0.0, 2.05], [2.0, 2.0]], atol=1e-12)


def test_the_fused_scan_counts_a_return_next_to_the_leader():
    """The fused scan's range_min is 0 (docs/perception.md): the virtual leader has no body that blinds it."""
    scan = synthesize_scan(np.array([[0.03, 0.0], [0.0, -0.01]]), 0.0, 4, 8.0)
    keep, r = scan.returns()
    assert scan.range_min == 0.0
    assert keep.sum() == 2 and sorted(r[keep]) == pytest.approx([0.01, 0.03])


def test_the_fused_scan_reaches_max_range_beyond_the_default_lidar_range():
    """range_max = max_range: with max_range 12 m a return 10 m out is kept in the cloud and in its bin."""
    scan = LaserScan(0.0, "lidar", 0.0, math.pi, 0.05, 12.0, np.array([10.0, 11.9]))
    fused = fuse_scans([scan], [Pose2D()], Pose2D(), 0.0, FusionConfig(max_range=12.0, outlier_neighbors=0))
    assert fused.scan.range_max == 12.0
    keep, r = fused.scan.returns()
    assert sorted(r[keep]) == pytest.approx([10.0, 11.9])


def test_outlier_neighbours_count_the_point_itself_as_open3d_does():
    """k = 2 means a point and its nearest other: an isolated tight pair survives at 2 and goes at 3, a lone
    return goes at 2; z-scores computed here with the docstring's rule (mean of the k nearest, itself first)."""
    wall = np.column_stack((np.linspace(-1.0, 1.0, 41), np.full(41, 0.75)))
    pair = np.array([[0.0, -1.0], [0.01, -1.0]])  # 1.75 m off the wall, 0.01 m apart

    def z(cloud: np.ndarray, k: int) -> np.ndarray:
        nearest = np.sort(np.hypot(*(cloud[:, None] - cloud[None]).transpose(2, 0, 1)), axis=1)[:, :k]
        mean = nearest.mean(axis=1)
        return (mean - mean.mean()) / mean.std(ddof=1)

    def kept(cloud: np.ndarray, k: int, p: np.ndarray) -> bool:
        return bool(np.all(filter_cloud([cloud], FusionConfig(outlier_neighbors=k)) == p, axis=1).any())

    with_pair = np.vstack((wall, pair))
    assert z(with_pair, 2)[-1] < 3 < z(with_pair, 3)[-1]
    assert kept(with_pair, 2, pair[0]) and not kept(with_pair, 3, pair[0])
    lone = np.array([[0.0, -1.0]])
    with_lone = np.vstack((wall, lone))
    assert z(with_lone, 2)[-1] > 3
    assert not kept(with_lone, 2, lone[0])


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("outlier_neighbors", -1),
        ("outlier_std_ratio", math.nan),
        ("outlier_std_ratio", -1.0),
        ("voxel_size", 0.0),
        ("voxel_size", math.nan),
        ("voxel_size", math.inf),
        ("max_range", math.inf),
        ("self_margin", -0.01),
    ],
)
def test_a_bad_fusion_parameter_is_refused_naming_it_and_its_value(key, value):
    with pytest.raises(ValueError, match=rf"FusionConfig\.{key}: expected .* got {value!r}"):
        FusionConfig(**{key: value})


def test_a_scan_pose_mismatch_names_both_counts():
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, np.array([1.0]))
    with pytest.raises(ValueError, match="got 2 scans and 3 poses"):
        fuse_scans([scan, scan], [Pose2D()] * 3, Pose2D(), 0.0)


@pytest.mark.parametrize("leader", [Pose2D(math.nan, 0.0, 0.0), Pose2D(0.0, 0.0, math.inf)])
def test_a_leader_pose_that_is_not_finite_is_refused_not_fused_into_open_space(leader):
    """Every return would be NaN in its frame and dropped: an empty fused scan, s_max, as if nothing were near."""
    scan = LaserScan(0.0, "lidar", 0.0, 0.1, 0.05, 8.0, np.array([0.5]))
    with pytest.raises(ValueError, match=r"fusion: expected a finite leader pose, got Pose2D\("):
        fuse_scans([scan], [Pose2D()], leader, 0.0)


def test_a_sensor_offset_that_is_not_finite_is_refused():
    """A NaN LiDAR mount would place every return at NaN, so fusion would see nothing."""
    with pytest.raises(ValueError, match=r"FusionConfig\.sensor_offset: expected a finite pose, got Pose2D\(x=nan"):
        FusionConfig(sensor_offset=Pose2D(math.nan, 0.0, 0.0))


def test_a_robot_is_removed_around_its_centre_not_around_its_lidar_mount():
    """The self filter is centred on each robot's position (base_link), wherever sensor_offset puts the LiDAR."""
    mount = Pose2D(0.15, 0.0, 0.0)
    behind = np.array([0.81, 0.0])  # 0.19 m behind robot B's centre (inside 0.2 m), 0.34 m from its mount
    ahead = np.array([1.0 + 0.3 * math.cos(0.35), 0.3 * math.sin(0.35)])  # 0.3 m from B's centre, 0.17 from its mount
    assert np.hypot(*(ahead - (1.15, 0.0))) < 0.2 < np.hypot(*(behind - (1.15, 0.0)))
    rays = [p - (mount.x, mount.y) for p in (behind, ahead)]  # robot A at the leader, heading 0: from its mount
    inc = math.atan2(rays[1][1], rays[1][0])
    scan = LaserScan(0.0, "lidar", 0.0, inc, 0.05, 8.0, np.array([np.hypot(*rays[0]), np.hypot(*rays[1])]))
    cfg = FusionConfig(outlier_neighbors=0, sensor_offset=mount)
    fused = fuse_scans([scan, None], [Pose2D(), Pose2D(1.0, 0.0, 0.0)], Pose2D(), 0.0, cfg)
    np.testing.assert_allclose(fused.robot_points[0], [behind, ahead], atol=1e-12)
    np.testing.assert_allclose(fused.points, [ahead], atol=1e-12)
