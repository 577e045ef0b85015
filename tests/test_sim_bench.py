"""The simulation benchmark's baseline: bare stepSimulation that repeats the pipeline's physics exactly."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import bench_sim  # noqa: E402


def test_the_bare_replay_makes_the_pipelines_motion_bit_for_bit() -> None:
    sc = bench_sim.corridor(3).model_copy(update={"duration": 3.0})
    full, log, timers = bench_sim.full_pipeline(sc)
    bare, replayed = bench_sim.bare_physics(sc, log.commands)
    logged = log.poses
    assert len(log.commands) == len(logged) == 150
    assert replayed == logged
    assert logged[-1][0][0] - logged[0][0][0] > 0.3  # the formation moved: the replay is not trivially equal
    assert timers["stepSimulation"] > 0 and timers["rayTestBatch"] > 0
    # one row per control tick (and the pipeline's final step and close), every one timed
    assert full.shape == (151, 2) and bare.shape == (150, 2)
    assert (full[:, 0] > 0).all() and (bare[:, 0] > 0).all()
    # the per-tick rows add up to the whole: the pybullet calls inside them are part of the sum
    assert full[:, 0].sum() > timers["stepSimulation"] + timers["rayTestBatch"]
