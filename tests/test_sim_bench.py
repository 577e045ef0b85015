"""The simulation benchmark's baseline: bare stepSimulation that repeats the pipeline's physics exactly."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import bench_sim  # noqa: E402


def test_the_bare_replay_makes_the_pipelines_motion_bit_for_bit() -> None:
    sc = bench_sim.corridor(3).model_copy(update={"duration": 3.0})
    _, _, log, timers = bench_sim.full_pipeline(sc)
    _, _, replayed = bench_sim.bare_physics(sc, log.commands)
    logged = log.poses
    assert len(log.commands) == len(logged) == 150
    assert replayed == logged
    assert logged[-1][0][0] - logged[0][0][0] > 0.3  # the formation moved: the replay is not trivially equal
    assert timers["stepSimulation"] > 0 and timers["rayTestBatch"] > 0
