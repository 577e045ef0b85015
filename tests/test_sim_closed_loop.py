"""CSMC closes the loop through the physics: open-field tracks as well as on the kinematic model (within 2x)."""

from __future__ import annotations

import json

import bench_sim
import numpy as np
import pybullet as p
import pytest

from csmc.cli import main
from csmc.runner import run
from csmc.scenario import load_scenario
from sim.backend import PyBulletBackend
from sim.collisions import ContactCounter


@pytest.fixture(scope="module")
def open_field():
    return load_scenario("open-field")


def test_csmc_on_open_field_tracks_within_2x_of_the_kinematic_backend(open_field):
    """The issue's check on the shipped scenario as it runs, to its goal, not a cut of it."""
    pb = run(open_field, "pybullet")
    kin = run(open_field, "kinematic")
    assert pb.backend == "pybullet"
    assert pb.metrics.success and kin.metrics.success
    assert pb.log.t[-1] < open_field.duration and kin.log.t[-1] < open_field.duration  # ended at the goal
    assert pb.metrics.j_overall <= 2.0 * kin.metrics.j_overall, (pb.metrics.j_overall, kin.metrics.j_overall)
    assert pb.metrics.collisions == 0
    assert pb.metrics.min_robot_distance > 0.5


def test_controllers_can_run_on_wheel_odometry(open_field):
    odo = open_field.model_copy(update={"duration": 10.0, "state_source": "odometry"})
    truth = open_field.model_copy(update={"duration": 10.0})
    a, b = run(odo, "pybullet"), run(truth, "pybullet")
    apart = np.abs(np.array(a.log.poses) - np.array(b.log.poses))[..., :2].max()
    assert apart > 1e-3, apart  # the controllers saw a different pose, and the robots moved differently
    assert a.metrics.j_overall < 3 * b.metrics.j_overall + 0.05  # and odometry is good enough to hold formation


@pytest.mark.parametrize("name", ["corridor", "sparse-dense"])
def test_csmc_run_writes_the_run_files_headless_under_pybullet(tmp_path, name, capsys):
    out = tmp_path / name
    code = main(
        ["run", name, "--controller", "csmc", "--backend", "pybullet", "--duration", "4", "--quiet", "--out", str(out)]
    )
    assert code == 0, capsys.readouterr().err
    assert {"trajectory.csv", "metrics.json", "scenario.json"} <= {f.name for f in out.iterdir()}
    m = json.loads((out / "metrics.json").read_text())
    assert m["backend"] == "pybullet" and isinstance(m["collisions"], int)
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 200  # header, 3 robots x 4 s x 50 Hz


@pytest.mark.parametrize("n", [5, 10])
def test_benchmark_corridor_variants_start_clear_and_run(n):
    sc = bench_sim.corridor(n).model_copy(update={"duration": 1.0})
    result = run(sc, "pybullet")
    assert len(result.log.poses[0]) == n
    assert result.metrics.collisions == 0


def test_every_contact_onset_counts_even_between_control_steps(monkeypatch, tmp_path):
    """SMC without the obstacle-aware layer hits the corridor's walls: the backend watches contacts at every
    physics step while a robot is within reach of something, and so counts what a counter at every physics
    step counts, never fewer than one sampling once per control step."""
    sc = load_scenario("corridor").model_copy(update={"controller": "smc", "obstacle_aware": False, "duration": 22.0})
    world = PyBulletBackend(sc, seed=sc.seed)
    bodies = [r.body for r in world.robots], [o.body for o in world.obstacles], world.plane
    every_step, every_tick = ContactCounter(world._cid, *bodies), ContactCounter(world._cid, *bodies)
    real = p.stepSimulation

    def step(*a, **kw):
        real(*a, **kw)
        every_step.update()

    monkeypatch.setattr(p, "stepSimulation", step)
    result = run(sc, world, tmp_path, on_tick=lambda *_: every_tick.update())
    written = json.loads((tmp_path / "metrics.json").read_text())["collisions"]
    assert written == result.metrics.collisions == every_step.count
    assert every_step.count >= every_tick.count > 0
