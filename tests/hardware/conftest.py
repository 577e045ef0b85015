"""Fixtures of the flash-and-drive suite: the robot under test, real (--bridge URL) or emulated (default)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from fw_helpers import STARVED_STALE_AFTER_S

import firmware_bridge.host
from csmc.types import Pose2D
from firmware_bridge.backend import default_geometry
from firmware_bridge.bridge_robot import BridgeRobot
from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.links import CanEmulator, EmulatorLink, SlcanPtyEmulator, UartPtyEmulator
from firmware_bridge.host import HostLink


@dataclass
class Target:
    """The robot under test: its transport URL and node, and the emulator when there is one."""

    url: str
    node: int
    emulator: EmulatorLink | None

    @property
    def device(self) -> Device | None:
        return self.emulator.devices[0] if self.emulator else None


def _emulator(kind: str, node: int) -> tuple[str, EmulatorLink]:
    now = time.monotonic()
    if kind == "virtual":
        url = f"can:virtual:hw-suite-{time.monotonic_ns()}"
        return url, CanEmulator([Device(node, "can", now, geometry=default_geometry())], url)
    if kind == "slcan":
        emu = SlcanPtyEmulator([Device(node, "can", now, geometry=default_geometry())])
        return f"can:slcan:{emu.path}?sleep_after_open=0", emu
    if kind == "uart":
        emu = UartPtyEmulator(Device(node, "uart", now, geometry=default_geometry()))
        return f"uart:{emu.path}", emu
    raise pytest.UsageError(f"--bridge emulator:{kind}: expected emulator:virtual, emulator:slcan or emulator:uart")


@pytest.fixture(scope="module")  # torn down after the suite: its emulator would run beside every later test
def target(pytestconfig: pytest.Config) -> Iterator[Target]:
    url, node = pytestconfig.getoption("--bridge"), pytestconfig.getoption("--node")
    if not 1 <= node <= 15:
        raise pytest.UsageError(f"--node {node}: expected 1-15")
    if not url.startswith("emulator:"):
        yield Target(url, node, None)
        return
    url, emu = _emulator(url.removeprefix("emulator:"), node)
    emu.start()
    try:
        yield Target(url, node, emu)
    finally:
        emu.stop()


@pytest.fixture()
def robot(target: Target, monkeypatch: pytest.MonkeyPatch) -> Iterator[BridgeRobot]:
    """A connected, armed robot at the odometry origin; stopped and disconnected afterwards.

    An emulated robot shares the test process with the host, which a loaded machine starves: against it the
    host calls the link stale after STARVED_STALE_AFTER_S, not 0.1 s (a 103 ms gap failed the square). The
    firmware's own limits, which the suite checks (the 200 ms watchdog), are the product's."""
    if target.emulator is not None:
        monkeypatch.setattr(firmware_bridge.host, "STALE_AFTER_S", STARVED_STALE_AFTER_S)
    link = HostLink(target.url)
    r = BridgeRobot(
        f"node{target.node}", link, target.node, default_geometry(), Pose2D()
    )  # the node's own MAX_WHEEL_SPEED
    try:
        r.connect()
        yield r
    finally:
        r.stop()
        time.sleep(0.05)
        link.close()
