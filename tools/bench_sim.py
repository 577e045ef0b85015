"""PyBullet backend benchmark: real-time factor of the full pipeline on the corridor, and its cost over bare physics.

`python tools/bench.py sim` runs `run()`; `python tools/bench_sim.py --sweep` measures drive fidelity
and physics cost against the solver iteration count (the table in docs/sim.md), and `--cold` what
physics steps do to the cost of the Python calls between them.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pybullet as p

from csmc.runner import LOOP_GC_THRESHOLD, RunLog
from csmc.runner import run as run_pipeline
from csmc.scenario import Scenario, load_scenario, parse_scenario
from csmc.types import Pose2D, Twist2D
from sim.backend import SOLVER_ITERATIONS, PyBulletBackend

DURATION = 20.0  # s of simulated time per measurement: the formation reaches the corridor's mouth
TARGETS = {3: ">= 10", 10: ">= 2"}
RATIO_TARGET = "<= 1.25"
REPEATS = 5  # runs of each size; each tick counts at its fastest (measure())
TIMED = ("stepSimulation", "rayTestBatch", "getContactPoints")  # pybullet calls timed inside the pipeline
COLUMNS = ("wall", "cpu", *TIMED)  # of full_pipeline's per-tick times


def corridor(n: int) -> Scenario:
    """The corridor with n followers: the triangle for 3, a polygon otherwise (radius 1 m for 10: no overlaps)."""
    base = load_scenario("corridor")
    if n == 3:
        formation = base.formation
    else:
        formation = base.formation.model_copy(update={"shape": "polygon", "count": n, "radius": 0.6 if n < 8 else 1.0})
    data = base.model_dump(by_alias=True)
    data.update(formation=formation.model_dump(exclude_none=True), duration=DURATION, name=f"corridor-{n}")
    return parse_scenario(data, f"corridor with {n} robots")


class Timers:
    """Wall time spent inside chosen pybullet calls, by wrapping them for the duration of a run."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.total: dict[str, float] = defaultdict(float)
        self._saved: dict[str, Callable] = {}

    def __enter__(self) -> Timers:
        for name in self.names:
            real = getattr(p, name)
            self._saved[name] = real

            def timed(*a, _real=real, _name=name, **kw):
                t = time.perf_counter()
                try:
                    return _real(*a, **kw)
                finally:
                    self.total[_name] += time.perf_counter() - t

            setattr(p, name, timed)
        return self

    def __exit__(self, *exc) -> None:
        for name, real in self._saved.items():
            setattr(p, name, real)


def full_pipeline(sc: Scenario) -> tuple[np.ndarray, RunLog]:
    """Times of csmc.runner.run (LiDAR, control, logging, metrics) on an already built world, per
    control tick: a (ticks + 1, len(COLUMNS)) array of seconds, wall, CPU and inside each TIMED call.

    Row k runs from the end of tick k - 1's control to the end of tick k's (the physics steps and
    LiDAR scans between them, then the reads and control), row 0 from the call; the last row is
    the final step, the metrics and the close. Also returns the run's log: the commands the
    followers were sent, tick by tick, for the replay.
    """
    world = PyBulletBackend(sc, seed=sc.seed)
    marks: list[tuple[float, ...]] = []
    with Timers(TIMED) as timers:

        def mark(*_: float) -> None:
            marks.append((time.perf_counter(), time.process_time(), *(timers.total[k] for k in TIMED)))

        mark()
        result = run_pipeline(sc, world, on_tick=mark)
        mark()
    return np.diff(np.array(marks), axis=0), result.log


def bare_physics(sc: Scenario, commands: list) -> tuple[np.ndarray, list]:
    """Wall and CPU time of stepSimulation alone on the same world, replaying the pipeline's commands:
    a (ticks, 2) array of seconds, one row per control tick.

    Each control tick sets the followers' hub motors to the command the pipeline sent then and
    runs the backend's number of physics steps for that tick; only the steps are timed. The
    robots so make the same motion as in the pipeline, bit for bit (the poses at each tick are
    returned, and tests/test_sim_bench.py compares them with the pipeline's log): the same
    contacts and broadphase work, which straight-ahead driving would not have.
    """
    world = PyBulletBackend(sc, seed=sc.seed)
    try:
        cid, dt = world._cid, 1.0 / sc.rates.control
        times = np.zeros((len(commands), 2))
        done = 0
        poses = []
        for k, tick in enumerate(commands):
            poses.append([r.truth()[0].as_tuple() for r in world.robots])
            for r, u in zip(world.robots, tick, strict=True):
                r.command(Twist2D(*u))
            n = world.control_deadline(dt) - done
            done += n
            t, c = time.perf_counter(), time.process_time()
            for _ in range(n):
                p.stepSimulation(physicsClientId=cid)
            times[k] = time.perf_counter() - t, time.process_time() - c
        return times, poses
    finally:
        world.close()


def scan_cost(n: int, repeat: int = 40) -> dict[str, float]:
    """ms per LiDAR tick of n robots at the corridor's start, under the process's and the runner's GC thresholds."""
    world = PyBulletBackend(corridor(n), seed=0)
    saved = gc.get_threshold()
    out = {}
    try:
        for name, first in (("default_gc", saved[0]), ("run_gc", LOOP_GC_THRESHOLD)):
            gc.set_threshold(first, *saved[1:])
            best = math.inf
            for _ in range(5):
                t = time.perf_counter()
                for _ in range(repeat):
                    world._scan()
                best = min(best, (time.perf_counter() - t) / repeat)
            out[name] = 1e3 * best
    finally:
        gc.set_threshold(*saved)
        world.close()
    return out


def measure(n: int, repeats: int = REPEATS) -> dict[str, float]:
    """Times of `repeats` deterministic runs, each tick at its fastest: the machine is shared.

    Every run does the same work tick by tick (same seed, same motion), so the fastest of the
    repeats at each control tick is that tick undisturbed by other work on the machine, and the
    sum over the ticks is the run's undisturbed time; the same for the replay. This holds up
    where this VM's host takes a second or more at a time, which a best whole run does not
    (that is given beside it). Wall time gives the real-time factor; CPU time (this process,
    all its threads) is reported beside it.
    """
    sc = corridor(n)
    full_runs, bare_runs = [], []
    for _ in range(repeats):
        full, log = full_pipeline(sc)
        bare, _ = bare_physics(sc, log.commands)
        full_runs.append(full)
        bare_runs.append(bare)
    sim_time = len(log.commands) / sc.rates.control
    full = dict(zip(COLUMNS, np.min(full_runs, axis=0).sum(axis=0), strict=True))  # each tick at its fastest
    bare_wall, bare_cpu = np.min(bare_runs, axis=0).sum(axis=0)
    best_full = min(r[:, 0].sum() for r in full_runs)
    best_bare = min(r[:, 0].sum() for r in bare_runs)
    return {
        "sim_time": sim_time,
        "rtf": sim_time / full["wall"],
        "rtf_cpu": sim_time / full["cpu"],
        "ratio": full["wall"] / bare_wall,
        "ratio_cpu": full["cpu"] / bare_cpu,
        "bare_rtf": sim_time / bare_wall,
        "best_run_rtf": sim_time / best_full,
        "best_run_ratio": best_full / best_bare,
        "physics_share": full["stepSimulation"] / full["wall"],
        "lidar_share": full["rayTestBatch"] / full["wall"],
        "contacts_share": full["getContactPoints"] / full["wall"],
        "physics_over_replay": full["stepSimulation"] / bare_wall,
    }


@contextmanager
def one_core() -> Iterator[None]:
    """The process pinned to one core (the issue's condition) for a measurement, then released."""
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, cores)


def run() -> dict[str, dict]:
    """All figures on one core."""
    with one_core():
        return _figures()


def _figures() -> dict[str, dict]:
    figures: dict[str, dict] = {}
    for n in (3, 5, 10):
        m = measure(n)
        rest = 1.0 - m["physics_share"] - m["lidar_share"] - m["contacts_share"]
        note = (
            f"{m['sim_time']:.0f} s of corridor, solver iterations {SOLVER_ITERATIONS}; wall time: physics "
            f"{100 * m['physics_share']:.0f} %, LiDAR rays {100 * m['lidar_share']:.0f} %, contact queries "
            f"{100 * m['contacts_share']:.0f} %, everything else (the scans from the rays, the contacts loop, "
            f"odometry, state reads, control, leader, fusion, logging) {100 * rest:.0f} %; "
            f"each tick at its fastest of {REPEATS} runs"
        )
        figures[f"rtf_{n}_robots"] = {
            "value": m["rtf"],
            "unit": "x real time",
            "target": TARGETS.get(n, ""),
            "note": note,
        }
        figures[f"rtf_{n}_robots_cpu"] = {
            "value": m["rtf_cpu"],
            "unit": "x CPU time",
            "target": "",
            "note": "simulated time over this process's CPU time (all threads)",
        }
        figures[f"pipeline_over_bare_{n}_robots"] = {
            "value": m["ratio"],
            "unit": "wall time ratio",
            "target": RATIO_TARGET,
            "note": f"bare stepSimulation replaying the pipeline's commands runs at {m['bare_rtf']:.1f}x real time; "
            f"the pipeline's own stepSimulation calls took {m['physics_over_replay']:.3f}x the replay's time; "
            f"best whole run over best whole replay {m['best_run_ratio']:.3f}",
        }
        figures[f"rtf_{n}_robots_best_run"] = {
            "value": m["best_run_rtf"],
            "unit": "x real time",
            "target": "",
            "note": f"the fastest whole run of {REPEATS}, which the host's slow spells can reach into",
        }
        scan = scan_cost(n)
        figures[f"lidar_tick_{n}_robots_ms"] = {
            "value": scan["run_gc"],
            "unit": "ms",
            "target": "",
            "note": f"one LiDAR tick ({n} x {corridor(n).robot.lidar_beams} beams in one rayTestBatch, and the scans "
            f"made from it); {scan['default_gc']:.2f} ms with "
            "CPython's default collector threshold, which the runner raises for a run",
        }
        figures[f"pipeline_over_bare_{n}_robots_cpu"] = {
            "value": m["ratio_cpu"],
            "unit": "CPU time ratio",
            "target": RATIO_TARGET,
            "note": "the same ratio in CPU time",
        }
    return figures


MANOEUVRES = {
    "forward": (0.5, 0.0, 0.0),
    "strafe": (0.0, 0.5, 0.0),
    "diagonal": (0.5 / math.sqrt(2), 0.5 / math.sqrt(2), 0.0),
    "rotate": (0.0, 0.0, 2.0),
    "combined": (0.3, 0.2, 0.8),
}


def _fidelity(iterations: int) -> float:
    """Worst twist error (|achieved - commanded| / |commanded|, omega as rim speed) over the manoeuvres."""
    sc = parse_scenario(
        {
            "name": "flat",
            "leader": {"waypoints": [[1, 0]]},
            "formation": {"shape": "custom", "followers": [{"radius": 0, "angle_deg": 0}]},
            "obstacle_aware": False,  # one robot on its own: no formation to scale
        }
    )
    worst = 0.0
    for cmd in MANOEUVRES.values():
        b = PyBulletBackend(sc, starts=[Pose2D(0, 0, 0.3)], solver_iterations=iterations)
        try:
            r = b.robots[0]
            r.command(Twist2D(*cmd))
            tw = []
            for k in range(150):
                b.step(0.02)
                if k >= 50:
                    tw.append(r.read().twist.as_tuple())
            w = np.array([1.0, 1.0, b.geometry.k])
            c = np.asarray(cmd)
            worst = max(worst, float(np.linalg.norm((np.mean(tw, axis=0) - c) * w) / np.linalg.norm(c * w)))
        finally:
            b.close()
    return worst


def sweep(iterations: tuple[int, ...] = (2, 3, 4, 5, 6, 8, 10, 15, 20)) -> list[dict]:
    """Fidelity and 3-robot physics cost for each solver iteration count."""
    rows = []
    sc = corridor(3)
    for it in iterations:
        world = PyBulletBackend(sc, solver_iterations=it)
        try:
            for r in world.robots:
                r.command(Twist2D(0.3, 0.1, 0.2))
            best = math.inf
            for _ in range(6):  # CPU time, best of 6: the least disturbed by other work on the machine
                t = time.process_time()
                for _ in range(240):
                    p.stepSimulation(physicsClientId=world._cid)
                best = min(best, (time.process_time() - t) / 240)
        finally:
            world.close()
        rows.append({"iterations": it, "worst_twist_error": _fidelity(it), "ms_per_step_3_robots": 1e3 * best})
    return rows


COLD_AFTER = (0, 1, 5)  # physics steps before each timed call; 5 is a 50 Hz control tick at 240 Hz


def cold(repeat: int = 200) -> dict[str, list[float]]:
    """Median us of pipeline calls right after 0, 1 and 5 physics steps (3 robots driving in the corridor):
    the steps evict the Python side's code and data from the core's caches, which calls timed back to back hide."""
    world = PyBulletBackend(corridor(3), seed=0)
    try:
        for r in world.robots:
            r.command(Twist2D(0.3, 0.0, 0.0))
        points = np.array([r.truth()[0].as_tuple() for r in world.robots])
        calls = {
            "map distance, 3 points": lambda: world.world.distance(points[:, :2]),
            "scan clearance": lambda: world._clearance(points),
            "a LiDAR tick": world._scan,
        }
        out = {}
        for name, call in calls.items():
            out[name] = []
            for steps in COLD_AFTER:
                times = []
                for _ in range(repeat):
                    for _ in range(steps):
                        p.stepSimulation(physicsClientId=world._cid)
                    t = time.perf_counter()
                    call()
                    times.append(time.perf_counter() - t)
                out[name].append(1e6 * float(np.median(times)))
        return out
    finally:
        world.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", action="store_true", help="solver iteration sweep instead of the benchmark")
    ap.add_argument("--cold", action="store_true", help="pipeline calls right after physics steps, instead")
    args = ap.parse_args(argv)
    if args.cold:
        with one_core():
            found = cold()
        for name, us in found.items():
            after = ", ".join(f"{t:.0f} us after {n}" for t, n in zip(us, COLD_AFTER, strict=True))
            print(f"{name}: {after} physics steps")
        return 0
    if args.sweep:
        with one_core():  # its physics cost is per core, as the benchmark's
            rows = sweep()
        for row in rows:
            print(
                f"{row['iterations']:3d} iterations: worst twist error {100 * row['worst_twist_error']:.2f} %, "
                f"physics {row['ms_per_step_3_robots']:.3f} ms/step for 3 robots"
            )
        return 0
    print(json.dumps(run(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
