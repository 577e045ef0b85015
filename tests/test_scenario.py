"""Scenario files: the schema of DESIGN.md, and errors that name the file, the key and the expectation."""

import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from csmc.scenario import ScenarioError, builtin_scenarios, load_scenario, parse_scenario
from csmc.worldmap import WorldMap

BASE = {"name": "t", "leader": {"start": [0, 0, 0], "goal": [5, 0]}}
ROOM = {"bounds": [[-2, -2], [6, 2]]}
SLOTS = [{"radius": 1, "angle_deg": 0}, {"radius": 1, "angle_deg": 120}, {"radius": 1, "angle_deg": 240}]


def _write(tmp_path, data):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_builtins_load():
    names = builtin_scenarios()
    assert "open-field" in names
    for name in names:
        assert load_scenario(name).name == name


def test_design_md_example_parses():
    text = """
name: corridor
description: narrow corridor, formation must shrink
duration: 60
rates: {physics: 240, control: 50, lidar: 10}
map:
  bounds: [[-2, -4], [22, 4]]
  walls: [{from: [0, 0.8], to: [20, 0.8], thickness: 0.1}]
  boxes: [{center: [6, -1.5], size: [0.5, 0.5], yaw: 0.0}]
  cylinders: [{center: [9, 1.2], radius: 0.2}]
formation: {shape: triangle, radius: 0.6}
topology: complete
controller: csmc
leader: {start: [0, 0, 0], goal: [19, 0], max_speed: 0.3}
scaling: {s_min: 0.6, s_max: 1.0, d_safety: 0.25}
seed: 0
"""
    s = parse_scenario(yaml.safe_load(text), "corridor.yaml")
    assert s.map.walls[0].start == (0, 0.8) and s.build_topology().n == 3


@pytest.mark.parametrize(
    ("patch", "expect"),
    [
        ({"durationn": 5}, r"durationn: Extra inputs are not permitted; did you mean duration\? \(got 5\)"),
        ({"robot": {"footprint": 0.2}}, r"robot.footprint: Extra inputs .*; did you mean footprint_radius\?"),
        (
            {"map": {"bounds": [[-1, -1], [6, 6]], "boxes": [{"centre": [1, 2], "size": [1, 1]}]}},
            r"map.boxes.0.centre: Extra inputs are not permitted; did you mean center\?",
        ),
        ({"colour": "red"}, r"colour: Extra inputs are not permitted \(got 'red'\)(\n|$)"),  # nothing near it
        ({"duration": "long"}, r"duration: Input should be a valid number.*'long'"),
        ({"duration": -1}, r"duration: Input should be greater than 0"),
        ({"formation": {"shape": "hexagon"}}, r"formation.shape: .*expected one of triangle"),
        ({"scaling": {"s_min": 0.9, "s_max": 0.5}}, r"scaling: .*expected s_min <= s_max"),
        ({"topology": "mesh"}, r"topology"),
        ({"topology": [[0, 1], [1, 0]]}, r"expected a 3 x 3 matrix"),
        ({"map": {"bounds": [[0, 0], [-1, 5]]}}, r"map.bounds: .*max > min"),
        ({"map": {"bounds": [[0, 0], [5, -1]]}}, r"map.bounds: .*max > min"),
        (
            {"map": {"bounds": [[-1, -1], [6, 1]]}, "leader": {"goal": [5, 3]}},
            r"leader: path point \[5.0, 3.0\] lies outside",
        ),
        ({"map": {"bounds": [[-1, -1], [3, 3]]}}, r"leader: path point \[5.*outside map.bounds"),
        ({"leader": {"start": [0, 0, 0]}}, r"leader: .*expected leader.goal or leader.waypoints"),
        ({"rates": {"control": 500}}, r"rates: .*control"),
        ({"rates": {"lidar": 100}}, r"rates: .*expected lidar \(100.0 Hz\) <= control \(50.0 Hz\)"),
        ({"topology": {"adjacency": [[0, 0, 0], [0, 0, 0], [0, 0, 0]], "leader": [1, 0, 1]}}, r"spanning tree"),
        ({"gains": {"csmc": {"kk": 1}}}, r"gains.csmc: unknown gain\(s\) kk; expected any of c, k, delta"),
        ({"gains": {"smc": {"k": -1}}}, r"gains.smc: gains.k: expected a finite number > 0, got -1"),
        ({"gains": {"csmc": {"k": float("nan")}}}, r"gains.csmc: gains.k: expected a finite number > 0, got nan"),
        ({"gains": {"csmc": {"delta": float("inf")}}}, r"gains.csmc: gains.delta: expected a finite number > 0"),
        ({"gains": {"smc": {"c": [float("nan"), 1, 1]}}}, r"gains.smc: gains.c: expected three finite positive"),
        (
            {"gains": {"csmc": {"k": 0.08}, "smc": {"k": 0.05}}},
            r"gains: expected gains.csmc and gains.smc to be the same \(SMC, the baseline, runs on exactly CSMC's",
        ),
        ({"rates": {"physics": 1e9}}, r"rates: expected physics <= 10000 Hz \(0.1 ms steps"),
        (
            {"leader": {"goal": [5, 0], "max_speed": 1e30}},
            r"leader: max_speed 1e\+30 m/s is beyond robot.max_speed 0.6 m/s, so the followers could not keep up",
        ),
        ({"gains": {"flocking": {"epsilon": 0}}}, r"gains.flocking: gains.epsilon: expected a finite number > 0"),
        ({"gains": {"flocking": {"a": float("nan")}}}, r"gains.flocking: gains.a: expected a finite number > 0"),
        ({"gains": {"flocking": {"h_alpha": 1.0}}}, r"gains.flocking: gains.h_alpha: expected a number in \(0, 1\)"),
        ({"gains": {"flocking": {"k_theta": -1}}}, r"gains.flocking: gains.k_theta: expected a finite number >= 0"),
        ({"robot": {"lidar_range": [8, 0.12]}}, r"robot.lidar_range: .*expected \[range_min, range_max\].*\[8"),
        ({"robot": {"lidar_range": [1, 1]}}, r"robot.lidar_range: .*with range_min < range_max, got \[1.0, 1.0\]"),
        ({"robot": {"lidar_range": [0, 8]}}, r"robot.lidar_range.0: Input should be greater than 0"),
        ({"robot": {"lidar_beams": 0}}, r"robot.lidar_beams: Input should be greater than or equal to 1"),
        ({"robot": {"lidar_beams": 2.5}}, r"robot.lidar_beams: Input should be a valid integer"),
        ({"comm": {"delay_ticks": [[0, 1], [1, 0]]}}, r"comm.delay_ticks: expected a number or a 3 x 3 matrix"),
        ({"comm": {"delay_ticks": [[0, 1, 0], [1, 0, 1]]}}, r"comm.delay_ticks: .*got 2 row\(s\) of \[3, 3\] entries"),
        (
            {"map": {"bounds": [[-1, -1], [6, 6]], "walls": [{"from": [2, 0], "to": [2, 0], "thickness": 0.6}]}},
            r"map.walls.0: expected from and to at least 1 mm apart .*got \[2.0, 0.0\] and \[2.0, 0.0\]",
        ),
        ({"duration": 1e308}, r"duration: expected at least one control tick and at most 1e\+09.*got 1e\+308 s"),
        ({"duration": 0.01}, r"duration: expected at least one control tick .*from 0.02 s .*got 0.01 s"),
        (
            {"comm": {"drop_prob": [[0, 0.1, 0], [0.1, 0], [0, 0, 0]]}},
            r"comm.drop_prob: .*got 3 row\(s\) of \[3, 2, 3\]",
        ),
        (
            {"formation": {"shape": "polygon", "count": 4, "followers": SLOTS[:2]}},
            r"formation: expected no count with followers .*got count: 4",
        ),
        (
            {"formation": {"shape": "polygon", "followers": SLOTS}},
            r"formation: expected shape: custom or no shape with followers, got shape: 'polygon'",
        ),
        ({"formation": {"radius": 2, "followers": SLOTS}}, r"formation: expected no radius with followers"),
        (
            {"formation": {"followers": [SLOTS[0], SLOTS[1], {"radius": 1, "angle_deg": 360}]}},
            r"formation: the slots of followers 0 and 2 are 0.000 mm apart; expected every follower its own place",
        ),
        (
            {"formation": {"switch": {"to": {"followers": [SLOTS[0], SLOTS[1], SLOTS[1]]}, "at": 5}}},
            r"formation.switch.to: the slots of followers 1 and 2 are 0.000 mm apart",
        ),
        (
            {"formation": {"shape": "line", "count": 1}, "map": ROOM},
            r"formation: expected a slot away from the leader \(nominal radius R > 0.*or obstacle_aware: false",
        ),
        (
            {"formation": {"followers": [{"radius": 0, "angle_deg": 90}]}, "map": ROOM},
            r"formation: expected a slot away from the leader",
        ),
        (
            {"formation": {"followers": [{"radius": 0, "angle_deg": 90}]}},
            r"formation: expected a slot away from the leader",
        ),
        (
            {"leader": {"start": [1, 2, 0], "goal": [1, 2]}},
            r"leader: expected a goal or waypoints away from the start, got \[\[1.0, 2.0\]\] at the start",
        ),
        (
            {"leader": {"start": [1, 2, 0], "waypoints": [[1, 2], [1, 2]]}},
            r"leader: expected a goal or waypoints away from the start",
        ),
        (
            {"topology": {"adjacency": "complete", "leader": [1, 0]}},
            r"topology: leader links: expected one weight or 3 values \(one per follower\), got \[1.0, 0.0\]",
        ),
        (
            {"topology": [[0, 1, 1], [1, 0], [1, 1, 0]]},
            r"topology: adjacency: expected a 3 x 3 matrix for 3 followers, got rows of \[3, 2, 3\] entries",
        ),
        ({"name": "../../x"}, r"name: expected a run directory name of letters, digits.*got '../../x'"),
        ({"name": "runs/x"}, r"name: expected a run directory name"),
        ({"name": ".."}, r"name: expected a run directory name"),
        ({"name": ""}, r"name: expected a run directory name"),
    ],
)
def test_errors_name_file_key_and_expectation(tmp_path, patch, expect):
    path = _write(tmp_path, {**BASE, **patch})
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    text = str(err.value)
    assert str(path) in text
    assert __import__("re").search(expect, text, flags=__import__("re").S), text


def test_unknown_name_lists_builtins():
    with pytest.raises(ScenarioError, match="open-field"):
        load_scenario("no-such-scenario")


def test_yaml_syntax_error(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("name: [unclosed\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(path)


def test_overrides_and_degrees():
    s = load_scenario("open-field", controller="smc", seed=7, duration=3.0)
    assert (s.controller, s.seed, s.duration) == ("smc", 7, 3.0)
    s = parse_scenario({**BASE, "leader": {"start": [1, 2, 90], "goal": [5, 0]}})
    assert s.leader_start.theta == pytest.approx(1.5707963267948966)


@pytest.mark.parametrize(("yaw", "theta"), [(270, -math.pi / 2), (-180, math.pi), (540, math.pi), (450, math.pi / 2)])
def test_the_leader_start_yaw_is_wrapped_to_minus_pi_pi(yaw, theta):
    s = parse_scenario({**BASE, "leader": {"start": [0, 0, yaw], "goal": [5, 0]}})
    assert s.leader_start.theta == pytest.approx(theta)
    assert all(p.theta == pytest.approx(theta) for p in s.follower_starts())


def test_followers_alone_make_a_custom_formation_of_those_slots():
    s = parse_scenario({**BASE, "formation": {"followers": SLOTS}})
    assert s.formation.shape == "custom"
    np.testing.assert_allclose(s.build_formation().shape.radius, [1, 1, 1])
    np.testing.assert_allclose(s.build_formation().shape.angle, np.radians([0, 120, 240]))
    again = parse_scenario(json.loads(s.model_dump_json(by_alias=True)))  # scenario.json loads back
    assert again.formation == s.formation and (s.formation.radius, s.formation.count) == (None, None)


def test_a_single_slot_at_the_leader_is_refused_where_scaling_divides_by_r():
    one = {**BASE, "formation": {"shape": "line", "count": 1}}
    with pytest.raises(ScenarioError, match="expected a slot away from the leader"):
        parse_scenario({**one, "map": ROOM})
    assert parse_scenario({**one, "map": ROOM, "obstacle_aware": False}).build_formation().nominal_radius == 0


def test_start_poses_seeded():
    data = {**BASE, "start": {"position_noise": 0.1}}
    a = parse_scenario({**data, "seed": 1}).follower_starts()
    b = parse_scenario({**data, "seed": 1}).follower_starts()
    c = parse_scenario({**data, "seed": 2}).follower_starts()
    assert a == b and a != c
    exact = parse_scenario(BASE).follower_starts()
    assert exact[0].x == pytest.approx(0.6) and exact[0].y == pytest.approx(0.0)


@settings(max_examples=25, deadline=None)
@given(st.floats(-180, 180), st.floats(-4, 4), st.floats(-4, 4), st.integers(0, 2**16))
def test_start_poses_turn_and_move_with_the_leaders_start(yaw, tx, ty, seed):
    """Frame invariance: the noisy starts, seen from the leader's start, do not depend on where it stands."""
    data = {**BASE, "seed": seed, "start": {"position_noise": 0.1, "heading_noise_deg": 5}}
    here = parse_scenario(data)
    there = parse_scenario({**data, "leader": {**BASE["leader"], "start": [tx, ty, yaw]}})

    def relative(sc):
        o = sc.leader_start
        c, s = math.cos(o.theta), math.sin(o.theta)
        return [
            (
                c * (p.x - o.x) + s * (p.y - o.y),
                -s * (p.x - o.x) + c * (p.y - o.y),
                math.remainder(p.theta - o.theta, math.tau),
            )
            for p in sc.follower_starts()
        ]

    for a, b in zip(relative(here), relative(there), strict=True):
        assert a == pytest.approx(b, abs=1e-9)


def test_gains_from_yaml_lists_become_the_controllers_gains():
    from csmc.runner import run

    s = parse_scenario({**BASE, "gains": {"csmc": {"c": [0.4, 0.4, 0.6], "k": 0.08}}, "duration": 0.1})
    ctrl = run(s, "kinematic").controllers[0]
    assert ctrl.gains.c == (0.4, 0.4, 0.6) and ctrl.gains.k == 0.08


@pytest.mark.parametrize("given", ["csmc", "smc"])
def test_csmc_and_smc_run_on_one_set_of_sliding_mode_gains(given):
    """The baseline gets exactly CSMC's parameters, whichever key the scenario sets them under."""
    from csmc.runner import run

    gains = {given: {"c": [0.4, 0.4, 0.6], "k": 0.08}, "flocking": {"c1_gamma": 3.0}}
    for controller in ("csmc", "smc"):
        s = parse_scenario({**BASE, "gains": gains, "controller": controller, "duration": 0.1})
        ctrl = run(s, "kinematic").controllers[0]
        assert ctrl.name == controller and ctrl.gains.c == (0.4, 0.4, 0.6) and ctrl.gains.k == 0.08
    flock = run(parse_scenario({**BASE, "gains": gains, "controller": "flocking", "duration": 0.1}), "kinematic")
    assert flock.controllers[0].gains.c1_gamma == 3.0


@pytest.mark.parametrize("aware", [True, False])
def test_followers_start_on_their_slots_at_s_max(aware):
    """The scale starts at s_max (and stays there without the obstacle-aware layer): so do the start poses."""
    from csmc.runner import run

    s = parse_scenario(
        {
            **BASE,
            "scaling": {"s_max": 0.8, "s_min": 0.5},
            "start": {"position_noise": 0.0, "heading_noise_deg": 0.0},
            "obstacle_aware": aware,
            "duration": 0.02,
        }
    )
    radius = s.build_formation().nominal_radius
    for q in s.follower_starts():
        assert math.dist((q.x, q.y), s.leader_start.as_tuple()[:2]) == pytest.approx(0.8 * radius)
    log = run(s, "kinematic").log.arrays()
    assert log["scale"][0] == pytest.approx(0.8)
    np.testing.assert_allclose(log["poses"][0], log["targets"][0], atol=1e-12)


def test_a_scenario_file_with_a_key_given_twice_or_not_utf8_is_refused_naming_it(tmp_path):
    dup = tmp_path / "dup.yaml"
    dup.write_text("name: d\nduration: 5\nleader: {goal: [1, 0]}\nduration: 7\n")
    with pytest.raises(
        ScenarioError, match=r"(?s)dup.yaml: .*found key 'duration' again \(first on line 2\).*dup.yaml\", line 4"
    ):
        load_scenario(dup)
    nested = tmp_path / "nested.yaml"
    nested.write_text("name: d\nleader: {goal: [1, 0], goal: [2, 0]}\n")
    with pytest.raises(ScenarioError, match=r"found key 'goal' again"):
        load_scenario(nested)
    merged = tmp_path / "merged.yaml"  # a YAML merge key may repeat keys: the later ones override
    merged.write_text("base: &b {goal: [1, 0]}\nname: m\nleader: {<<: *b, goal: [2, 0]}\n")
    with pytest.raises(ScenarioError, match=r"base"):  # read fine; base itself is not a scenario key
        load_scenario(merged)
    nested_merge = tmp_path / "nested_merge.yaml"  # an anchor merged where it is itself a merge: valid YAML
    nested_merge.write_text("name: n\ndefs: {a: &a {x: 0}, b: &b {<<: *a, x: 1}}\nleader: {<<: *b, x: 2}\n")
    with pytest.raises(ScenarioError, match=r"defs") as refused:
        load_scenario(nested_merge)
    assert "again" not in str(refused.value)  # read fine; defs and x are just not scenario keys
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe name")
    with pytest.raises(ScenarioError, match=r"bin.yaml: not UTF-8 text .*expected a YAML scenario"):
        load_scenario(binary)


def test_an_override_that_breaks_a_scenario_is_named_as_the_override_and_a_files_own_problem_as_the_files(tmp_path):
    with pytest.raises(ScenarioError, match=r"(?s)open-field.yaml with duration: 0.001 overridden: .*got 0.001 s"):
        load_scenario("open-field", duration=0.001)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nleader: {goal: [5, 0]}\nduration: -1\n")
    with pytest.raises(ScenarioError) as own:
        load_scenario(bad, seed=3, controller="smc")
    assert str(own.value).startswith(f"{bad}: 1 problem(s)") and "duration" in str(own.value)
    assert load_scenario(bad, duration=5).duration == 5, "an override may mend the file's own problem"


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from(["{:e}", "{:E}", "{:.3e}", "{:g}", "{!r}"]))
def test_yaml_reads_every_float_form_as_a_number(x, form):
    """YAML 1.2 floats (5e-2, 1.5e3, 1E6), which PyYAML's YAML 1.1 resolver reads as strings."""
    import tempfile
    from pathlib import Path

    from csmc.yamlfile import load_yaml

    text = form.format(x)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.yaml"
        path.write_text(f"v: {text}\n")
        assert load_yaml(path, "test")["v"] == float(text)


def test_numbers_in_exponent_form_load_and_booleans_are_refused_as_numbers(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("name: e\nduration: 2e1\nleader: {goal: [1, 0], max_speed: 3e-1}\ngains: {csmc: {k: 5e-2}}\n")
    s = load_scenario(path)
    assert (s.duration, s.leader.max_speed, s.gains["csmc"]["k"]) == (20.0, 0.3, 0.05)
    for key, value in [("duration", "true"), ("seed", "yes"), ("robot", "{lidar_beams: on}"),
                       ("rates", "{physics: true}"), ("formation", "{count: true}")]:  # fmt: skip
        path.write_text(f"name: b\nleader: {{goal: [1, 0]}}\n{key}: {value}\n")
        with pytest.raises(ScenarioError, match=r"expected a number, not a boolean .*\(got True\)"):
            load_scenario(path)
    path.write_text("name: b\nleader: {goal: [1, 0]}\nobstacle_aware: 'yes'\n")
    with pytest.raises(ScenarioError, match=r"obstacle_aware: Input should be a valid boolean \(got 'yes'\)"):
        load_scenario(path)
    path.write_text("name: b\nleader: {goal: [1, 0]}\nformation: {radius: 0}\n")
    with pytest.raises(ScenarioError, match=r"formation.radius: Input should be greater than 0 \(got 0\)"):
        load_scenario(path)


def test_a_directory_given_as_the_scenario_is_named_as_one(tmp_path):
    with pytest.raises(ScenarioError, match=r": a directory; expected a scenario YAML file or a built-in's name"):
        load_scenario(tmp_path)


def test_a_scalar_yaml_takes_for_a_date_that_is_none_names_the_file(tmp_path):
    path = tmp_path / "date.yaml"
    path.write_text("name: d\nleader: {goal: [1, 0]}\ndescription: 2026-13-45\n")
    with pytest.raises(ScenarioError, match=r"date.yaml: not valid YAML: month must be in 1..12"):
        load_scenario(path)


@pytest.mark.parametrize(
    ("obstacle", "refused"),
    [
        ({"boxes": [{"center": [7.0, 0], "size": [1.0, 1.0]}]}, True),  # 0.5 m beyond x_max 6
        ({"boxes": [{"center": [6.4, 0], "size": [1.0, 1.0]}]}, False),  # straddles x_max
        ({"boxes": [{"center": [6.6, 0], "size": [1.0, 1.0], "yaw": 45}]}, False),  # only its corner reaches in
        ({"boxes": [{"center": [6.3, 0], "size": [2.0, 0.2], "yaw": 90}]}, True),  # turned: 0.2 m wide in x
        ({"walls": [{"from": [-1, 2.04], "to": [5, 2.04], "thickness": 0.1}]}, False),  # its near face at 1.99
        ({"walls": [{"from": [-1, 2.2], "to": [5, 2.2], "thickness": 0.1}]}, True),
        ({"cylinders": [{"center": [0, -2.3], "radius": 0.2}]}, True),
        ({"cylinders": [{"center": [0, -2.1], "radius": 0.2}]}, False),
    ],
)
def test_an_obstacle_wholly_outside_the_map_bounds_is_refused_naming_it(tmp_path, obstacle, refused):
    """The planner's grid covers only the bounds, so an obstacle beyond them would be physics without a plan."""
    path = _write(tmp_path, {**BASE, "map": {**ROOM, **obstacle}})
    if not refused:
        assert load_scenario(path).map is not None
        return
    (key,) = obstacle
    with pytest.raises(ScenarioError, match=rf"map: {key}\[0\] spans .* wholly outside map.bounds \[\[-2.0, -2.0\]"):
        load_scenario(path)


def test_an_empty_scenario_file_is_named_as_empty(tmp_path):
    (tmp_path / "empty.yaml").write_text("")
    with pytest.raises(ScenarioError, match=r"empty.yaml: expected a mapping of scenario keys .*, got an empty file$"):
        load_scenario(tmp_path / "empty.yaml")


def test_sparse_dense_grows_denser_and_closer_along_its_path():
    """The issue's sparse-dense world: each third of the leader's path has more obstacles, nearer to it."""
    sc = load_scenario("sparse-dense")
    world = WorldMap(sc.map)
    start, goal = np.array(sc.leader.start[:2]), np.array(sc.leader.goal)
    along = np.linspace(0.0, 1.0, 3001)
    path = start + along[:, None] * (goal - start)
    centres = np.array([o.center for o in [*sc.map.cylinders, *sc.map.boxes]])
    share = (centres - start) @ (goal - start) / np.dot(goal - start, goal - start)
    counts = [int(np.sum((k / 3 <= share) & (share < (k + 1) / 3))) for k in range(3)]
    nearest = [float(world.distance(path[(k / 3 <= along) & (along <= (k + 1) / 3)]).min()) for k in range(3)]
    assert counts[0] < counts[1] < counts[2] and sum(counts) == len(centres)
    assert nearest[0] > nearest[1] > nearest[2]


def test_waypoints_may_begin_at_the_start_when_a_later_one_leads_away():
    """Only a path that never leaves the start is refused; a first waypoint repeating the start is harmless."""
    s = parse_scenario({**BASE, "leader": {"start": [1, 2, 0], "waypoints": [[1, 2], [4, 2]]}})
    assert s.given_path() == [(1, 2), (1, 2), (4, 2)]


def test_equal_scale_bounds_are_a_fixed_scale():
    """s_min <= s_max, as the error says: equal bounds hold the formation at one scale."""
    s = parse_scenario({**BASE, "scaling": {"s_min": 0.8, "s_max": 0.8}})
    assert (s.scaling.s_min, s.scaling.s_max) == (0.8, 0.8)


def test_the_start_heading_noise_is_a_std_dev_in_degrees():
    """One degree of noise never turns 30 starts by five degrees (five sigma), and does turn them."""
    data = {**BASE, "formation": {"shape": "polygon", "count": 10}, "start": {"heading_noise_deg": 1.0}}
    turned = [p.theta for seed in range(3) for p in parse_scenario({**data, "seed": seed}).follower_starts()]
    exact = [p.theta for p in parse_scenario({**data, "start": {}}).follower_starts()]
    offsets = np.abs([math.remainder(t - e, math.tau) for t, e in zip(turned, exact * 3, strict=True)])
    assert math.radians(0.1) < offsets.max() < math.radians(5)


def test_a_named_shapes_radius_or_count_given_as_null_takes_the_default():
    """YAML writes an empty key as null: for a named shape that means not given, as for custom slots."""
    given = parse_scenario({**BASE, "formation": {"shape": "triangle", "radius": None, "count": None}})
    assert given.formation == parse_scenario(BASE).formation
    assert (given.formation.radius, given.formation.count) == (0.6, 3)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 999),
    st.sampled_from(["", ".", ".5"]),
    st.sampled_from(["e", "E"]),
    st.sampled_from(["", "-", "+"]),
    st.integers(0, 30),
    st.booleans(),
)
def test_yaml_reads_an_exponent_without_a_sign_or_a_dot_as_a_float(whole, dot, e, sign, power, lead):
    """The YAML 1.2 forms the docs name (5e-2, 1.5e3, 1E6, .5e3) are floats, not strings pydantic happens to parse."""
    import tempfile
    from pathlib import Path

    from csmc.yamlfile import load_yaml

    text = f"{'' if lead and dot == '.5' else whole}{dot}{e}{sign}{power}"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.yaml"
        path.write_text(f"v: {text}\n")
        v = load_yaml(path, "test")["v"]
    assert isinstance(v, float) and v == float(text), (text, v)


def test_keys_of_different_types_with_the_same_text_are_two_keys(tmp_path):
    """An int key 1 and a string key '1' are different keys in YAML, not one given twice."""
    from csmc.yamlfile import load_yaml

    path = tmp_path / "k.yaml"
    path.write_text("1: a\n'1': b\n")
    assert load_yaml(path, "test") == {1: "a", "1": "b"}


def test_a_merge_key_given_twice_in_one_mapping_is_refused(tmp_path):
    """Two `<<` in one mapping is a key given twice: PyYAML would let the second's keys win silently."""
    path = tmp_path / "merge2.yaml"
    path.write_text("a: &a {goal: [1, 0]}\nb: &b {goal: [2, 0]}\nname: m\nleader: {<<: *a, <<: *b}\n")
    with pytest.raises(ScenarioError, match=r"(?s)merge2.yaml: .*found key '<<' again \(first on line 4\)") as twice:
        load_scenario(path)
    assert "merge several mappings as <<: [*a, *b]" in str(twice.value)
    path.write_text("a: &a {goal: [1, 0]}\nb: &b {goal: [2, 0]}\nname: m\nleader: {<<: [*a, *b]}\n")
    with pytest.raises(ScenarioError, match=r"\ba\b") as refused:  # read fine; a and b are not scenario keys
        load_scenario(path)
    assert "again" not in str(refused.value)
