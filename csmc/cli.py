"""`csmc`: run scenarios, compute metrics of trajectory files, list built-in scenarios."""

from __future__ import annotations

import argparse
import difflib
import json
import math
import sys
from pathlib import Path

from csmc.argtypes import bounded

DEFAULT_BACKEND = "pybullet"
FLAG_BACKENDS = "expected --gui only with --backend pybullet (its window), --robots only with --backend bridge"


_positive = bounded(float, 0.0, math.inf, "a positive number", above=True)
_seed = bounded(int, 0, 2**63 - 1, "a whole number from 0 to 2**63 - 1")
_time = bounded(float, 0.0, math.inf, "a time >= 0 in s")


def _directory(text: str) -> Path:
    """--out's type: an empty name (an unset shell variable) would put the run files in the current directory."""
    if not text:
        raise argparse.ArgumentTypeError("expected a directory name, got ''")
    return Path(text)


class _Subcommand(argparse.ArgumentParser):
    """A subcommand's parser: it reports the arguments it does not know with its own usage, and the nearest option."""

    def parse_known_args(self, args=None, namespace=None):
        parsed, unknown = super().parse_known_args(args, namespace)
        if unknown:
            said = f"unrecognized arguments: {' '.join(unknown)}"
            flags = [a.split("=")[0] for a in unknown if a.startswith("-")]
            near = {
                f: m[0] for f in flags if (m := difflib.get_close_matches(f, list(self._option_string_actions), n=1))
            }
            if near:
                one = len(near) == 1
                said += f"; did you mean {', '.join(m if one else f'{m} (for {f})' for f, m in near.items())}?"
            self.error(said)
        return parsed, unknown


def _parser() -> argparse.ArgumentParser:
    from csmc.controllers import CONTROLLERS

    p = argparse.ArgumentParser(prog="csmc", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Subcommand)
    r = sub.add_parser("run", help="run a scenario and write trajectory.csv and metrics.json")
    r.add_argument("scenario", help="a built-in scenario name (see `csmc scenarios`) or a YAML file")
    r.add_argument("--controller", choices=sorted(CONTROLLERS), help="overrides the scenario's controller")
    r.add_argument("--backend", default=DEFAULT_BACKEND, help=f"backend name (default {DEFAULT_BACKEND})")
    r.add_argument("--seed", type=_seed, help="overrides the scenario's seed")
    r.add_argument("--duration", type=_positive, help="overrides the scenario's duration (s)")
    r.add_argument(
        "--out",
        type=_directory,
        help="run directory: a new or empty one, or an earlier run's, whose files are replaced "
        "(default runs/<scenario>-<controller>-<backend>-s<seed>)",
    )
    r.add_argument("--robots", type=Path, help="robots file for hardware backends (name, transport, node, start)")
    r.add_argument("--gui", action="store_true", help="open the simulator's window (backends that have one)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    m = sub.add_parser("metrics", help="print the metrics of a trajectory.csv as JSON")
    m.add_argument("trajectory", type=Path, help="a trajectory.csv, or the run directory that holds one")
    m.add_argument(
        "--scenario",
        type=Path,
        help="the run's scenario, for its map (min_clearance, wall collisions) and footprint; "
        "default: scenario.json beside the trajectory, if there is one",
    )
    m.add_argument(
        "--robot-radius",
        type=_positive,
        help="footprint radius for collision counting (m); default: the scenario's, else 0.15",
    )
    i = sub.add_parser("inspect-scan", help="show a run's per-robot and fused scans in the leader frame (Fig. 2)")
    i.add_argument("run_dir", type=Path, help="a run directory with scans.npz, or that scans.npz")
    i.add_argument("--time", type=_time, help="sample time (s); default: the moment of the smallest scale s")
    i.add_argument("--png", type=Path, help="render to this PNG headless (open3d offscreen, else matplotlib)")
    i.add_argument("--ply", type=Path, help="export the fused cloud (leader frame) as PLY")
    i.add_argument("--show", action="store_true", help="open the open3d window (needs a display)")
    sub.add_parser("scenarios", help="list the built-in scenarios")
    sub.add_parser("backends", help="list the installed backends")
    return p


def _summary(result) -> None:
    from rich.console import Console
    from rich.table import Table

    m = result.metrics
    table = Table(title=f"{result.scenario.name}: {result.controller} on {result.backend}, seed {result.seed}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in m.to_dict().items():
        table.add_row(
            key,
            "-" if value is None else (f"{value:.4f}" if isinstance(value, float) else str(value)),
        )
    console = Console()
    console.print(table)
    _warn_robot_faults(result.robot_faults)
    if result.out_dir is not None:
        console.print(f"run files: {result.out_dir}")


def _warn_robot_faults(episodes: list[dict]) -> None:
    """A latched robot fault does not stop the run, so say so after it: one line each, the words as they are."""
    from csmc.runner import fault_warning

    for e in episodes:
        print(fault_warning(e), file=sys.stderr)


def _run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from csmc.robot import BackendOptionError
    from csmc.runner import run
    from csmc.scenario import load_scenario

    scenario = load_scenario(args.scenario, controller=args.controller, seed=args.seed, duration=args.duration)
    out = _unshared(args.out or _default_run_directory(scenario, args.backend))
    options = {"robots": args.robots} if args.robots is not None else {}
    if args.gui:
        options["gui"] = True
    chain, before = _directories_before(out)
    try:
        if args.quiet:
            result = run(scenario, args.backend, out, backend_options=options)
        else:
            label = f"{scenario.name} ({scenario.controller}, {args.backend})"
            console = Console()  # not a terminal: no bar to show, and rich would end it with a blank line
            with Progress(console=console, transient=True, disable=not console.is_interactive) as progress:
                task = progress.add_task(label, total=scenario.duration)
                tick = lambda t, _: progress.update(task, completed=t)  # noqa: E731
                result = run(scenario, args.backend, out, on_tick=tick, backend_options=options)
    except BaseException as exc:
        _remove_made(chain, before)  # a run that failed before writing leaves no empty directory it made
        if isinstance(exc, BackendOptionError):  # in the command line's words, not the backend's options
            flags = ", ".join(f"--{k}" for k in exc.unknown)
            raise ValueError(f"{flags}: not for --backend {args.backend}; {FLAG_BACKENDS}") from None
        raise
    _summary(result)
    return 0


def _default_run_directory(scenario, backend: str) -> Path:
    """runs/<name>-<controller>-<backend>-s<seed>, refused while it holds a run of another scenario under that name
    (an ablation's obstacle_aware, a --duration): the name says only those four, and the run would replace it."""
    out = Path("runs") / f"{scenario.name}-{scenario.controller}-{backend}-s{scenario.seed}"
    try:
        before = json.loads((out / "scenario.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        return out
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        differ = f"its scenario.json is unreadable ({exc})"
    else:
        keys = _differing_keys(before, json.loads(scenario.model_dump_json(by_alias=True)))
        if not keys:
            return out
        differ = f"{', '.join(keys[:5])}{' ...' if len(keys) > 5 else ''} {'differs' if len(keys) == 1 else 'differ'}"
    raise ValueError(
        f"{out} holds a run of another scenario named {scenario.name} ({differ}); expected --out DIR for this run, "
        f"or remove {out} to replace that run"
    )


def _unshared(out: Path) -> Path:
    """The run directory, refused while it holds anything but an earlier run: the run removes and replaces the run
    files there, which in `/` or a directory of the user's own are theirs, not a run's."""
    if not out.is_dir() or not (held := sorted(p.name for p in out.iterdir())):
        return out
    expected = "expected a new or empty directory, or an earlier run's, whose files are replaced; nothing was written"
    record = out / "scenario.json"
    if not record.is_file():
        names = f"{', '.join(held[:5])}{f' and {len(held) - 5} more' if len(held) > 5 else ''}"
        raise ValueError(f"run directory {out}: holds {names}, and no scenario.json of an earlier run; {expected}")
    # the record's shape, not today's rules: a run whose scenario a later release refuses is still a run
    try:
        written = json.loads(record.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        written = exc
    if not (isinstance(written, dict) and {"name", "leader", "robot"} <= written.keys()):
        said = f" ({written})" if isinstance(written, Exception) else " (no name, leader and robot keys)"
        raise ValueError(f"run directory {out}: its scenario.json is not one `csmc run` wrote{said}; {expected}")
    return out


def _differing_keys(a, b, at: str = "") -> list[str]:
    """The dotted keys where two parsed JSON documents differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            k for key in sorted(a.keys() | b.keys()) for k in _differing_keys(a.get(key), b.get(key), f"{at}{key}.")
        ]
    return [] if a == b else [at.rstrip(".") or "the whole file"]


def _directories_before(out: Path) -> tuple[list[Path], set[Path]]:
    """`out` and its parents as written, deepest first, and the real directories among them before the run."""
    chain = [out.absolute(), *out.absolute().parents]
    return chain, {real for real in map(Path.resolve, chain) if real.exists()}


def _remove_made(chain: list[Path], before: set[Path]) -> None:
    """Remove the directories the run made (resolved now, as `..` and links then lead), deepest first, while empty."""
    for path in chain:
        real = path.resolve()
        if real in before or not real.is_dir():
            continue
        try:
            real.rmdir()
        except OSError:  # a file was written in it; never mask the run's own error
            return


def _metrics(args: argparse.Namespace) -> int:
    from csmc.metrics import compute
    from csmc.runner import JOURNAL, footprint_clearance, read_trajectory
    from csmc.scenario import RobotSpec, load_scenario

    given = args.trajectory
    if given.is_dir():  # a run directory, as inspect-scan takes
        args.trajectory = given / "trajectory.csv"
        if not args.trajectory.is_file() and (given / JOURNAL).is_file():
            args.trajectory = given / JOURNAL
            print(
                f"{given} holds no trajectory.csv: reading {JOURNAL}, the rows of a run that did not write its run"
                " files (killed outright, or its disk full)",
                file=sys.stderr,
            )
    if not args.trajectory.is_file():
        held = f"{given} holds no trajectory.csv" if given.is_dir() else f"{given}: no such file or directory"
        raise ValueError(f"{held}; expected a trajectory.csv that `csmc run` wrote, or its run directory")
    data = read_trajectory(args.trajectory)
    source = args.scenario or args.trajectory.with_name("scenario.json")
    scenario = load_scenario(source) if args.scenario or source.is_file() else None
    if scenario is None:
        print(
            f"no scenario.json beside {args.trajectory}: no map, so no min_clearance or wall collisions",
            file=sys.stderr,
        )
    elif (n := scenario.build_formation().n) != data["poses"].shape[1]:
        raise ValueError(
            f"{source}: a formation of {n} followers, but {args.trajectory} holds {data['poses'].shape[1]} robots; "
            "expected the run's own scenario"
        )
    radius = args.robot_radius or (scenario.robot.footprint_radius if scenario else RobotSpec().footprint_radius)
    clearance = None if scenario is None else footprint_clearance(scenario, data["poses"], radius)
    m = compute(data["poses"], data["targets"], data.get("commands"), radius, clearance)
    print(json.dumps({k: v for k, v in m.to_dict().items() if k != "success"}, indent=2, allow_nan=False))
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from csmc.perception.inspect import inspect

    if args.png is None and args.ply is None and not args.show:
        raise ValueError("expected at least one of --png FILE, --ply FILE or --show")
    for line in inspect(args.run_dir, args.time, args.png, args.ply, args.show):
        print(line)
    return 0


def _scenarios(_: argparse.Namespace) -> int:
    from csmc.scenario import builtin_scenarios, load_scenario

    for name in sorted(builtin_scenarios()):
        print(f"{name:16s} {' '.join(load_scenario(name).description.split())}")
    return 0


def _backends(_: argparse.Namespace) -> int:
    from csmc.robot import available_backends

    print("\n".join(available_backends()))
    return 0


HANDLERS = {"run": _run, "metrics": _metrics, "inspect-scan": _inspect, "scenarios": _scenarios, "backends": _backends}


def main(argv: list[str] | None = None) -> int:
    from csmc.termination import exit_code, interrupt_on_termination, reader_gone  # the rest within: Ctrl-C handled

    args = None
    try:
        with interrupt_on_termination():
            args = _parser().parse_args(argv)  # imports the controllers, and open3d with them: seconds
            code = HANDLERS[args.cmd](args)
            sys.stdout.flush()  # a reader that left shows here, not as Python's complaint at exit
            return code
    except KeyboardInterrupt as stop:
        runner = sys.modules.get("csmc.runner")  # a run's own interrupt comes only once the runner is imported
        run_stop = stop if runner is not None and isinstance(stop, runner.RunInterrupted) else None
        reason = run_stop.reason if run_stop is not None else str(stop)  # Ctrl-C says nothing
        said = f"csmc{f' {args.cmd}' if args else ''}: {reason or 'interrupted'}"
        if run_stop is not None:
            said += f" at t = {run_stop.t:.2f} s; the robots were stopped"
            if run_stop.out_dir is not None:
                said += f"; the run so far is in {run_stop.out_dir} (metrics.json: interrupted true)"
        print(said, file=sys.stderr)
        if run_stop is not None:
            _warn_robot_faults(run_stop.robot_faults)
        return exit_code(stop)
    except (ValueError, OSError, RuntimeError) as exc:  # ScenarioError, UnknownBackendError among them
        if isinstance(exc, BrokenPipeError) and reader_gone():
            return 1
        print(f"csmc {args.cmd}: error: {exc}", *getattr(exc, "__notes__", ()), sep="\n  ", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
