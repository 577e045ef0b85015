"""The runner: formation switching, comm impairments and odometry feedback in closed loop."""

import csv
import gc
import json

import numpy as np
import pytest

from csmc.formation import make_shape
from csmc.runner import LOOP_GC_THRESHOLD, _controller_state, read_trajectory, run
from csmc.scenario import load_scenario
from csmc.types import Pose2D, RobotState, Twist2D
from tests.conftest import make_scenario


def _final_error(result, ticks=25):
    a = result.log.arrays()
    return np.linalg.norm(a["poses"][-ticks:, :, :2] - a["targets"][-ticks:, :, :2], axis=-1).max()


def test_switch_reaches_the_target_shape():
    scenario = make_scenario(
        duration=20,
        formation={
            "shape": "triangle",
            "radius": 0.6,
            "switch": {"to": {"shape": "line", "radius": 0.6}, "at": 6, "duration": 6},
        },
    )
    result = run(scenario, "kinematic")
    a = result.log.arrays()
    t = a["t"]
    rel = a["poses"][-1, :, :2] - a["poses"][-1].mean(axis=0)[:2]
    line = make_shape("line", 3, 0.6).offsets
    th = a["targets"][-1, 0, 2]
    c, s = np.cos(th), np.sin(th)
    world_line = line @ np.array([[c, s], [-s, c]])
    np.testing.assert_allclose(np.sort(rel[:, 1]), np.sort(world_line[:, 1]), atol=0.03)
    during = (t > 6) & (t < 12)
    assert _final_error(result) < 0.03
    assert np.linalg.norm(a["poses"][during, :, :2] - a["targets"][during, :, :2], axis=-1).max() < 0.1


@pytest.mark.parametrize("controller", ["csmc", "flocking"])
def test_converges_with_delay_and_drops(controller):
    scenario = make_scenario(controller=controller, comm={"delay_ticks": 3, "drop_prob": 0.3}, duration=25)
    result = run(scenario, "kinematic")
    assert _final_error(result) < 0.05 and result.faults == 0


def test_odometry_feedback_drifts_from_truth():
    base = dict(robot={"odometry_noise": 0.01}, duration=20)
    truth = run(make_scenario(**base), "kinematic")
    odo = run(make_scenario(**base, state_source="odometry"), "kinematic")
    assert _final_error(truth) < 0.03
    assert _final_error(odo) > _final_error(truth)  # the controller tracked its own drifting estimate


def test_controllers_on_odometry_get_the_encoders_pose_and_twist_not_the_truth():
    odometry, twist = Pose2D(1.1, 2, 0.2), Twist2D(0.4, 0.1, 0.2)
    s = RobotState("f", 1.0, Pose2D(1, 2, 0.1), Twist2D(0.5, 0, 0), None, odometry, odometry_twist=twist)
    seen = _controller_state(s, "odometry")
    assert (seen.pose, seen.twist) == (s.odometry, s.odometry_twist)
    assert seen.odometry is None and seen.odometry_twist is None  # no ground truth left in what they see
    assert _controller_state(s, "truth") is s


def test_success_ends_the_run_early_and_writes_files(tmp_path):
    scenario = make_scenario(leader={"start": [0, 0, 0], "waypoints": [[2, 0]], "max_speed": 0.3}, duration=60)
    result = run(scenario, "kinematic", tmp_path)
    assert result.metrics.success
    assert result.log.t[-1] < 30
    written = read_trajectory(tmp_path / "trajectory.csv")
    np.testing.assert_allclose(written["t"], result.log.t, atol=1e-6)
    np.testing.assert_allclose(written["poses"], result.log.arrays()["poses"], atol=1e-6)
    assert load_scenario(tmp_path / "scenario.json") == scenario  # the validated scenario, loaded back as it ran
    import json

    with (tmp_path / "trajectory.csv").open() as f:
        assert {row["robot_fault"] for row in csv.DictReader(f)} == {"0"}, "a simulated robot never faults"
    assert json.loads((tmp_path / "metrics.json").read_text())["robot_faults"] == []


def test_fault_episodes_are_each_onset_of_a_robot_fault_and_each_change_of_its_words():
    from csmc.runner import RunLog

    stale, estop = "link stale: no STATUS from node 2 for 104 ms", "firmware fault ESTOP"
    log = RunLog(
        t=[k * 0.02 for k in range(55, 61)],  # 57 * 0.02 is 1.1400000000000001: the episodes say 1.14, as the CSV
        robot_faults=[[None, None], [None, None], [None, stale], [stale, None], [stale, stale], [stale, estop]],
    )
    assert log.fault_episodes() == [
        {"robot": 1, "t": 1.14, "fault": stale},
        {"robot": 0, "t": 1.16, "fault": stale},
        {"robot": 1, "t": 1.18, "fault": stale},  # cleared at 1.16 (clear_fault), then lost again
        {"robot": 1, "t": 1.2, "fault": estop},
    ]
    assert RunLog().fault_episodes() == []


def test_the_robot_fault_warnings_print_the_words_as_they_are(tmp_path, capsys):
    """A fault's words can hold brackets (a port, a python-can error); printed through rich they were markup."""
    from csmc.cli import _summary

    result = run(make_scenario(duration=0.1), "kinematic", tmp_path)
    result.robot_faults = [{"robot": 0, "t": 0.04, "fault": "link error [/dev/ttyACM0] [bold]gone"}]
    _summary(result)
    assert capsys.readouterr().err == "warning: robot 0 faulted at t = 0.04 s: link error [/dev/ttyACM0] [bold]gone\n"


def test_no_success_when_time_runs_out():
    scenario = make_scenario(duration=5)
    assert not run(scenario, "kinematic").metrics.success


def test_a_run_collects_garbage_less_often_and_restores_the_collector():
    saved = gc.get_threshold()
    during = []
    try:
        gc.set_threshold(700, 10, 10)
        run(make_scenario(duration=0.2), "kinematic", on_tick=lambda t, d: during.append(gc.get_threshold()))
        assert during and all(th == (LOOP_GC_THRESHOLD, 10, 10) for th in during)
        assert gc.get_threshold() == (700, 10, 10)
        with pytest.raises(ZeroDivisionError):
            run(make_scenario(duration=0.2), "kinematic", on_tick=lambda t, d: 1 / 0)
        assert gc.get_threshold() == (700, 10, 10)
    finally:
        gc.set_threshold(*saved)


@pytest.mark.parametrize("stage", ["make_controllers", "VirtualLeader", "ScanRecorder"])
def test_a_failure_after_the_backend_connects_still_stops_the_robots_and_closes_it(monkeypatch, stage):
    from csmc import runner
    from csmc.kinematic_backend import KinematicBackend

    scenario = make_scenario(duration=0.2)
    world = KinematicBackend(scenario)
    stopped, closed = [], []
    for r in world.robots:
        monkeypatch.setattr(r, "stop", lambda r=r: stopped.append(r.name))
    monkeypatch.setattr(world, "close", lambda: closed.append(True))

    def fail(*_a, **_k):
        raise RuntimeError(f"{stage} failed")

    monkeypatch.setattr(runner, stage, fail)
    with pytest.raises(RuntimeError, match=f"{stage} failed"):
        run(scenario, world)
    assert closed == [True] and sorted(stopped) == sorted(r.name for r in world.robots)


def test_a_robot_that_loses_its_pose_mid_run_faults_alone_and_the_run_writes_strict_json(tmp_path, monkeypatch):
    """From t = 1 s one robot reads a NaN pose (a lost localisation): the others go on, fusion and all,
    nothing non-finite is ever commanded, and metrics.json gives null where a metric cannot be had."""
    import dataclasses
    import json
    import math

    from csmc.kinematic_backend import KinematicBackend
    from csmc.scenario import load_scenario

    scenario = load_scenario("corridor").model_copy(update={"duration": 3.0})
    world = KinematicBackend(scenario, seed=scenario.seed)
    lost = world.robots[1]
    real_read = lost.read
    nan = Pose2D(math.nan, math.nan, math.nan)

    def read():
        s = real_read()
        return s if s.stamp < 1.0 else dataclasses.replace(s, pose=nan)

    monkeypatch.setattr(lost, "read", read)
    sent = []
    for r in world.robots:
        real = r.command
        monkeypatch.setattr(r, "command", lambda u, real=real, name=r.name: sent.append((name, u)) or real(u))
    result = run(scenario, world, tmp_path)
    assert result.log.t[-1] == pytest.approx(2.98)  # the whole run, not an exception at t = 1 s
    assert all(u.is_finite() for _, u in sent) and len(sent) == 3 * 150
    faults = np.array(result.log.faults)
    assert faults[:, 1].sum() > 0 and faults[:, [0, 2]].sum() == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert metrics["rmse_dist"] is None and metrics["collisions"] == 0
    back = read_trajectory(tmp_path / "trajectory.csv")  # what `csmc metrics` reads: the run's own file
    lost_rows = np.isnan(back["poses"]).any(axis=2)
    assert lost_rows[:, 1].any() and not lost_rows[:, [0, 2]].any() and not lost_rows[back["t"] < 1.0].any()
    np.testing.assert_allclose(back["poses"][:50], result.log.arrays()["poses"][:50], atol=1e-6)


def test_the_leader_start_yaw_is_written_wrapped(tmp_path):
    scenario = make_scenario(leader={"start": [0, 0, 270], "waypoints": [[0, -5]]}, duration=0.02)
    run(scenario, "kinematic", tmp_path)
    with (tmp_path / "trajectory.csv").open() as f:
        assert {r["theta_d"] for r in csv.DictReader(f)} == {"-1.570796"}


def test_a_failure_mid_run_keeps_the_ticks_before_it_and_is_raised_again(tmp_path):
    """Nothing is lost: the robots stop, the whole ticks are written as an interrupted run's, and the
    error itself (a bug, a link) goes on to the caller, its note saying where the ticks are."""
    import json

    from csmc.kinematic_backend import KinematicBackend

    scenario = make_scenario(duration=10)

    def failing_world() -> KinematicBackend:
        world = KinematicBackend(scenario)
        step = world.step

        def failing_step(dt):
            if world.now() >= 1.0 - 1e-9:
                raise RuntimeError("transport lost (injected)")
            step(dt)

        world.step = failing_step
        return world

    world = failing_world()
    with pytest.raises(RuntimeError, match=r"transport lost \(injected\)") as failed:
        run(scenario, world, tmp_path / "run")
    assert failed.value.__notes__ == [
        f"the 51 ticks before it (to t = 1.00 s) are in {tmp_path / 'run'}, as interrupted"
    ]
    assert all(r.cmd == Twist2D() for r in world.robots)  # stopped
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["interrupted"] is True and m["success"] is False and m["duration"] == pytest.approx(1.0)
    assert read_trajectory(tmp_path / "run" / "trajectory.csv")["poses"].shape == (51, 3, 3)
    with pytest.raises(RuntimeError, match="injected") as unsaved:  # no run directory: nothing to keep it in
        run(scenario, failing_world())
    assert not getattr(unsaved.value, "__notes__", None)


def test_a_failure_mid_tick_keeps_no_scan_of_that_tick_and_a_failing_close_is_noted(tmp_path, monkeypatch):
    """The scans end with the trajectory's last whole tick; stopping or closing that fails as well is a note
    on the first error, which is still the one raised, and the ticks are still written."""
    from csmc.comm import Comm
    from csmc.kinematic_backend import KinematicBackend

    exchange, calls = Comm.exchange, []

    def failing_exchange(self, msgs):
        calls.append(1)
        if len(calls) == 51:  # tick 50, t = 1.0 s: a LiDAR tick, its scan already recorded
            raise ValueError("a controller's message (injected)")
        return exchange(self, msgs)

    monkeypatch.setattr(Comm, "exchange", failing_exchange)
    monkeypatch.setattr(KinematicBackend, "close", lambda self: (_ for _ in ()).throw(OSError("close (injected)")))
    scenario = load_scenario("corridor", duration=5)
    with pytest.raises(ValueError, match=r"a controller's message \(injected\)") as failed:
        run(scenario, "kinematic", tmp_path / "run")
    assert (
        failed.value.__notes__[0]
        == "stopping the robots or closing the backend failed too: OSError('close (injected)')"
    )
    assert failed.value.__notes__[1].startswith("the 50 ticks before it (to t = 0.98 s) are in")
    trajectory = read_trajectory(tmp_path / "run" / "trajectory.csv")
    with np.load(tmp_path / "run" / "scans.npz") as z:
        stamps = z["stamp"]
    assert trajectory["t"][-1] == pytest.approx(0.98) and stamps.max() <= trajectory["t"][-1] + 1e-9


def test_ctrl_c_stops_the_robots_and_keeps_the_run_so_far(tmp_path):
    """A KeyboardInterrupt mid-run: robots stopped, every whole tick written, an earlier run's files gone."""
    import json

    from csmc.kinematic_backend import KinematicBackend
    from csmc.runner import RunInterrupted

    for name in ("metrics.json", "trajectory.csv", "scans.npz"):
        (tmp_path / name).write_text("an earlier run's file")
    scenario = make_scenario(duration=10)
    world = KinematicBackend(scenario)

    def tick(t, _):
        if t >= 1.0:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as stop:
        run(scenario, world, tmp_path, on_tick=tick)
    assert stop.value.t == pytest.approx(1.0) and stop.value.out_dir == tmp_path
    assert all(r.cmd == Twist2D() for r in world.robots)  # stopped
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["interrupted"] is True and m["success"] is False and m["duration"] == pytest.approx(1.0)
    data = read_trajectory(tmp_path / "trajectory.csv")
    assert data["poses"].shape == (51, 3, 3)  # t = 0 to 1.0 s at 50 Hz, every tick whole
    assert not (tmp_path / "scans.npz").exists()  # open field: no scans this run, and the old file is gone
    assert not list(tmp_path.glob("*.part"))


def test_a_second_ctrl_c_while_the_robots_stop_cuts_neither_the_stopping_nor_the_writing_short(tmp_path):
    """Pressed twice, Ctrl-C raised again in the first robot's stop: the others drove on, and nothing was written."""
    import json
    import os
    import signal

    from csmc.kinematic_backend import KinematicBackend
    from csmc.runner import RunInterrupted

    scenario = make_scenario(duration=10)
    world = KinematicBackend(scenario)
    stopped = []
    for robot in world.robots:

        def stop(real=robot.stop, name=robot.name) -> None:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between two bytecodes, soon after the kill
                pass
            real()
            stopped.append(name)

        robot.stop = stop

    def tick(t, _):
        if t >= 1.0:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as caught:
        run(scenario, world, tmp_path, on_tick=tick)
    assert caught.value.t == pytest.approx(1.0)
    assert set(stopped) == {r.name for r in world.robots} and all(r.cmd == Twist2D() for r in world.robots)
    assert json.loads((tmp_path / "metrics.json").read_text())["interrupted"] is True
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.parametrize("stage", ["read", "leader", "mid-tick"])
def test_ctrl_c_before_a_whole_tick_is_a_plain_interrupt_and_mid_tick_keeps_the_whole_ticks(tmp_path, stage):
    """Before any tick is logged there is no run to keep; mid-tick, the half-logged tick is dropped."""
    import json

    import csmc.runner as runner_mod
    from csmc.kinematic_backend import KinematicBackend, KinematicRobot
    from csmc.leader import VirtualLeader
    from csmc.runner import RunInterrupted

    scenario = make_scenario(duration=2)
    world = KinematicBackend(scenario)

    class Breaking(list):
        """The scale series: the 11th append (tick 10, after its t, poses and targets) is interrupted."""

        def append(self, v):
            if len(self) == 10:
                raise KeyboardInterrupt
            super().append(v)

    def stop(*_a, **_k):
        raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as patch:
        if stage == "read":
            patch.setattr(KinematicRobot, "read", stop)
        elif stage == "leader":
            patch.setattr(VirtualLeader, "update", stop)
        if stage == "mid-tick":
            patch.setattr(runner_mod, "RunLog", _log_with(Breaking))
            with pytest.raises(RunInterrupted) as caught:
                run(scenario, world, tmp_path)
            assert caught.value.t == pytest.approx(9 * 0.02)
            m = json.loads((tmp_path / "metrics.json").read_text())
            assert m["interrupted"] and m["duration"] == pytest.approx(9 * 0.02)
            assert read_trajectory(tmp_path / "trajectory.csv")["poses"].shape[0] == 10
        else:
            with pytest.raises(KeyboardInterrupt) as caught:
                run(scenario, world, tmp_path)
            assert not isinstance(caught.value, RunInterrupted) and not (tmp_path / "metrics.json").exists()
    assert all(r.cmd == Twist2D() for r in world.robots)


def _log_with(scale_series):
    """A RunLog factory whose scale series is `scale_series()`."""
    from csmc.runner import RunLog

    def make():
        log = RunLog()
        log.scale = scale_series()
        return log

    return make


@pytest.mark.parametrize("backend", ["kinematic", "pybullet"])
def test_a_leader_faster_than_the_wheels_can_go_is_refused_before_the_first_tick(backend):
    """robot.max_speed 3 m/s passes the schema's own check, but 20 rad/s wheels of 4 cm reach 0.8 m/s."""
    from csmc.robot_description import load_geometry
    from csmc.scenario import parse_scenario

    data = {"name": "fast", "leader": {"waypoints": [[20, 0]], "max_speed": 3.0}, "robot": {"max_speed": 3.0}}
    top = 20.0 * load_geometry().wheel_radius
    with pytest.raises(ValueError, match=rf"fast: leader.max_speed 3 m/s: expected at most {top:.3f} m/s, the most"):
        run(parse_scenario(data), backend)
    data["leader"]["max_speed"] = round(top - 0.001, 3)
    assert run(parse_scenario({**data, "duration": 0.1}), backend).metrics.collisions == 0


@pytest.mark.parametrize("stop", [KeyboardInterrupt, RuntimeError])
def test_a_run_cut_short_still_warns_of_the_robot_faults_before_it(tmp_path, capsys, monkeypatch, stop):
    """Ctrl-C comes most often just when a robot has stopped; the warning must not need the run to finish."""
    from dataclasses import replace

    from csmc.cli import main
    from csmc.kinematic_backend import KinematicBackend, KinematicRobot

    real_read, real_step, steps = KinematicRobot.read, KinematicBackend.step, []

    def read(self):
        s = real_read(self)
        return replace(s, fault="link stale: no STATUS from node 1 for 101 ms") if self.name == "follower0" else s

    def step(self, dt):
        steps.append(dt)
        if len(steps) == 10:
            raise stop("cut short")
        real_step(self, dt)

    monkeypatch.setattr(KinematicRobot, "read", read)
    monkeypatch.setattr(KinematicBackend, "step", step)
    code = main(["run", "open-field", "--backend", "kinematic", "--quiet", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == (130 if stop is KeyboardInterrupt else 2), err
    assert "warning: robot 0 faulted at t = 0.00 s: link stale: no STATUS from node 1 for 101 ms" in err, err
    assert "robot 1 faulted" not in err and "robot 2 faulted" not in err


def test_sigterm_stops_a_run_as_ctrl_c_does_and_exits_143(tmp_path, capsys, monkeypatch):
    """kill, timeout(1) and systemd send SIGTERM; it used to end the process with nothing written or stopped."""
    import json
    import os
    import signal

    from csmc.cli import main
    from csmc.kinematic_backend import KinematicBackend

    real_step, steps = KinematicBackend.step, []
    real_close = KinematicBackend.close

    def step(self, dt):
        steps.append(dt)
        if len(steps) == 25:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler raises in this thread, at the next bytecode
        real_step(self, dt)

    def close(self):
        os.kill(os.getpid(), signal.SIGHUP)  # systemd sends SIGHUP after SIGTERM: the stopping must go on
        real_close(self)

    monkeypatch.setattr(KinematicBackend, "close", close)

    monkeypatch.setattr(KinematicBackend, "step", step)
    code = main(["run", "open-field", "--backend", "kinematic", "--quiet", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert code == 143, err
    assert "csmc run: SIGTERM at t = 0.48 s; the robots were stopped" in err, err
    assert m["interrupted"] and m["stopped_by"] == "SIGTERM" and m["duration"] == pytest.approx(0.48)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL, "the handler before is back"


def test_duration_is_a_cap_not_the_length_of_a_run():
    """docs/core.md: open-field ends settled at its goal, and --duration 20000 ends at the same tick."""
    shipped = load_scenario("open-field")
    a = run(shipped, "kinematic")
    b = run(shipped.model_copy(update={"duration": 20000.0}), "kinematic")
    assert a.metrics.success and b.metrics.success and a.log.t[-1] < shipped.duration
    assert b.log.t == a.log.t and b.metrics.j_overall == a.metrics.j_overall


@pytest.mark.parametrize(("duration", "ticks"), [(0.05, 3), (0.06, 3), (0.07, 4)])
def test_a_run_has_every_control_tick_that_starts_within_its_duration(duration, ticks):
    """At 50 Hz the ticks start at 0, 0.02, 0.04 s: 0.05 s holds three of them, where a floor would keep two."""
    log = run(make_scenario(duration=duration), "kinematic").log
    np.testing.assert_allclose(log.t, [0.02 * k for k in range(ticks)], atol=1e-12)


def test_the_log_holds_the_robots_true_state_when_the_controllers_run_on_odometry():
    """Metrics are of the actual poses (DESIGN.md): odometry feedback changes what the controllers see, not the log."""
    from csmc.kinematic_backend import KinematicBackend

    scenario = make_scenario(robot={"odometry_noise": 0.05}, state_source="odometry", duration=1)
    world = KinematicBackend(scenario)
    read = []

    def recording(original):
        def read_and_keep():
            read.append(original())
            return read[-1]

        return read_and_keep

    for robot in world.robots:
        robot.read = recording(robot.read)
    log = run(scenario, world).log
    states = np.array([[s.pose.as_tuple(), s.twist.as_tuple(), s.odometry.as_tuple()] for s in read])
    states = states.reshape(len(log.t), len(world.robots), 3, 3)
    np.testing.assert_array_equal(log.arrays()["poses"], states[:, :, 0])
    np.testing.assert_array_equal(log.arrays()["twists"], states[:, :, 1])
    assert np.abs(states[-1, :, 0] - states[-1, :, 2]).max() > 1e-3  # odometry had drifted from the truth


def test_reaching_the_goal_is_no_success_while_the_followers_are_off_their_slots():
    """The run succeeds once the leader is at its goal and every follower within 2 x goal_tolerance of its slot."""
    from csmc.kinematic_backend import KinematicBackend

    class Frozen(KinematicBackend):
        """Robots that never move: the leader reaches its goal alone."""

        def step(self, dt):
            self._t += dt

    scenario = make_scenario(leader={"start": [0, 0, 0], "waypoints": [[1, 0]], "max_speed": 0.3}, duration=10)
    moving = run(scenario, "kinematic")
    assert moving.metrics.success and moving.log.t[-1] < 9
    frozen = run(scenario, Frozen(scenario))
    assert not frozen.metrics.success and frozen.log.t[-1] == pytest.approx(10 - 0.02)


def test_a_failure_just_after_a_lidar_tick_keeps_that_ticks_scans(tmp_path, monkeypatch):
    """The last whole tick (t = 1.0 s, a LiDAR tick at 10 Hz) is in the trajectory, so its scans are kept too."""
    from csmc.comm import Comm

    exchange, calls = Comm.exchange, []

    def failing_exchange(self, msgs):
        calls.append(1)
        if len(calls) == 52:  # tick 51, t = 1.02 s
            raise ValueError("a controller's message (injected)")
        return exchange(self, msgs)

    monkeypatch.setattr(Comm, "exchange", failing_exchange)
    with pytest.raises(ValueError, match="injected"):
        run(load_scenario("corridor", duration=5), "kinematic", tmp_path)
    with np.load(tmp_path / "scans.npz") as z:
        stamps = z["stamp"]
    assert read_trajectory(tmp_path / "trajectory.csv")["t"][-1] == pytest.approx(1.0)
    assert stamps.max() == pytest.approx(1.0) and len(stamps) == 11


def test_trajectory_times_keep_every_tick_apart_at_a_fast_control_rate(tmp_path):
    """At 250 Hz ticks are 4 ms apart: trajectory.csv must write t finely enough to read each back as its own."""
    scenario = make_scenario(rates={"physics": 500, "control": 250, "lidar": 10}, duration=0.02)
    result = run(scenario, "kinematic", tmp_path)
    assert len(result.log.t) == 5
    np.testing.assert_allclose(read_trajectory(tmp_path / "trajectory.csv")["t"], result.log.t, atol=1e-6)


def test_a_run_file_is_replaced_whole_or_not_at_all_and_no_part_file_stays(tmp_path):
    """csmc.atomic: a write that fails leaves the earlier file as it was, and neither outcome leaves a part file."""
    from csmc.atomic import replaced

    path = tmp_path / "metrics.json"
    path.write_text("earlier")
    with pytest.raises(OSError, match="disk full"), replaced(path) as part:
        part.write_text("torn")
        raise OSError("disk full")
    assert path.read_text() == "earlier" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with replaced(path) as part:
        part.write_text("whole")
        assert path.read_text() == "earlier", "the file is replaced only once the write is done"
    assert path.read_text() == "whole" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


KILLED_RUN = """
import json, os, signal, sys
from csmc.kinematic_backend import KinematicBackend
from csmc.runner import run
from csmc.scenario import parse_scenario

scenario = parse_scenario(json.loads(open(sys.argv[1]).read()))
world = KinematicBackend(scenario, seed=scenario.seed)
step = world.step


def killed_step(dt):
    if world.now() >= float(sys.argv[3]) - 1e-9:
        os.kill(os.getpid(), signal.SIGKILL)  # no handler, no finally: as the OOM killer or a crash ends a run
    step(dt)


world.step = killed_step
run(scenario, world, sys.argv[2])
"""


def test_a_run_killed_outright_leaves_its_rows_so_far_and_no_earlier_runs_files(tmp_path, capsys):
    """SIGKILL cannot be caught: the run files are never written. The journal holds every whole tick up to the
    kill, row for row as the finished run's trajectory.csv has them, beside this run's scenario.json; the earlier
    finished run in the same directory is gone, not left to pass for this one; `csmc metrics` reads the journal."""
    import subprocess
    import sys

    from csmc.cli import main
    from csmc.runner import JOURNAL

    scenario = make_scenario(duration=4)
    out = tmp_path / "run"
    run(scenario, "kinematic", out)
    assert not (out / JOURNAL).exists()  # a finished run removes it
    finished = (out / "trajectory.csv").read_text().splitlines()
    spec = tmp_path / "scenario.json"
    spec.write_text(scenario.model_dump_json(by_alias=True))
    child = subprocess.run([sys.executable, "-c", KILLED_RUN, str(spec), str(out), "1.0"], capture_output=True)
    assert child.returncode == -9, child.stderr.decode()
    assert sorted(p.name for p in out.iterdir()) == ["scenario.json", JOURNAL]
    journal = (out / JOURNAL).read_text().splitlines()
    assert journal == finished[: 1 + 51 * 3]  # the header and ticks 0-50 (t = 0 .. 1.00 s), 3 robots each
    assert main(["metrics", str(out)]) == 0
    captured = capsys.readouterr()
    assert f"reading {JOURNAL}" in captured.err
    assert json.loads(captured.out)["rmse_dist"] > 0


def test_run_files_that_cannot_be_written_leave_the_journal_and_its_scenario_and_the_error_says_where(
    tmp_path, monkeypatch
):
    """A full disk as trajectory.csv is written at the end: the journal still holds every tick, beside the run's
    scenario.json (so `csmc metrics` has the map, and `csmc run --out` knows the directory), and the note names it."""
    import csmc.runner as runner

    real = runner.replaced

    def full(path):
        if path.name == "trajectory.csv":
            raise OSError(28, "No space left on device")
        return real(path)

    monkeypatch.setattr(runner, "replaced", full)
    scenario = make_scenario(duration=1)
    with pytest.raises(OSError, match="No space") as failed:
        run(scenario, "kinematic", tmp_path)
    assert failed.value.__notes__ == [
        f"the run files could not be written; the rows are in {tmp_path / runner.JOURNAL}"
    ]
    assert {p.name for p in tmp_path.iterdir()} == {"scenario.json", runner.JOURNAL}
    assert load_scenario(tmp_path / "scenario.json") == scenario
    assert read_trajectory(tmp_path / runner.JOURNAL)["poses"].shape == (50, 3, 3)


def test_a_disk_that_fails_the_journal_ends_the_journal_not_the_run(tmp_path):
    """The journal is a safety net: writes to it failing (here it is /dev/full) leave the run to finish and write its
    run files whole, and no journal behind."""
    from csmc.runner import JOURNAL

    (tmp_path / JOURNAL).symlink_to("/dev/full")
    result = run(make_scenario(duration=1), "kinematic", tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"scenario.json", "trajectory.csv", "metrics.json"}
    assert read_trajectory(tmp_path / "trajectory.csv")["poses"].shape == (len(result.log.t), 3, 3) == (50, 3, 3)


def test_an_error_computing_the_metrics_is_not_called_a_write_error(monkeypatch):
    """Only a failure writing the run files gets the note that they could not be written."""
    import csmc.runner as runner

    def broken(*_a, **_kw):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(runner, "_metrics", broken)
    with pytest.raises(ZeroDivisionError) as failed:
        run(make_scenario(duration=1), "kinematic")
    assert not getattr(failed.value, "__notes__", None)
