"""The obstacle-aware layer in closed loop: scaling, APF and planning pass corridors without collisions."""

from pathlib import Path

import numpy as np
import pytest

from csmc.planning import PlanningError
from csmc.robot import available_backends
from csmc.runner import run
from csmc.scenario import load_scenario, parse_scenario
from csmc.worldmap import StartBlockedError

TURN = Path(__file__).parent / "scenarios" / "corridor-turn.yaml"
SCENARIOS = ["corridor", "sparse-dense", str(TURN)]
BACKENDS = [b for b in ("kinematic", "pybullet") if b in available_backends()]


@pytest.fixture(
    scope="module", params=[(s, b) for b in BACKENDS for s in SCENARIOS], ids=lambda p: f"{Path(p[0]).stem}-{p[1]}"
)
def result(request):
    scenario, backend = request.param
    return run(load_scenario(scenario), backend), scenario, backend


def test_passes_without_collisions_and_reaches_the_goal(result):
    r, _, _ = result
    assert r.metrics.collisions == 0, r.metrics
    assert r.metrics.success, r.metrics
    assert r.metrics.min_clearance > 0


def test_formation_shrinks_in_the_corridor_and_recovers(result):
    r, scenario, _ = result
    if scenario != "corridor":
        pytest.skip("the corridor's geometry is the one with known numbers")
    a = r.log.arrays()
    leader_x = a["targets"][:, :, 0].mean(axis=1)
    scale = a["scale"]
    inside = (leader_x > 6) & (leader_x < 12)  # well inside the 1.4 m corridor (x from 4 to 14)
    assert scale[inside].max() <= 0.7
    assert scale[-1] == pytest.approx(1.0)
    dt = np.diff(a["t"])
    assert np.all(np.abs(np.diff(scale)) <= 0.3 * dt + 1e-9)  # never faster than the rate limit


def test_unreachable_goal_is_refused_before_the_run(tmp_path):
    walls = [
        {"from": [4, 2], "to": [6, 2]},
        {"from": [4, -2], "to": [6, -2]},
        {"from": [4, -2], "to": [4, 2]},
        {"from": [6, -2], "to": [6, 2]},
    ]
    sc = parse_scenario(
        {
            "name": "boxed",
            "map": {"bounds": [[-2, -4], [8, 4]], "walls": walls},
            "leader": {"start": [0, 0, 0], "goal": [5, 0]},
        }
    )
    with pytest.raises(PlanningError, match="goal"):
        run(sc, "kinematic", tmp_path)
    assert not (tmp_path / "trajectory.csv").exists()


def test_blocked_start_is_refused_naming_robot_and_obstacle(tmp_path):
    sc = parse_scenario(
        {
            "name": "blocked",
            "map": {"bounds": [[-2, -4], [8, 4]], "cylinders": [{"center": [0.6, 0.0], "radius": 0.1}]},
            "leader": {"start": [0, 0, 0], "waypoints": [[5, 0]]},
        }
    )
    with pytest.raises(StartBlockedError, match=r"follower 0 starts at \(0.60, 0.00\).*map.cylinders\[0\]"):
        run(sc, "kinematic", tmp_path)
