"""The control loop of DESIGN.md over any Backend, and the run files it writes."""

from __future__ import annotations

import csv
import gc
import json
import math
import os
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from csmc import metrics as metrics_mod
from csmc.atomic import replaced
from csmc.comm import Comm
from csmc.controllers import CommandLimits, FollowerController, make_controllers
from csmc.kinematics import MecanumGeometry
from csmc.leader import VirtualLeader, leader_path
from csmc.perception import RepulsionCache, RepulsionConfig, push
from csmc.robot import Backend, create_backend
from csmc.scanlog import FILE as SCANS_FILE
from csmc.scanlog import ScanFrame, ScanRecorder
from csmc.scenario import Scenario
from csmc.termination import interrupts_held
from csmc.types import Pose2D, RobotState
from csmc.worldmap import WorldMap

COLUMNS = (
    "t", "robot", "x", "y", "theta", "x_d", "y_d", "theta_d", "scale",
    "vx_cmd", "vy_cmd", "omega_cmd", "vx", "vy", "omega", "fault", "robot_fault",
)  # fmt: skip


ARRAY_SERIES = ("t", "poses", "targets", "scale", "commands", "twists", "faults")
LOG_SERIES = (*ARRAY_SERIES, "robot_faults")
RUN_FILES = ("metrics.json", "trajectory.csv", "scenario.json", SCANS_FILE)  # metrics.json goes last
# trajectory.csv's rows as the run goes, removed once the run files are written: what a run killed outright leaves
JOURNAL = "trajectory.partial.csv"
JOURNAL_BUFFER = 1 << 20  # bytes: a tick's rows reach the file in one write, however many robots


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a run (or another interrupt, `reason` saying which, such as a closed pybullet window):
    the robots were stopped and the ticks run so far written to `out_dir`; `robot_faults` as metrics.json's."""

    def __init__(
        self, t: float, out_dir: Path | None, reason: str = "", robot_faults: list[dict[str, Any]] | None = None
    ) -> None:
        super().__init__(t, out_dir, reason)
        self.t, self.out_dir, self.reason, self.robot_faults = t, out_dir, reason, robot_faults or []


@dataclass
class RunLog:
    """A run, one row per control tick: poses and targets (T, N, 3), commands, twists, and the faults of the
    controllers (0/1) and of the robots (RobotState.fault)."""

    t: list[float] = field(default_factory=list)
    poses: list[list[tuple[float, float, float]]] = field(default_factory=list)
    targets: list[list[tuple[float, float, float]]] = field(default_factory=list)
    scale: list[float] = field(default_factory=list)
    commands: list[list[tuple[float, float, float]]] = field(default_factory=list)
    twists: list[list[tuple[float, float, float]]] = field(default_factory=list)
    faults: list[list[int]] = field(default_factory=list)
    robot_faults: list[list[str | None]] = field(default_factory=list)  # RobotState.fault, None when healthy
    names: list[str] = field(default_factory=list)  # Robot.name by index, as trajectory.csv's robot column numbers

    def trim(self) -> None:
        """Cut every series to the ticks logged whole (an interrupt can fall between two appends)."""
        n = min(len(getattr(self, k)) for k in LOG_SERIES)
        for k in LOG_SERIES:
            del getattr(self, k)[n:]

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k), dtype=float) for k in ARRAY_SERIES}

    def fault_episodes(self) -> list[dict[str, Any]]:
        """Each time a robot reported a fault it had not the tick before: robot index, time and the fault's words."""
        before: list[str | None] = [None] * (len(self.robot_faults[0]) if self.robot_faults else 0)
        episodes = []
        for t, now in zip(self.t, self.robot_faults, strict=True):
            episodes += [
                {"robot": i, "t": round(t, 6), "fault": f}  # t as trajectory.csv writes it
                for i, (f, b) in enumerate(zip(now, before, strict=True))
                if f is not None and f != b
            ]
            before = now
        return episodes


@dataclass
class RunResult:
    scenario: Scenario
    controller: str
    backend: str
    seed: int
    metrics: metrics_mod.Metrics
    log: RunLog
    out_dir: Path | None
    faults: int
    controllers: list[FollowerController]
    robot_faults: list[dict[str, Any]]  # metrics.json's: each onset of a robot's fault


# Young objects allowed between cyclic-GC passes during a run (CPython's default is 700). A
# 10-robot LiDAR tick returns ~11k hit tuples, and with the default the passes in the middle of
# that call walk them all: 15 % of the tick (lidar_tick_10_robots_ms in `tools/bench.py sim`).
# The loop makes almost no reference cycles, so fewer passes keep the memory the same.
LOOP_GC_THRESHOLD = 100_000


@contextmanager
def _fewer_gc_passes() -> Iterator[None]:
    """Raise the collector's first threshold for a run, and restore it afterwards."""
    saved = gc.get_threshold()
    gc.set_threshold(max(saved[0], LOOP_GC_THRESHOLD), *saved[1:])
    try:
        yield
    finally:
        gc.set_threshold(*saved)


def _controller_state(state: RobotState, source: str) -> RobotState:
    """What the controllers see: the state, or under `state_source: odometry` the encoders' pose and twist
    (the state's twist where a backend keeps no odometry twist)."""
    if source == "odometry" and state.odometry is not None:
        twist = state.odometry_twist if state.odometry_twist is not None else state.twist
        return replace(state, pose=state.odometry, twist=twist, odometry=None, odometry_twist=None)
    return state


@_fewer_gc_passes()
def run(
    scenario: Scenario,
    backend: str | Backend = "kinematic",
    out_dir: str | Path | None = None,
    on_tick: Callable[[float, float], None] | None = None,
    backend_options: dict[str, Any] | None = None,
) -> RunResult:
    """Run one scenario to its goal or its duration; write the run files when out_dir is given."""
    with ExitStack() as ending:  # holds interrupts from the loop's end until the run is written
        return _run(ending, scenario, backend, out_dir, on_tick, backend_options)


def _run(
    ending: ExitStack,
    scenario: Scenario,
    backend: str | Backend,
    out_dir: str | Path | None,
    on_tick: Callable[[float, float], None] | None,
    backend_options: dict[str, Any] | None,
) -> RunResult:
    """run(); once the loop ends, `ending` holds interrupts (a second Ctrl-C must not cut short the stopping of
    the robots, nor the writing of the run so far)."""
    seed = scenario.seed
    formation = scenario.build_formation()
    topology = scenario.build_topology(formation.n)
    dt = 1.0 / scenario.rates.control
    path = leader_path(scenario)
    comm = Comm(topology, scenario.comm.delay_ticks, scenario.comm.drop_prob, seed=seed)
    out = _run_directory(out_dir)
    log = RunLog()
    ticks = int(math.ceil(scenario.duration * scenario.rates.control - 1e-9))
    success = False
    world = (
        backend
        if not isinstance(backend, str)
        else create_backend(backend, scenario, seed=seed, **(backend_options or {}))
    )
    backend_name = backend if isinstance(backend, str) else type(backend).__name__
    robots = list(world.robots)
    log.names = [r.name for r in robots]
    controllers: list[FollowerController] | None = None
    interrupted: float | None = None  # the last whole tick's time, after a Ctrl-C or a failure
    reason = ""  # what interrupted, if not Ctrl-C
    interrupt: KeyboardInterrupt | None = None  # the interrupt itself, the cause of RunInterrupted
    failed: Exception | None = None  # what failed mid-run, raised again once the ticks before it are written
    journal = Journal(out, scenario) if out is not None else None
    try:  # from here on the backend holds a simulator or the hardware links: close it whatever fails
        if len(robots) != formation.n:
            raise ValueError(f"backend {backend_name!r} has {len(robots)} robots; the formation expects {formation.n}")
        spec = scenario.robot
        limits = CommandLimits(
            spec.max_speed,
            spec.max_omega,
            spec.max_wheel_speed,
            getattr(world, "geometry", MecanumGeometry()),
        )
        scenario.check_leader_speed(limits.geometry.wheel_radius, backend_name)
        lidar_offset = getattr(world, "lidar_offset", Pose2D())
        controllers = make_controllers(
            scenario.controller, topology, limits, dt, scenario.controller_gains(), lidar_offset
        )
        leader = VirtualLeader(scenario, formation, path, lidar_offset)
        scans = ScanRecorder(lidar_offset)
        apf_config = RepulsionConfig(body_radius=spec.footprint_radius, sensor_offset=lidar_offset)
        follower_apf = [RepulsionCache(apf_config) for _ in range(formation.n)]
        for k in range(ticks):
            t = k * dt
            states = [r.read() for r in robots]
            seen = [_controller_state(s, scenario.state_source) for s in states]
            lead = leader.update(t, seen, dt)
            if leader.fresh and out_dir is not None:
                fused = leader.fused
                poses, raw = [s.pose for s in seen], [s.scan for s in seen]
                scans.add(ScanFrame(t, lead.scale, lead.pose, poses, raw, fused.scan, fused.points))
            desired = formation.desired(lead, t)
            msgs = [c.observe(s, lead, d) for c, s, d in zip(controllers, seen, desired, strict=True)]
            inboxes = comm.exchange(msgs)
            cmds = [c.command(inboxes[i]) for i, c in enumerate(controllers)]
            cmds = [
                u if s.scan is None or not scenario.obstacle_aware else push(u, apf.force(s.scan), lead.scale, limits)
                for u, s, apf in zip(cmds, seen, follower_apf, strict=True)
            ]  # follower APF (IV-C.3), last stage before Robot.command()
            for r, u in zip(robots, cmds, strict=True):
                r.command(u)
            log.t.append(t)
            log.poses.append([s.pose.as_tuple() for s in states])
            log.targets.append([q.as_tuple() for q, _ in desired])
            log.scale.append(lead.scale)
            log.commands.append([u.as_tuple() for u in cmds])
            log.twists.append([s.twist.as_tuple() for s in states])
            log.faults.append([int(c.fault is not None) for c in controllers])
            log.robot_faults.append([s.fault for s in states])
            if journal is not None:
                journal.add(log, k)
            if on_tick is not None:
                on_tick(t, scenario.duration)
            if leader.reached and _settled(states, desired, scenario.leader.goal_tolerance * 2):
                success = True
                break
            leader.advance(dt)
            world.step(dt)
    except (KeyboardInterrupt, Exception) as stop:  # Ctrl-C, or a failure mid-run (a bug, a backend's error)
        ending.enter_context(interrupts_held())
        log.trim()  # the ticks logged whole; the robots stop below
        if not log.t or not isinstance(stop, KeyboardInterrupt) and out is None:  # nothing to keep, or nowhere
            raise
        interrupted = log.t[-1]
        scans.frames = [f for f in scans.frames if f.stamp <= interrupted]  # none of the tick cut short
        if isinstance(stop, KeyboardInterrupt):
            reason, interrupt = str(stop), stop
        else:
            failed = stop
    finally:
        ending.enter_context(interrupts_held())  # nested in the one above, if that ran
        try:
            for r in robots:
                r.stop()
            world.close()
        except Exception as exc:
            if failed is None:
                raise
            _note(failed, f"stopping the robots or closing the backend failed too: {exc!r}")
        finally:
            if journal is not None:
                journal.close()
    writing = False
    try:
        result_metrics = _metrics(scenario, log, success, getattr(world, "collisions", None))
        faults = sum(c.fault_count for c in controllers)
        robot_faults = log.fault_episodes()
        if out is not None:
            writing = True
            _clear_earlier_run(out)  # done at the first tick already, unless the journal could not start
            write_run(
                out,
                scenario,
                log,
                result_metrics,
                backend_name,
                faults,
                robot_faults,
                _stopped_by(interrupted, failed, reason),
                scans,
            )
            (out / JOURNAL).unlink(missing_ok=True)  # by path: an interrupt can fall between its open and its use
    except Exception as exc:
        kept = f"; the rows are in {out / JOURNAL}" if writing and (out / JOURNAL).is_file() else ""
        if failed is None:
            if writing:
                _note(exc, f"the run files could not be written{kept}")
            raise
        _note(failed, f"the {len(log.t)} ticks before it could not be written either: {exc!r}{kept}")
        raise failed from None
    if failed is not None:
        _note(failed, f"the {len(log.t)} ticks before it (to t = {interrupted:.2f} s) are in {out}, as interrupted")
        for e in robot_faults:
            _note(failed, fault_warning(e))
        raise failed
    if interrupted is not None:
        raise RunInterrupted(interrupted, out, reason, robot_faults) from interrupt
    return RunResult(
        scenario, scenario.controller, backend_name, seed, result_metrics, log, out, faults, controllers, robot_faults
    )


def fault_warning(episode: dict[str, Any]) -> str:
    """One line for the operator about one onset of a robot's fault (RunLog.fault_episodes)."""
    return f"warning: robot {episode['robot']} faulted at t = {episode['t']:.2f} s: {episode['fault']}"


def _stopped_by(interrupted: float | None, failed: Exception | None, reason: str) -> str | None:
    """metrics.json's word for what cut the run short: the error, the interrupt's reason, or Ctrl-C; None if none."""
    if interrupted is None:
        return None
    return f"{type(failed).__name__}: {failed}" if failed is not None else reason or "Ctrl-C"


def _note(exc: BaseException, text: str) -> None:
    """A note on the exception, as BaseException.add_note (Python 3.11) keeps one; also on 3.10, which has none."""
    exc.__notes__ = [*getattr(exc, "__notes__", ()), text]


def _run_directory(out_dir: str | Path | None) -> Path | None:
    """The run directory, made before the run: a path that cannot hold the files is refused before any work."""
    if out_dir is None:
        return None
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(
            f"run directory {out}: {exc.strerror or exc}; expected a directory that can be created and written"
        ) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"run directory {out}: not writable; expected a directory that can be created and written")
    return out


def _settled(states: list[RobotState], desired: list, tolerance: float) -> bool:
    return all(
        math.hypot(s.pose.x - q.x, s.pose.y - q.y) <= tolerance for s, (q, _) in zip(states, desired, strict=True)
    )


def footprint_clearance(scenario: Scenario, poses: np.ndarray, radius: float | None = None) -> np.ndarray | None:
    """Each robot's footprint distance (T, N) to the scenario's obstacles; None without a map."""
    world = WorldMap(scenario.map)
    r = scenario.robot.footprint_radius if radius is None else radius
    return None if world.empty else world.distance(np.asarray(poses)[..., :2]) - r


def _metrics(scenario: Scenario, log: RunLog, success: bool, collisions: int | None) -> metrics_mod.Metrics:
    a = log.arrays()
    m = metrics_mod.compute(
        a["poses"],
        a["targets"],
        a["commands"],
        scenario.robot.footprint_radius,
        footprint_clearance(scenario, a["poses"]),
        collisions,
    )
    return replace(m, success=success)


def write_run(
    out: Path,
    scenario: Scenario,
    log: RunLog,
    m: metrics_mod.Metrics,
    backend: str,
    faults: int,
    robot_faults: list[dict[str, Any]],
    stopped_by: str | None = None,
    scans: ScanRecorder | None = None,
) -> None:
    """scenario.json first, then scans.npz (from `scans`), trajectory.csv (one row per robot per tick) and last
    metrics.json, as DESIGN.md specifies; each renamed into place whole, so a directory with metrics.json holds a
    finished set, and one a failure left part-written still holds the scenario.json that names it a run (csmc run's
    --out replaces such a directory; one holding other files it refuses). stopped_by names what cut the run short
    (Ctrl-C, a closed window, an error); None for a finished run."""
    out.mkdir(parents=True, exist_ok=True)
    _write_scenario(out, scenario)
    if scans is not None:
        scans.save(out)
    with replaced(out / "trajectory.csv") as part, part.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for k in range(len(log.t)):
            w.writerows(_tick_rows(log, k))
    info = {
        **m.to_dict(),
        "scenario": scenario.name,
        "controller": scenario.controller,
        "backend": backend,
        "seed": scenario.seed,
        "duration": round(log.t[-1], 6) if log.t else 0.0,  # as trajectory.csv writes t
        "controller_faults": faults,
        "robots": log.names,  # the index each row and fault gives, named as the backend's robots are
        "robot_faults": robot_faults,
        "interrupted": stopped_by is not None,
        "stopped_by": stopped_by,
    }
    with replaced(out / "metrics.json") as part:
        part.write_text(json.dumps(info, indent=2, allow_nan=False) + "\n")


def _clear_earlier_run(out: Path) -> None:
    """Remove an earlier run's files, so none passes for this run's; scenario.json is replaced whole instead, so the
    directory stays known as a run's (csmc run's --out rule) whenever a write fails."""
    for name in RUN_FILES:
        if name != "scenario.json":
            (out / name).unlink(missing_ok=True)


def _write_scenario(out: Path, scenario: Scenario) -> None:
    """scenario.json, the validated scenario: the file that names a directory a run."""
    with replaced(out / "scenario.json") as part:
        part.write_text(scenario.model_dump_json(indent=2, by_alias=True) + "\n")


def _tick_rows(log: RunLog, k: int) -> Iterator[list[Any]]:
    """trajectory.csv's rows of tick k, one per robot."""
    t, scale = f"{log.t[k]:.6f}", log.scale[k]
    for i, (pose, tgt, u, v, flt, robot_flt) in enumerate(
        zip(
            log.poses[k],
            log.targets[k],
            log.commands[k],
            log.twists[k],
            log.faults[k],
            log.robot_faults[k],
            strict=True,
        )
    ):
        yield [t, i, *(f"{x:.6f}" for x in (*pose, *tgt, scale, *u, *v)), flt, int(robot_flt is not None)]


class Journal:
    """JOURNAL: trajectory.csv's rows, a whole tick per write, as the run goes. A run killed outright (SIGKILL, the
    OOM killer, a crash) cannot write its run files; it leaves these rows beside its scenario.json, and no earlier
    run's files, for `csmc metrics` to read. A safety net only: a disk that fails it ends the journal, not the run,
    whose run files at its end hold every tick."""

    def __init__(self, out: Path, scenario: Scenario) -> None:
        self.out, self.scenario = out, scenario
        self.path = out / JOURNAL
        self.ended = False  # a disk failed it: the run goes on, its run files at the end hold every tick
        self._file: TextIO | None = None
        self._csv: Any = None

    def add(self, log: RunLog, k: int) -> None:
        """Tick k's rows; the first tick also clears an earlier run and writes scenario.json, so a run that fails
        before it leaves an earlier run in `out` as it was."""
        if self.ended:
            return
        try:
            if self._file is None:
                _clear_earlier_run(self.out)
                _write_scenario(self.out, self.scenario)
                self._file = self.path.open("w", newline="", buffering=JOURNAL_BUFFER)
                self._csv = csv.writer(self._file)
                self._csv.writerow(COLUMNS)
            self._csv.writerows(_tick_rows(log, k))
            self._file.flush()
        except OSError:
            self.ended = True
            self.close()

    def close(self) -> None:
        file, self._file = self._file, None
        if file is not None:
            try:
                file.close()
            except OSError:  # the buffer a failed write left flushes again, and fails again
                self.ended = True


def _trajectory_rows(path: Path) -> tuple[tuple[str, ...], dict[tuple[float, int], tuple[int, list[float]]]]:
    """The column groups a trajectory.csv holds, and its rows by (t, robot): (line, values); bad rows name the line."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, [])
        missing = [c for c in COLUMNS[:9] if c not in header]
        if missing:
            raise ValueError(
                f"{path}: expected trajectory columns {', '.join(COLUMNS[:9])}; missing {', '.join(missing)}"
            )
        groups = [COLUMNS[2:5], COLUMNS[5:8], *([COLUMNS[9:12]] if set(COLUMNS[9:12]) <= set(header) else [])]
        names = ("poses", "targets", "commands")[: len(groups)]
        cols = [header.index(c) for g in groups for c in g]
        it, ir = header.index("t"), header.index("robot")
        rows: dict[tuple[float, int], tuple[int, list[float]]] = {}
        for r in reader:
            if not r:
                continue
            line = reader.line_num
            if len(r) != len(header):
                raise ValueError(f"{path}:{line}: expected {len(header)} fields, as the header has; got {len(r)}")
            try:
                key, values = (float(r[it]), int(r[ir])), [float(r[c]) for c in cols]
            except ValueError as exc:
                raise ValueError(f"{path}:{line}: expected numbers and an integer robot index ({exc})") from None
            if not math.isfinite(key[0]):
                raise ValueError(f"{path}:{line}: expected a finite time t, got {r[it]}")
            if any(map(math.isinf, values)):
                raise ValueError(f"{path}:{line}: expected finite numbers, or nan for a lost pose; got inf")
            if key in rows:
                raise ValueError(
                    f"{path}:{line}: expected one row per (t, robot); t={r[it]}, robot {key[1]} is on line "
                    f"{rows[key][0]} too"
                )
            rows[key] = (line, values)
    return names, rows


def read_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Load a trajectory.csv back into (T, N, 3) poses, targets and commands; a lost pose stays NaN, as written."""
    path = Path(path)
    try:
        names, rows = _trajectory_rows(path)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a trajectory CSV ({exc}); expected what `csmc run` writes") from None
    if not rows:
        raise ValueError(f"{path}: expected at least one data row")
    times, robots = sorted({t for t, _ in rows}), sorted({i for _, i in rows})
    ti, ri = {t: k for k, t in enumerate(times)}, {i: k for k, i in enumerate(robots)}
    data = np.full((len(times), len(robots), len(names), 3), np.nan)
    filled = np.zeros((len(times), len(robots)), dtype=bool)
    for (t, i), (_, values) in rows.items():
        data[ti[t], ri[i]] = np.reshape(values, (-1, 3))
        filled[ti[t], ri[i]] = True
    if not filled.all():
        k, i = np.argwhere(~filled)[0]
        raise ValueError(
            f"{path}: expected one row per robot per tick; {int((~filled).sum())} (t, robot) row(s) missing, "
            f"the first at t={times[k]:g}, robot {robots[i]}"
        )
    return {"t": np.asarray(times), **{name: data[:, :, g] for g, name in enumerate(names)}}
