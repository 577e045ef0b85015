"""The `csmc` command: run files as DESIGN.md specifies, metrics of a trajectory, scenarios, bad input."""

import argparse
import csv
import json
import os
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st

from csmc.argtypes import bounded
from csmc.cli import _parser, main
from sim.window import WindowClosed

REQUIRED_METRICS = {
    "rmse_dist", "rmse_rad", "rmse_sigma_scale", "rmse_sigma_circ", "j_track", "j_cons", "j_overall",
    "collisions", "min_clearance", "min_robot_distance", "success",
}  # fmt: skip


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert (
        main(
            [
                "run",
                "open-field",
                "--backend",
                "kinematic",
                "--duration",
                "8",
                "--seed",
                "3",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    return out


def test_run_writes_trajectory_and_metrics(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert REQUIRED_METRICS <= set(m) and m["seed"] == 3 and m["controller"] == "csmc"
    assert m["interrupted"] is False and m["stopped_by"] is None  # ran its whole --duration
    with (run_dir / "trajectory.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:9] == ["t", "robot", "x", "y", "theta", "x_d", "y_d", "theta_d", "scale"]
    assert {r["robot"] for r in rows} == {"0", "1", "2"}
    assert len(rows) == 3 * 400  # 8 s at 50 Hz, one row per robot per tick


def test_metrics_command_reproduces_the_run_metrics(run_dir, capsys):
    assert main(["metrics", str(run_dir / "trajectory.csv")]) == 0
    got = json.loads(capsys.readouterr().out)
    ran = json.loads((run_dir / "metrics.json").read_text())
    for key in ("rmse_dist", "rmse_sigma_scale", "j_overall", "min_robot_distance", "chattering"):
        assert got[key] == pytest.approx(ran[key], rel=1e-4, abs=1e-6), key
    assert main(["metrics", str(run_dir)]) == 0, "the run directory, as inspect-scan takes it"
    assert json.loads(capsys.readouterr().out) == got
    assert ran["duration"] == round(ran["duration"], 6), "the last tick's t, as trajectory.csv writes it"
    assert "success" not in got, "the trajectory holds no leader progress to tell it by (README)"


WALL_ACROSS = """name: wall-across
leader: {waypoints: [[3, 0]]}
map: {bounds: [[-3, -3], [5, 3]], walls: [{from: [1.5, -2], to: [1.5, 2]}]}
obstacle_aware: false
duration: 14
"""  # the kinematic robots drive through the wall: footprint overlaps with it


def test_metrics_command_reads_the_map_from_the_runs_scenario(tmp_path, capsys):
    """min_clearance and wall collisions need the map: scenario.json beside the trajectory, or --scenario."""
    (tmp_path / "w.yaml").write_text(WALL_ACROSS)
    out = tmp_path / "run"
    assert main(["run", str(tmp_path / "w.yaml"), "--backend", "kinematic", "--out", str(out), "--quiet"]) == 0
    ran = json.loads((out / "metrics.json").read_text())
    assert ran["collisions"] >= 3 and ran["min_clearance"] < 0  # every follower crossed the wall
    capsys.readouterr()
    assert main(["metrics", str(out / "trajectory.csv")]) == 0
    got = json.loads(capsys.readouterr().out)
    for key in ("collisions", "min_clearance", "min_robot_distance", "j_overall"):
        assert got[key] == pytest.approx(ran[key], rel=1e-4, abs=1e-6), key
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "trajectory.csv").write_bytes((out / "trajectory.csv").read_bytes())
    assert main(["metrics", str(alone / "trajectory.csv")]) == 0
    bare = capsys.readouterr()
    assert json.loads(bare.out)["min_clearance"] is None and json.loads(bare.out)["collisions"] < ran["collisions"]
    assert "no scenario.json beside" in bare.err
    assert main(["metrics", str(alone / "trajectory.csv"), "--scenario", str(tmp_path / "w.yaml")]) == 0
    assert json.loads(capsys.readouterr().out)["collisions"] == ran["collisions"]
    five = tmp_path / "five.yaml"
    five.write_text(WALL_ACROSS + "formation: {shape: polygon, count: 5}\n")
    assert main(["metrics", str(alone / "trajectory.csv"), "--scenario", str(five)]) == 2
    assert "five.yaml: a formation of 5 followers, but" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("stop", "told", "stopped_by"),
    [
        (KeyboardInterrupt(), "csmc run: interrupted at t = 0.50 s", "Ctrl-C"),
        (
            WindowClosed("pybullet's window was closed"),
            "csmc run: pybullet's window was closed at t = 0.50 s",
            "pybullet's window was closed",
        ),
    ],
)
def test_ctrl_c_exits_130_naming_the_run_directory_that_holds_the_run_so_far(
    tmp_path, capsys, monkeypatch, stop, told, stopped_by
):
    """Ctrl-C, or the user closing pybullet's window (which the sim backend raises as WindowClosed), stops the run
    alike; the message says which."""
    from csmc.kinematic_backend import KinematicBackend

    step = KinematicBackend.step

    def interrupted_step(self, dt):
        if self.now() >= 0.5:
            raise stop
        step(self, dt)

    monkeypatch.setattr(KinematicBackend, "step", interrupted_step)
    out = tmp_path / "run"
    assert main(["run", "open-field", "--backend", "kinematic", "--out", str(out), "--quiet"]) == 130
    said = capsys.readouterr().err
    assert f"{told}; the robots were stopped; the run so far is in" in said and str(out) in said
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and m["stopped_by"] == stopped_by


def test_a_run_that_fails_before_writing_leaves_no_empty_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "open-field", "--backend", "bridge", "--out", str(out), "--quiet"]) == 2
    assert "needs a robots file" in capsys.readouterr().err and not out.exists()
    out.mkdir()  # a directory the user made is theirs: it stays
    assert main(["run", "open-field", "--backend", "bridge", "--out", str(out), "--quiet"]) == 2
    assert out.is_dir()


def test_scenarios_lists_builtins(capsys):
    assert main(["scenarios"]) == 0
    assert "open-field" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["run", "open-field", "--seed", "-2"], "expected a whole number from 0 to 2**63 - 1"),
        (["run", "open-field", "--seed", "1" + "0" * 400], "expected a whole number from 0 to 2**63 - 1, got '10000"),
        (["run", "open-field", "--duration", "abc"], "expected a positive number"),
        (["run", "open-field", "--duration", "nan"], "expected a positive number, got 'nan'"),
        (["run", "open-field", "--duration", "inf"], "expected a positive number, got 'inf'"),
        (["run", "open-field", "--duration", "0"], "expected a positive number, got '0'"),
        (["run", "open-field", "--seed", "1.5"], "expected a whole number from 0 to 2**63 - 1, got '1.5'"),
        (
            ["run", "open-field", "--seed", str(2**63)],
            "expected a whole number from 0 to 2**63 - 1, got '9223372036854775808'",
        ),
        (["inspect-scan", "r", "--show", "--time", "-0.5"], "expected a time >= 0 in s, got '-0.5'"),
        (["run", "open-field", "--controller", "pid"], "invalid choice: 'pid'"),
    ],
)
def test_bad_arguments_are_named(argv, expect, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and expect in capsys.readouterr().err


def test_bad_scenario_and_backend_exit_2(tmp_path, capsys):
    assert main(["run", "nowhere.yaml"]) == 2
    assert "no such file and no built-in scenario" in capsys.readouterr().err
    assert main(["run", "open-field", "--backend", "warp", "--duration", "1", "--out", str(tmp_path)]) == 2
    assert "unknown backend 'warp'" in capsys.readouterr().err
    bad = tmp_path / "t.csv"
    bad.write_text("t,robot,x\n0,0,1\n")
    assert main(["metrics", str(bad)]) == 2
    assert "missing y" in capsys.readouterr().err


def test_console_script_is_installed():
    out = subprocess.run([sys.executable, "-m", "csmc.cli", "scenarios"], capture_output=True, text=True, check=True)
    assert "open-field" in out.stdout


@pytest.mark.parametrize("unbuffered", [False, True])
def test_output_into_a_closed_pipe_ends_quietly(unbuffered):
    """`csmc scenarios | head -0`: the reader left, which is no bad input (exit 2) and no error to print; also with
    stdout block-buffered (no PYTHONUNBUFFERED), where the pipe breaks only when the output is flushed."""
    cmd = [sys.executable, "-m", "csmc.cli", "scenarios"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert err == b"", err.decode()
    assert proc.returncode == 1


def test_a_broken_pipe_that_is_not_stdouts_is_reported():
    """A backend's socket breaking mid-command is a failure to report, not the reader of our output leaving."""
    code = (
        "import sys; from csmc import cli\n"
        "def broken(args): raise BrokenPipeError(32, 'Broken pipe: the robot link')\n"
        "cli.HANDLERS['scenarios'] = broken; sys.exit(cli.main(['scenarios']))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "csmc scenarios: error: [Errno 32] Broken pipe: the robot link" in proc.stderr


def test_backend_options_reach_the_backend(tmp_path):
    from csmc.kinematic_backend import KinematicBackend
    from csmc.robot import register_backend

    seen = {}

    def factory(scenario, seed, **options):
        seen.update(options)
        return KinematicBackend(scenario, seed)

    register_backend("spy", factory)
    robots = tmp_path / "robots.yaml"
    robots.write_text("robots: []\n")
    argv = ["run", "open-field", "--backend", "spy", "--duration", "0.1", "--out", str(tmp_path / "out"), "--quiet"]
    assert main([*argv, "--robots", str(robots), "--gui"]) == 0
    assert seen == {"robots": robots, "gui": True}


def test_default_backend_is_pybullet_and_a_wrong_option_is_an_error(tmp_path, capsys):
    from csmc.cli import DEFAULT_BACKEND, _parser

    assert DEFAULT_BACKEND == "pybullet" and _parser().parse_args(["run", "x"]).backend == "pybullet"
    robots = tmp_path / "robots.yaml"
    robots.write_text("robots: []\n")
    kinematic = ["run", "open-field", "--backend", "kinematic", "--out", str(tmp_path / "kin")]
    assert main([*kinematic, "--robots", str(robots)]) == 2
    assert "--robots: not for --backend kinematic; expected --gui only with" in capsys.readouterr().err
    assert not (tmp_path / "kin").exists()
    assert main(["run", "open-field", "--backend", "kinematic", "--gui", "--out", str(tmp_path / "gui")]) == 2
    assert "--gui: not for --backend kinematic; expected --gui only" in capsys.readouterr().err
    assert not (tmp_path / "gui").exists()


def test_an_out_path_that_cannot_be_a_directory_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    import csmc.runner

    taken = tmp_path / "notadir"
    taken.write_text("a file")
    monkeypatch.setattr(csmc.runner, "create_backend", lambda *a, **k: pytest.fail("built a backend first"))
    assert main(["run", "open-field", "--backend", "kinematic", "--out", str(taken), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"run directory {taken}: File exists; expected a directory that can be created and written" in err


HEADER = "t,robot,x,y,theta,x_d,y_d,theta_d,scale\n"


@pytest.mark.parametrize(
    ("rows", "expect"),
    [
        ("0.0,1,1,0\n", "t.csv:2: expected 9 fields, as the header has; got 4"),
        ("0,0,1,0,0,0,0,0,1,7\n", "t.csv:2: expected 9 fields, as the header has; got 10"),
        ("0,0,1,0,0,0,0,0,1\nnan,1,1,0,0,0,0,0,1\n", "t.csv:3: expected a finite time t, got nan"),
        ("0,0,1,0,0,0,0,0,1\n0,x,1,0,0,0,0,0,1\n", "t.csv:3: expected numbers and an integer robot index"),
        (
            "0,0,1,0,0,0,0,0,1\n0.000000,0,2,0,0,0,0,0,1\n",
            "t.csv:3: expected one row per (t, robot); t=0.000000, robot 0 is on line 2 too",
        ),
        (
            "0,0,1,0,0,0,0,0,1\n0,1,2,0,0,0,0,0,1\n0.02,0,1,0,0,0,0,0,1\n",
            "1 (t, robot) row(s) missing, the first at t=0.02, robot 1",
        ),
    ],
)
def test_metrics_refuses_a_malformed_trajectory_naming_the_line(tmp_path, capsys, rows, expect):
    bad = tmp_path / "t.csv"
    bad.write_text(HEADER + rows)
    assert main(["metrics", str(bad)]) == 2
    assert expect in capsys.readouterr().err


@pytest.mark.parametrize(
    ("data", "expect"),
    [
        ((HEADER + "0,0," + "1" * 200_000 + ",0,0,0,0,0,1\n").encode(), "not a trajectory CSV (field larger than"),
        (HEADER.encode() + b"0,0,1,0,0,0,0,0,1\n\xff\xfe\n", "not a trajectory CSV ('utf-8' codec can't decode"),
        ((HEADER + "0,0,inf,0,0,0,0,0,1\n").encode(), "t.csv:2: expected finite numbers, or nan for a lost pose"),
        (
            b"t,robot,x,y,theta,x_d,y_d,theta_d\n0,0,1,0,0,0,0,0\n",
            "expected trajectory columns t, robot, x, y, theta, x_d, y_d, theta_d, scale; missing scale",
        ),
    ],
)
def test_metrics_refuses_a_file_that_is_not_a_trajectory_naming_it(tmp_path, capsys, data, expect):
    bad = tmp_path / "t.csv"
    bad.write_bytes(data)
    assert main(["metrics", str(bad)]) == 2
    said = capsys.readouterr().err
    assert str(bad) in said and expect in said


def test_metrics_of_a_lost_pose_are_null(tmp_path, capsys):
    lost = tmp_path / "t.csv"
    lost.write_text(HEADER + "0,0,1,0,0,1,0,0,1\n0,1,nan,nan,nan,0,1,0,1\n")
    assert main(["metrics", str(lost)]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["rmse_dist"] is None and m["collisions"] == 0


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        (
            "name: w\nleader: {start: [1, 2, 0], goal: [1, 2]}\n",
            "leader: expected a goal or waypoints away from the start",
        ),
        ("name: ../x\nleader: {goal: [1, 0]}\n", "name: expected a run directory name of letters, digits"),
    ],
)
def test_run_refuses_a_scenario_before_writing_anything(tmp_path, capsys, monkeypatch, text, expect):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "w.yaml").write_text(text)
    assert main(["run", "w.yaml", "--backend", "kinematic", "--duration", "0.1", "--quiet"]) == 2
    assert expect in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.yaml"]


def test_a_run_refused_after_its_directory_was_made_removes_the_empty_directories_it_made(tmp_path, capsys):
    """Also the parents `--out` made: they were not there before the run, and hold nothing."""
    blocked = tmp_path / "blocked.yaml"  # a follower's start, 0.6 m behind the leader at 120 degrees, in a cylinder
    blocked.write_text(
        "name: b\nleader: {start: [0, 0, 0], waypoints: [[6, 0]]}\nformation: {shape: triangle, radius: 0.6}\n"
        "map: {bounds: [[-2, -3], [10, 3]], cylinders: [{center: [-0.3, 0.52], radius: 0.1}]}\n"
    )
    (tmp_path / "keep").mkdir()
    out = tmp_path / "keep" / "a" / "b" / "run"
    assert main(["run", str(blocked), "--backend", "kinematic", "--out", str(out), "--quiet"]) == 2
    assert "follower1 starts at (-0.30, 0.52) with -0.250 m clearance" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocked.yaml", "keep"]
    assert not any((tmp_path / "keep").iterdir()), "keep/a and below were the run's; keep itself was there"
    roundabout = tmp_path / "nothere" / ".." / "keep" / "run"  # the OS makes nothere/, then keep/run in keep
    assert main(["run", str(blocked), "--backend", "kinematic", "--out", str(roundabout), "--quiet"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocked.yaml", "keep"], "nothere/ went, keep/ stayed"


def test_a_directory_named_like_a_built_in_does_not_hide_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "corridor").mkdir()  # as `--out corridor` leaves it
    (tmp_path / "other").mkdir()
    assert main(["run", "corridor", "--backend", "kinematic", "--duration", "0.1", "--out", "k", "--quiet"]) == 0
    assert main(["run", "other", "--backend", "kinematic", "--quiet"]) == 2
    assert "other: a directory; expected a scenario YAML file or a built-in's name" in capsys.readouterr().err


def test_a_run_that_fails_mid_way_says_where_the_ticks_before_it_are(tmp_path, capsys, monkeypatch):
    from csmc.kinematic_backend import KinematicBackend

    step = KinematicBackend.step

    def failing_step(self, dt):
        if self.now() >= 0.5 - 1e-9:
            raise RuntimeError("transport lost (injected)")
        step(self, dt)

    monkeypatch.setattr(KinematicBackend, "step", failing_step)
    out = tmp_path / "run"
    assert main(["run", "open-field", "--backend", "kinematic", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"error: transport lost (injected)\n  the 26 ticks before it (to t = 0.50 s) are in {out}" in err, err
    assert json.loads((out / "metrics.json").read_text())["stopped_by"] == "RuntimeError: transport lost (injected)"
    assert (out / "trajectory.csv").is_file()


def test_an_interrupt_while_the_controllers_are_imported_ends_as_ctrl_c(monkeypatch, capsys):
    """The parser imports the controllers, open3d among them (seconds): a Ctrl-C then is no traceback."""
    from csmc import cli

    def importing():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_parser", importing)
    assert main(["run", "corridor"]) == 130
    assert capsys.readouterr().err.strip() == "csmc: interrupted"


def test_the_default_run_directory_is_not_replaced_by_a_run_of_another_scenario_under_its_name(
    tmp_path, monkeypatch, capsys
):
    """Its name says the scenario's name, controller, backend and seed only: an ablation or a --duration would
    otherwise replace the run there without a word. A run of the same scenario replaces it, as documented."""
    monkeypatch.chdir(tmp_path)
    base = "name: abl\nleader: {start: [0, 0, 0], goal: [3, 0]}\n"
    (tmp_path / "on.yaml").write_text(base)
    (tmp_path / "off.yaml").write_text(base + "obstacle_aware: false\n")
    run = ["--backend", "kinematic", "--duration", "0.5", "--quiet"]
    out = tmp_path / "runs" / "abl-csmc-kinematic-s0"
    assert main(["run", "on.yaml", *run]) == 0
    kept = (out / "metrics.json").read_bytes()
    capsys.readouterr()
    assert main(["run", "off.yaml", *run]) == 2
    err = capsys.readouterr().err
    assert f"{out.relative_to(tmp_path)} holds a run of another scenario named abl (obstacle_aware differs)" in err
    assert "expected --out DIR for this run" in err
    assert main(["run", "on.yaml", *run[:-2], "0.7", "--quiet"]) == 2
    assert "(duration differs)" in capsys.readouterr().err
    assert (out / "metrics.json").read_bytes() == kept
    assert main(["run", "off.yaml", *run, "--out", "runs/abl-off"]) == 0
    assert main(["run", "on.yaml", *run]) == 0, "the same scenario again replaces its own run"


def test_metrics_of_a_path_with_no_trajectory_names_what_it_expected(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["metrics", str(tmp_path / "nothere")]) == 2
    assert f"{tmp_path / 'nothere'}: no such file or directory; expected a trajectory.csv" in capsys.readouterr().err
    assert main(["metrics", str(tmp_path / "empty")]) == 2
    assert f"{tmp_path / 'empty'} holds no trajectory.csv; expected" in capsys.readouterr().err


def test_a_refusal_by_the_backend_names_the_scenario_file_as_the_loader_does(tmp_path, capsys):
    """The backend sees only the Scenario: it names the file it was loaded from, not just its `name`."""
    slow = tmp_path / "slow.yaml"
    slow.write_text("name: r1\nrates: {physics: 100, control: 50, lidar: 10}\nleader: {goal: [3, 0]}\n")
    assert main(["run", str(slow), "--quiet", "--out", str(tmp_path / "out")]) == 2
    assert f"{slow}: rates.physics 100 Hz: expected at least 240 Hz under pybullet" in capsys.readouterr().err


KINEMATIC = ["run", "open-field", "--backend", "kinematic", "--duration", "0.2", "--quiet"]


def test_out_takes_a_new_or_empty_directory_or_replaces_an_earlier_run(tmp_path):
    (tmp_path / "empty").mkdir()
    for out in (tmp_path / "new" / "run", tmp_path / "empty"):
        assert main([*KINEMATIC, "--out", str(out)]) == 0
        assert {"trajectory.csv", "metrics.json", "scenario.json"} <= {p.name for p in out.iterdir()}
    earlier = tmp_path / "empty"
    (earlier / "notes.txt").write_text("mine")  # beside an earlier run's files: kept, as the run replaces only its own
    assert main([*KINEMATIC[:-2], "0.4", "--quiet", "--out", str(earlier)]) == 0
    assert json.loads((earlier / "metrics.json").read_text())["duration"] == pytest.approx(0.38)
    assert (earlier / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
    ("files", "expect"),
    [
        ({"trajectory.csv": "my own\n"}, "holds trajectory.csv, and no scenario.json of an earlier run"),
        (
            {f"f{k}.txt": "x" for k in range(7)},
            "holds f0.txt, f1.txt, f2.txt, f3.txt, f4.txt and 2 more, and no scenario.json",
        ),
        ({"scenario.json": "{}", "metrics.json": "mine"}, "its scenario.json is not one `csmc run` wrote (no name,"),
        ({"scenario.json": "not json"}, "its scenario.json is not one `csmc run` wrote (Expecting value"),
    ],
)
def test_out_refuses_a_directory_of_other_files_leaving_them_untouched(tmp_path, capsys, monkeypatch, files, expect):
    import csmc.runner

    monkeypatch.setattr(csmc.runner, "create_backend", lambda *a, **k: pytest.fail("built a backend first"))
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert main([*KINEMATIC, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"csmc run: error: run directory {tmp_path}: {expect}" in err, err
    assert (
        "expected a new or empty directory, or an earlier run's, whose files are replaced; nothing was written" in err
    )
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == files


@pytest.mark.parametrize("failing", ["scenario.json", "trajectory.csv", "metrics.json"])
def test_out_replaces_a_run_a_failure_left_part_written_or_a_later_release_would_refuse(
    tmp_path, capsys, monkeypatch, failing
):
    """scenario.json goes first, so a directory a failed write left holds it or nothing of the run (a full disk at
    scenario.json, written after trajectory.csv, left a trajectory.csv alone, then refused as not a run's); and an
    earlier run's record is judged by its shape, not by today's checks."""
    import csmc.runner

    out = tmp_path / "run"
    real = csmc.runner.replaced

    def full_disk(path):
        if path.name == failing:
            raise OSError(28, "No space left on device")
        return real(path)

    monkeypatch.setattr(csmc.runner, "replaced", full_disk)
    assert main([*KINEMATIC, "--out", str(out)]) == 2
    assert "No space left on device" in capsys.readouterr().err
    left = {p.name for p in out.iterdir()} if out.exists() else set()
    assert "metrics.json" not in left and (not left or "scenario.json" in left), left
    monkeypatch.setattr(csmc.runner, "replaced", real)
    assert main([*KINEMATIC, "--out", str(out)]) == 0
    record = json.loads((out / "scenario.json").read_text())
    record["gains"] = {"flocking": {"a": 5, "b": 1}}  # refused since 2026-12-22
    (out / "scenario.json").write_text(json.dumps(record))
    assert main([*KINEMATIC, "--out", str(out)]) == 0 and (out / "metrics.json").is_file()


def test_out_refuses_an_empty_name_which_would_be_the_current_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main([*KINEMATIC, "--out", ""])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: csmc run ") and "argument --out: expected a directory name, got ''" in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["run", "open-field", "--durration", "5"], "unrecognized arguments: --durration 5; did you mean --duration?"),
        (
            ["run", "open-field", "--sed", "3", "--quiett"],
            "unrecognized arguments: --sed 3 --quiett; did you mean --seed (for --sed), --quiet (for --quiett)?",
        ),
        (
            ["run", "open-field", "--outt=runs/corridor-ablation"],
            "unrecognized arguments: --outt=runs/corridor-ablation; did you mean --out?",
        ),
        (["run", "open-field", "--xyzzy"], "unrecognized arguments: --xyzzy\n"),
        (
            ["metrics", "t.csv", "--robot-radios=0.2"],
            "unrecognized arguments: --robot-radios=0.2; did you mean --robot-radius?",
        ),
    ],
)
def test_an_unknown_argument_is_reported_by_its_subcommand_with_the_nearest_option(argv, expect, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.startswith(f"usage: csmc {argv[0]} ")
    assert f"csmc {argv[0]}: error: {expect}" in err, err


def test_an_error_before_the_first_tick_is_the_only_output_without_quiet(tmp_path, capsys):
    assert main(["run", "open-field", "--backend", "warp", "--out", str(tmp_path / "w")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("csmc run: error: unknown backend 'warp'")


def test_the_bounds_the_usage_names_are_taken():
    """--seed 0 and 2**63 - 1 and --time 0 are inside "from 0 to 2**63 - 1" and ">= 0", so parse as given."""
    for seed in (0, 2**63 - 1):
        assert _parser().parse_args(["run", "open-field", "--seed", str(seed)]).seed == seed
    assert _parser().parse_args(["inspect-scan", "r", "--show", "--time", "0"]).time == 0.0


@given(st.integers(-50, 50), st.integers(0, 50), st.integers(-120, 120), st.booleans())
def test_a_bounded_int_takes_exactly_the_values_in_its_range(low, width, value, above):
    """argtypes.bounded, shared with fwbridge: [low, high], or (low, high] when `above`; the rest named as expected."""
    parse = bounded(int, low, low + width, "a test range", above=above)
    inside = (low < value if above else low <= value) and value <= low + width
    try:
        assert parse(str(value)) == value and inside
    except argparse.ArgumentTypeError as refused:
        assert not inside and str(refused) == f"expected a test range, got '{value}'"


def test_metrics_counts_collisions_with_the_robot_radius_given(tmp_path, capsys):
    """--robot-radius overrides the footprint: two robots 0.5 m apart overlap at 0.3 m and not at the default 0.15."""
    traj = tmp_path / "t.csv"
    traj.write_text(
        HEADER + "0,0,0,0,0,0,0,0,1\n0,1,0.5,0,0,0.5,0,0,1\n0.02,0,0,0,0,0,0,0,1\n0.02,1,0.5,0,0,0.5,0,0,1\n"
    )
    counts = []
    for extra in ([], ["--robot-radius", "0.3"]):
        assert main(["metrics", str(traj), *extra]) == 0
        counts.append(json.loads(capsys.readouterr().out)["collisions"])
    assert counts == [0, 1]


def test_metrics_refuses_a_scenario_given_that_does_not_exist(tmp_path, capsys):
    """--scenario FILE is the map asked for: a missing one is bad input, not a run measured without a map."""
    traj = tmp_path / "t.csv"
    traj.write_text(HEADER + "0,0,0,0,0,0,0,0,1\n")
    assert main(["metrics", str(traj), "--scenario", str(tmp_path / "nope.yaml")]) == 2
    err = capsys.readouterr().err
    assert "nope.yaml" in err and "no map" not in err


def test_inspect_scan_with_show_alone_is_asked_for_enough(tmp_path, capsys):
    """--show is one of the outputs inspect-scan needs: alone it goes on to the run (here a missing one, named)."""
    assert main(["inspect-scan", str(tmp_path / "nowhere"), "--show"]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "expected at least one of" not in err
