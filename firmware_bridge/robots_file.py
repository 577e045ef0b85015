"""The robots file of `csmc run --backend bridge --robots FILE`: name, transport, node and start pose per robot."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from csmc.types import Pose2D
from csmc.yamlfile import load_yaml
from firmware_bridge.transport import TransportUrl, parse_url

EXAMPLE = """\
emulate: false          # true: run emulated robots in this process (can:virtual:* or uart:pty)
robots:
  - {name: follower0, transport: "can:socketcan:can0", node: 1, start: [0.6, 0.0, 0]}
  - {name: follower1, transport: "can:socketcan:can0", node: 2}   # start: from the scenario
"""


class RobotsFileError(ValueError):
    """A robots file that cannot be used; names the file, the entry and the key."""


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """One robot: its name, transport URL, node on that transport, and start pose (None = the scenario's)."""

    name: str
    transport: str
    node: int
    start: Pose2D | None = None


@dataclass(frozen=True, slots=True)
class RobotsFile:
    robots: tuple[RobotSpec, ...]
    emulate: bool = False


def opens(url: TransportUrl) -> tuple[str, str]:
    """What a transport URL opens, however spelled: a device file (resolved: a /dev/serial/by-id link is its tty),
    whichever interface reads it, or else an interface's own channel (socketcan's can0, a virtual bus)."""
    if url.channel.startswith("/"):
        return "device", os.path.realpath(url.channel)
    return f"{url.scheme}:{url.interface}", url.channel


def parse_robots(data: Any, source: str = "<robots>") -> RobotsFile:
    """Validate a robots mapping; every problem names the source, the entry and what was expected."""

    def fail(where: str, msg: str) -> RobotsFileError:
        return RobotsFileError(f"{source}: {where}: {msg}\nexample:\n{EXAMPLE}")

    if not isinstance(data, dict):
        raise fail("top level", f"expected a mapping with a 'robots' list, got {type(data).__name__}")
    unknown = set(data) - {"robots", "emulate"}
    if unknown:
        raise fail("top level", f"unknown key(s) {sorted(unknown)}; expected robots, emulate")
    emulate = data.get("emulate", False)
    if not isinstance(emulate, bool):
        raise fail("emulate", f"expected true or false, got {emulate!r}")
    entries = data.get("robots")
    if not isinstance(entries, list) or not entries:
        raise fail("robots", "expected a non-empty list of robots")
    robots, seen, names = [], set(), set()
    ports: dict[tuple[str, str], tuple[str, str]] = {}  # what a transport opens: the first robot on it, its URL
    for i, e in enumerate(entries):
        where = f"robots[{i}]"
        if not isinstance(e, dict):
            raise fail(where, f"expected a mapping, got {e!r}")
        extra = set(e) - {"name", "transport", "node", "start"}
        if extra:
            raise fail(where, f"unknown key(s) {sorted(extra)}; expected name, transport, node, start")
        name, transport, node = e.get("name"), e.get("transport"), e.get("node")
        if not isinstance(name, str) or not name:
            raise fail(f"{where}.name", f"expected a robot name, got {name!r}")
        if name in names:
            raise fail(f"{where}.name", f"{name!r} appears twice; expected one name per robot")
        names.add(name)
        if not isinstance(transport, str):
            raise fail(f"{where}.transport", f"expected a transport URL string, got {transport!r}")
        url = None
        if transport != "uart:pty":
            try:
                url = parse_url(transport)
            except ValueError as exc:
                raise fail(f"{where}.transport", str(exc)) from None
        if not isinstance(node, int) or isinstance(node, bool) or not 1 <= node <= 15:
            raise fail(f"{where}.node", f"expected an integer 1-15, got {node!r}")
        if url is not None:
            port = opens(url)
            first, spelled = ports.setdefault(port, (name, transport))
            if url.scheme == "uart" and first != name:
                raise fail(
                    f"{where}.transport",
                    f"{transport.partition('?')[0]} is {first}'s too; a UART reaches one robot (and one robot's "
                    "feedback is 49 % of 115200 baud), so expected a port of its own",
                )
            if spelled != transport:  # two links would open one adapter: each loses frames, and every robot e-stops
                raise fail(
                    f"{where}.transport",
                    f"{transport} opens {first}'s adapter ({spelled}) again; expected the same transport text for "
                    "robots on one bus, which then share one link",
                )
            if (port, node) in seen:
                raise fail(where, f"node {node} on {transport} appears twice")
            seen.add((port, node))
        start = e.get("start")
        pose = None
        if start is not None:
            ok = isinstance(start, list) and len(start) == 3
            ok = ok and all(isinstance(v, int | float) and math.isfinite(v) for v in start)
            if not ok:
                raise fail(f"{where}.start", f"expected [x, y, yaw_deg] in m and degrees, got {start!r}")
            pose = Pose2D(float(start[0]), float(start[1]), math.radians(float(start[2])))
        if emulate and not (transport.startswith("can:virtual:") or transport == "uart:pty"):
            raise fail(f"{where}.transport", f"emulate: true needs can:virtual:NAME or uart:pty, got {transport!r}")
        robots.append(RobotSpec(name, transport, node, pose))
    return RobotsFile(tuple(robots), emulate)


def load_robots(path: str | Path) -> RobotsFile:
    """Read and validate a robots YAML file."""
    path = Path(path)
    if not path.is_file():
        raise RobotsFileError(f"{path}: no such robots file; expected YAML like:\n{EXAMPLE}")
    try:
        data = load_yaml(path, "robots file")
    except ValueError as exc:
        raise RobotsFileError(str(exc)) from None
    return parse_robots(data, str(path))
