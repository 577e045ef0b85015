"""Global planning: clear of the s_min footprint, smoothed, usable by PathLeader, clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csmc.leader import PathLeader
from csmc.planning import (
    OccupancyGrid,
    PlanningError,
    footprint_radius,
    grid_path,
    occupancy_grid,
    path_clearance,
    plan_for_scenario,
    plan_path,
    shortcut,
)
from csmc.scenario import MapSpec, parse_scenario
from csmc.types import Pose2D

RES = 0.05
INFLATION = 0.51  # s_min R + footprint = 0.6 * 0.6 + 0.15


def spec(**kw) -> MapSpec:
    return MapSpec.model_validate({"bounds": [[-2, -4], [22, 4]], **kw})


# A 24 m x 8 m map: a corridor, an L-turn down into a room with a box and two posts.
BIG = spec(
    walls=[
        {"from": [0, 1.0], "to": [14, 1.0]},
        {"from": [0, -1.0], "to": [12, -1.0]},
        {"from": [14, 1.0], "to": [14, -3.8]},
        {"from": [12, -1.0], "to": [12, -3.8]},
    ],
    boxes=[{"center": [17.5, 0.0], "size": [1.0, 2.0], "yaw": 20.0}],
    cylinders=[{"center": [19.0, -2.0], "radius": 0.3}, {"center": [16.0, 2.5], "radius": 0.4}],
)


def test_path_joins_start_and_goal_and_stays_clear_of_the_inflated_map():
    path = plan_path(BIG, (0.0, 0.0), (13.0, -3.0), INFLATION)
    assert path[0] == (0.0, 0.0) and path[-1] == (13.0, -3.0)
    assert path_clearance(BIG, path) >= INFLATION - RES
    assert len(path) <= 8  # shortcutting leaves the corner points, not one per cell


def test_paths_keep_to_the_middle_of_passages():
    centred = plan_path(BIG, (0.0, 0.0), (13.0, -3.0), INFLATION)
    hugging = plan_path(BIG, (0.0, 0.0), (13.0, -3.0), INFLATION, wall_weight=0.0)
    assert path_clearance(BIG, centred) > path_clearance(BIG, hugging) + 0.1


def test_an_empty_map_gives_the_straight_line():
    path = plan_path(spec(), (-1.0, -3.0), (21.0, 3.0), INFLATION)
    assert path == [(-1.0, -3.0), (21.0, 3.0)]


def test_smoothing_shortens_the_grid_path():
    grid = occupancy_grid(BIG, INFLATION, RES)
    raw = grid_path(grid, (0.0, 0.0), (20.5, 2.5), BIG.bounds, soft=INFLATION + 0.3, weight=2.0)
    smooth = np.array(plan_path(BIG, (0.0, 0.0), (20.5, 2.5), INFLATION))
    length = [np.hypot(*np.diff(p, axis=0).T).sum() for p in (raw, smooth)]
    assert length[1] < length[0] and len(smooth) < len(raw) / 20
    assert path_clearance(BIG, smooth.tolist()) >= INFLATION - RES


def test_spline_option_stays_clear_and_is_dense():
    path = plan_path(BIG, (0.0, 0.0), (13.0, -3.0), INFLATION, spline_spacing=0.1)
    steps = np.hypot(*np.diff(np.array(path), axis=0).T)
    assert len(path) > 100 and steps.max() < 0.15
    assert path_clearance(BIG, path) >= INFLATION - RES


def test_a_gap_narrower_than_the_s_min_footprint_is_not_taken():
    def gap(width: float) -> MapSpec:
        return spec(
            walls=[
                {"from": [5, -4], "to": [5, -width / 2 - 0.05]},
                {"from": [5, width / 2 + 0.05], "to": [5, 4]},
            ]
        )

    with pytest.raises(PlanningError, match=r"goal \[10.0, 0.0\] cannot be reached from the start \[0.0, 0.0\]"):
        plan_path(gap(0.9), (0.0, 0.0), (10.0, 0.0), INFLATION)
    path = plan_path(gap(1.3), (0.0, 0.0), (10.0, 0.0), INFLATION)
    assert path_clearance(gap(1.3), path) >= INFLATION - RES


def test_blocked_endpoints_are_refused_with_the_reason():
    box = spec(boxes=[{"center": [8.0, 0.0], "size": [2.0, 2.0]}])
    with pytest.raises(PlanningError, match=r"goal \[8.0, 0.0\] lies inside an obstacle"):
        plan_path(box, (0.0, 0.0), (8.0, 0.0), INFLATION)
    with pytest.raises(PlanningError, match=r"start \[6.7, 0.0\] is blocked: 0.300 m .* needs 0.510 m"):
        plan_path(box, (6.7, 0.0), (0.0, 0.0), INFLATION)
    with pytest.raises(PlanningError, match=r"goal \[30.0, 0.0\] lies outside the map bounds"):
        plan_path(box, (0.0, 0.0), (30.0, 0.0), INFLATION)


@pytest.mark.parametrize("far", [1.03, 1.04])
def test_every_point_within_the_bounds_has_its_cell(far):
    """Bounds that are no whole number of cells: the last partial cell is on the grid, not outside it."""
    bounds = MapSpec(bounds=[[0, 0], [1.04, 1]])
    assert plan_path(bounds, (0.1, 0.5), (far, 0.5), 0.0) == [(0.1, 0.5), (far, 0.5)]
    rows, cols = occupancy_grid(bounds, 0.0).shape
    assert (rows, cols) == (21, 22)


def test_a_map_too_large_to_plan_on_is_refused_before_allocating():
    huge = MapSpec(bounds=[[0, 0], [2000, 2000]])
    with pytest.raises(PlanningError, match=r"is 1,600,080,001 cells; expected at most 1,200,000 .* leader.waypoints"):
        plan_path(huge, (1.0, 1.0), (9.0, 9.0), INFLATION)


def scenario(**kw):
    base = {
        "name": "plan",
        "map": {"bounds": [[-2, -4], [22, 4]], "walls": [{"from": [4, -4], "to": [4, 1.5]}]},
        "leader": {"start": [0, 0, 0], "goal": [10, 0]},
        "formation": {"shape": "triangle", "radius": 0.6},
        "scaling": {"s_min": 0.6},
        "robot": {"footprint_radius": 0.15},
    }
    return parse_scenario({**base, **kw})


def test_scenario_plan_inflates_for_the_formation_at_s_min_and_drives_the_leader_to_the_goal():
    sc = scenario()
    assert footprint_radius(sc) == pytest.approx(INFLATION)
    path = plan_for_scenario(sc)
    assert path_clearance(sc.map, path) >= INFLATION - RES
    assert max(y for _, y in path) > 1.5 + INFLATION - RES  # round the end of the wall
    leader = PathLeader(path, Pose2D(0.0, 0.0, 0.0), 0.5, math.radians(90), 0.4, 0.1)
    for _ in range(3000):
        leader.advance(0.02)
        if leader.reached:
            break
    assert leader.reached and math.hypot(leader.pose.x - 10.0, leader.pose.y) < 0.1


def test_both_arms_of_the_obstacle_aware_ablation_plan_the_one_path():
    """docs/perception.md: the planner inflates by s_min R + footprint with the layer off too, so the ablation's two
    runs differ only in the layer; the inflation follows s_min, which a different path shows."""
    on, off = scenario(), scenario(obstacle_aware=False)
    assert plan_for_scenario(off) == plan_for_scenario(on)
    assert plan_for_scenario(scenario(scaling={"s_min": 1.0})) != plan_for_scenario(on)


def test_a_scenario_without_a_goal_or_map_is_refused():
    with pytest.raises(PlanningError, match="expected a map"):
        plan_for_scenario(scenario(map=None))
    with pytest.raises(PlanningError, match="expected leader.goal"):
        plan_for_scenario(scenario(leader={"start": [0, 0, 0], "waypoints": [[1, 0]]}))


def test_the_whole_24_by_8_m_map_is_crossed_clear_of_it():
    """Planning speed on this map (<= 0.5 s) is `tools/bench.py perception`'s planning_24x8m_5cm_s, not timed here."""
    path = plan_path(BIG, (0.0, 0.0), (20.5, 2.5), INFLATION)
    assert path[0] == (0.0, 0.0) and path[-1] == (20.5, 2.5)
    assert path_clearance(BIG, path) >= INFLATION - RES


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0.5, 5.5), st.floats(-1.8, 1.8), st.floats(0.1, 0.6)), min_size=0, max_size=8),
    st.floats(-1.5, 1.5),
    st.floats(-1.5, 1.5),
)
def test_random_posts_give_a_clear_path_or_a_clear_error(posts, y0, y1):
    m = MapSpec.model_validate(
        {"bounds": [[-1, -2], [7, 2]], "cylinders": [{"center": [x, y], "radius": r} for x, y, r in posts]}
    )
    try:
        path = plan_path(m, (-0.5, y0), (6.5, y1), 0.3)
    except PlanningError as exc:
        assert "start" in str(exc) or "goal" in str(exc)
        return
    assert path[0] == (-0.5, y0) and path[-1] == (6.5, y1)
    assert path_clearance(m, path) >= 0.3 - RES


def test_a_plan_that_cannot_be_made_names_the_scenario():
    boxed = {"bounds": [[-2, -4], [22, 4]], "boxes": [{"center": [0.6, 0.0], "size": [0.4, 0.4]}]}
    with pytest.raises(PlanningError, match=r"^plan: planning: the start \[0.0, 0.0\] is blocked"):
        plan_for_scenario(scenario(map=boxed))


def _grid(clearance: list[list[float]]) -> tuple[OccupancyGrid, tuple[tuple[float, float], tuple[float, float]]]:
    """A 1 m grid of the given clearances (row = y, col = x) inflated by 0.5 m, and its bounds."""
    c = np.array(clearance, dtype=float)
    return OccupancyGrid((0.0, 0.0), 1.0, c, 0.5), ((0.0, 0.0), (c.shape[1] - 1.0, c.shape[0] - 1.0))


def test_a_diagonal_step_never_cuts_the_corner_of_an_occupied_cell():
    """Free (0, 0) and (1, 1): with both cells beside the diagonal occupied there is no path, with one it goes round."""
    grid, bounds = _grid([[2.0, -1.0], [-1.0, 2.0]])
    with pytest.raises(PlanningError, match="cannot be reached"):
        grid_path(grid, (0.0, 0.0), (1.0, 1.0), bounds, soft=1.0, weight=0.0)
    grid, bounds = _grid([[2.0, 2.0], [-1.0, 2.0]])
    path = grid_path(grid, (0.0, 0.0), (1.0, 1.0), bounds, soft=1.0, weight=0.0)
    assert path.tolist() == [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]


@pytest.mark.parametrize(
    ("goal", "length"), [((8.0, 0.0), 8.0), ((8.0, 2.0), 6.0 + 2 * math.sqrt(2)), ((3.0, 4.0), 1 + 3 * math.sqrt(2))]
)
def test_a_grid_path_in_the_open_is_a_shortest_one(goal, length):
    """Diagonal steps cost sqrt(2) cells: the 8-connected path's length is the octile distance, with no zigzag."""
    grid, bounds = _grid([[5.0] * 9] * 5)
    path = grid_path(grid, (0.0, 0.0), goal, bounds, soft=1.0, weight=1.0)
    assert np.hypot(*np.diff(path, axis=0).T).sum() == pytest.approx(length)


@pytest.mark.parametrize(("weight", "lane"), [(0.6, False), (0.2, True)])
def test_a_cell_at_the_inflation_edge_costs_one_plus_the_wall_weight(weight, lane):
    """From (0, 1) to (4, 1): the y = 0 lane lies at the inflation (cost factor 1 + w), 6 steps costing 1 + 5 (1 + w)
    (half a step on and half off it); the clear detour by y = 3 costs its 8 steps. The lane only while 6 + 5 w < 8."""
    grid, bounds = _grid(
        [
            [0.5, 0.5, 0.5, 0.5, 0.5],
            [2.0, -1.0, -1.0, -1.0, 2.0],
            [2.0, -1.0, -1.0, -1.0, 2.0],
            [2.0, 2.0, 2.0, 2.0, 2.0],
        ]
    )
    path = grid_path(grid, (0.0, 1.0), (4.0, 1.0), bounds, soft=1.0, weight=weight)
    assert {0.0, 3.0} & set(path[:, 1].tolist()) == ({0.0} if lane else {3.0})  # the lane's y, or the detour's


def test_shortcuts_of_a_path_that_hugs_the_walls_stay_in_free_cells():
    """With no wall cost the grid path runs along the inflation; a shortcut never crosses into inflated cells."""
    path = np.array(plan_path(BIG, (0.0, 0.0), (20.5, 2.5), INFLATION, wall_weight=0.0))
    grid = occupancy_grid(BIG, INFLATION, RES)
    samples = [a + np.linspace(0.0, 1.0, 1000)[:, None] * (b - a) for a, b in zip(path[:-1], path[1:], strict=True)]
    rows, cols = grid.cells(np.vstack(samples))
    assert not grid.occupied[rows, cols].any()


def test_a_goal_in_the_start_cell_is_still_the_last_waypoint():
    """1 cm apart, start and goal share a cell (a one-cell grid path): the waypoints are still exactly both."""
    assert plan_path(spec(), (1.0, 1.0), (1.01, 1.0), INFLATION) == [(1.0, 1.0), (1.01, 1.0)]


@pytest.mark.parametrize("options", [{"wall_weight": -2.0}, {"wall_weight": math.nan}, {"soft_margin": math.inf}])
def test_a_wall_cost_that_is_negative_or_not_a_number_is_refused(options):
    """Below -1 the edge costs were negative and Dijkstra never returned; NaN said the goal could not be reached."""
    with pytest.raises(PlanningError, match="expected a wall weight >= 0 and a finite soft margin"):
        plan_path(BIG, (0.0, 0.0), (13.0, -3.0), INFLATION, **options)


@pytest.mark.parametrize(
    ("start", "goal", "length"),
    [
        ((8.0, 4.0), (0.0, 0.0), 4 + 4 * math.sqrt(2)),  # down and left
        ((0.0, 4.0), (8.0, 0.0), 4 + 4 * math.sqrt(2)),  # down and right
        ((8.0, 0.0), (0.0, 4.0), 4 + 4 * math.sqrt(2)),  # up and left
        ((8.0, 2.0), (0.0, 2.0), 8.0),  # left
        ((4.0, 4.0), (4.0, 0.0), 4.0),  # down
    ],
)
def test_a_grid_path_in_the_open_is_a_shortest_one_in_every_direction(start, goal, length):
    """All eight moves: the octile distance whichever way the goal lies (the test above only goes up and right)."""
    grid, bounds = _grid([[5.0] * 9] * 5)
    path = grid_path(grid, start, goal, bounds, soft=1.0, weight=1.0)
    assert np.hypot(*np.diff(path, axis=0).T).sum() == pytest.approx(length)


def test_a_diagonal_step_never_cuts_the_corner_on_either_side():
    """The mirror of the test above: the occupied cell beside the diagonal at (1, 0) instead of (0, 1)."""
    grid, bounds = _grid([[2.0, -1.0], [2.0, 2.0]])
    path = grid_path(grid, (0.0, 0.0), (1.0, 1.0), bounds, soft=1.0, weight=0.0)
    assert path.tolist() == [[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]]


def test_an_edge_costs_the_mean_of_its_two_cells_so_a_path_reversed_is_the_path_back():
    """Cells cost 1 + w closeness (w = 2, closeness 1 at the 0.5 m inflation, 0 from 1.5 m): X at (1, 1) costs 3,
    Y at (1, 0) 2.9, the rest 1. From (0, 0) to (2, 1), by X (diagonal, then straight) costs sqrt(2) (1 + 3) / 2
    + (3 + 1) / 2 = 4.83, by Y (straight, then diagonal) (1 + 2.9) / 2 + sqrt(2) (2.9 + 1) / 2 = 4.71, three
    straight steps 5: the path goes by Y, both ways. Costing an edge by the cell it leaves went by X one way (4.41)
    and by Y the other."""
    grid, bounds = _grid([[2.0, 0.55, 2.0], [2.0, 0.5, 2.0]])
    there = grid_path(grid, (0.0, 0.0), (2.0, 1.0), bounds, soft=1.5, weight=2.0)
    back = grid_path(grid, (2.0, 1.0), (0.0, 0.0), bounds, soft=1.5, weight=2.0)
    assert there.tolist() == [[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]]
    assert back.tolist() == there[::-1].tolist()


def test_a_point_belongs_to_the_cell_of_the_nearest_centre():
    """Centres at origin + (col, row) x resolution: a point 0.4 cell past a centre is in that cell, 0.6 past in the
    next, on both axes."""
    grid = OccupancyGrid((-2.0, -4.0), 0.05, np.zeros((161, 481)), 0.0)
    assert grid.cell((-2.0 + 3.4 * 0.05, -4.0 + 7.6 * 0.05)) == (8, 3)
    assert grid.cell((-2.0 + 3.6 * 0.05, -4.0 + 7.4 * 0.05)) == (7, 4)


def test_a_shortcut_is_checked_finely_enough_not_to_jump_an_occupied_cell():
    """(0, 0) to (2, 0) passes through the occupied cell (1, 0) between its end points: the corner stays."""
    grid, _ = _grid([[2.0, -1.0, 2.0], [2.0, 2.0, 2.0]])
    path = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    assert shortcut(grid, path, soft=1.0).tolist() == path.tolist()


def test_a_shortcut_never_lowers_the_clearance_of_the_stretch_it_replaces():
    """The stretch by (1, 1) keeps 2 m from walls (capped at the 2 m soft distance); the shortcut by (1, 0) would
    pass at 0.8 m, free (inflation 0.5 m) but nearer the wall by more than half a cell: not taken."""
    grid, _ = _grid([[2.0, 0.8, 2.0], [2.0, 2.0, 2.0]])
    path = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    assert shortcut(grid, path, soft=2.0).tolist() == path.tolist()
    assert shortcut(grid, path, soft=1.0).tolist() == [[0.0, 0.0], [2.0, 0.0]]  # capped at 1 m: 0.8 is near enough


def test_path_clearance_includes_the_last_point():
    """The path ends 0.5 m from a post's edge, the nearest it comes: the last sample is that end point."""
    posts = spec(cylinders=[{"center": [2.0, 0.0], "radius": 0.5}])
    assert path_clearance(posts, [(0.0, 0.0), (1.0, 0.0)]) == pytest.approx(0.5, abs=1e-12)
    assert path_clearance(posts, [(1.0, 0.0), (0.0, 0.0)]) == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize("inflation", [-0.1, math.nan, math.inf])
def test_an_inflation_that_is_negative_or_not_finite_is_refused(inflation):
    with pytest.raises(PlanningError, match=rf"expected an inflation radius >= 0 m, got {inflation!r}"):
        plan_path(spec(), (0.0, 0.0), (1.0, 0.0), inflation)


def test_an_end_point_just_inside_an_obstacle_is_said_to_be_inside_it():
    """3 cm into a box (its edge at x = 7.02, less than a cell): inside (signed distance -0.030 m), not merely too
    near it."""
    box = spec(boxes=[{"center": [8.02, 0.0], "size": [2.0, 2.0]}])
    with pytest.raises(PlanningError, match=r"goal \[7.05, 0.0\] lies inside an obstacle \(signed distance -0.030 m\)"):
        plan_path(box, (0.0, 0.0), (7.05, 0.0), INFLATION)
