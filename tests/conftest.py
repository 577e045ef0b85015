"""Command-line options of the flash-and-drive suite (tests/hardware); pytest accepts options only from here."""

from __future__ import annotations


def pytest_addoption(parser) -> None:
    g = parser.getgroup("hardware", "flash-and-drive suite (tests/hardware)")
    g.addoption(
        "--bridge",
        default="emulator:virtual",
        help="transport URL of a real robot (can:socketcan:can0, uart:/dev/ttyUSB0), or emulator:virtual"
        " (default), emulator:slcan, emulator:uart for the emulator behind a python-can bus or a pty",
    )
    g.addoption("--node", type=int, default=1, help="node 1-15 of the robot under test (default 1)")
    g.addoption("--firmware", default=None, help="firmware .bin/.hex to flash before the checks")
