"""Core figures: microseconds per control tick (3, 10, 100 followers) and the kinematic backend's RTF."""

from __future__ import annotations

import time

from csmc.comm import Comm
from csmc.controllers import CommandLimits, make_controllers
from csmc.formation import Formation
from csmc.graph import build_topology
from csmc.kinematic_backend import KinematicBackend
from csmc.scenario import parse_scenario
from csmc.types import LeaderState, Pose2D, RobotState, Twist2D

DT = 0.02


def _scenario(n: int):
    shape = "triangle" if n == 3 else "polygon"
    return parse_scenario(
        {
            "name": f"bench-{n}",
            "formation": {"shape": shape, "count": n, "radius": 0.6 if n <= 10 else 3.0},
            "topology": "complete" if n <= 10 else "ring",
            "leader": {"start": [0, 0, 0], "waypoints": [[50, 0]]},
            "start": {"position_noise": 0.05},
        }
    )


def tick_time(n: int, controller: str = "csmc", ticks: int = 2000) -> float:
    """Seconds for the controllers' part of one tick of all followers, the best of three runs' means (see run())."""
    sc = _scenario(n)
    formation: Formation = sc.build_formation()
    topo = build_topology(sc.topology, n)
    ctrls = make_controllers(controller, topo, CommandLimits(), DT)
    comm = Comm(topo)
    states = [RobotState(f"r{i}", 0.0, p, Twist2D(0.1, 0.0, 0.0)) for i, p in enumerate(sc.follower_starts())]
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for k in range(ticks):
            t = k * DT
            lead = LeaderState(t, Pose2D(0.3 * t, 0.0, 0.0), Twist2D(0.3, 0.0, 0.0))
            desired = formation.desired(lead, t)
            msgs = [c.observe(s, lead, d) for c, s, d in zip(ctrls, states, desired, strict=True)]
            inbox = comm.exchange(msgs)
            for i, c in enumerate(ctrls):
                c.command(inbox[i])
        best = min(best, (time.perf_counter() - start) / ticks)
    return best


def kinematic_rtf(n: int = 3, seconds: float = 200.0) -> float:
    """Simulated seconds per wall second: command, step and read of every robot at 50 Hz."""
    backend = KinematicBackend(_scenario(n), seed=0)
    cmd = Twist2D(0.2, 0.05, 0.1)
    steps = int(seconds / DT)
    start = time.perf_counter()
    for _ in range(steps):
        for r in backend.robots:
            r.command(cmd)
        backend.step(DT)
        for r in backend.robots:
            r.read()
    return seconds / (time.perf_counter() - start)


def run() -> dict[str, dict]:
    out = {}
    for n, target in ((3, "<= 100"), (10, ""), (100, "<= 5000")):
        us = tick_time(n, ticks=2000 if n < 100 else 200) * 1e6
        note = (
            f"{'ring' if n == 100 else 'complete'} topology; the controllers' part of a tick (desired poses, observe, "
            "comm, command), without leader, perception, backend step and logging; best of 3 runs' means"
        )
        out[f"csmc_tick_{n}_followers"] = {"value": us, "unit": "us", "target": target, "note": note}
    for name in ("smc", "flocking"):
        out[f"{name}_tick_3_followers"] = {"value": tick_time(3, name) * 1e6, "unit": "us", "target": ""}
    out["kinematic_rtf_3_robots"] = {"value": kinematic_rtf(3), "unit": "x real time", "target": ">= 1000"}
    return out
