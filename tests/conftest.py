"""Shared test helpers: small scenarios built in code; options of the flash-and-drive suite (tests/hardware)."""

from __future__ import annotations

import pytest

from csmc.scenario import parse_scenario


def pytest_addoption(parser) -> None:
    """--bridge/--node/--firmware of tests/hardware; pytest accepts new options only from this top conftest."""
    g = parser.getgroup("hardware", "flash-and-drive suite (tests/hardware)")
    g.addoption(
        "--bridge",
        default="emulator:virtual",
        help="transport URL of a real robot (can:socketcan:can0, uart:/dev/ttyUSB0), or emulator:virtual"
        " (default), emulator:slcan, emulator:uart for the emulator behind a python-can bus or a pty",
    )
    g.addoption("--node", type=int, default=1, help="node 1-15 of the robot under test (default 1)")
    g.addoption("--firmware", default=None, help="firmware .bin/.hex to flash before the checks")


def make_scenario(**overrides):
    """A small open scenario: a straight leader path, three followers, perturbed starts."""
    data = {
        "name": "test",
        "duration": 20,
        "leader": {"start": [0, 0, 0], "waypoints": [[20, 0]], "max_speed": 0.2},
        "start": {"position_noise": 0.15, "heading_noise_deg": 15},
    }
    data.update(overrides)
    return parse_scenario(data, "<test>")


@pytest.fixture
def scenario():
    return make_scenario()
