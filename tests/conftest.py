"""Shared test helpers: small scenarios built in code."""

from __future__ import annotations

import pytest

from csmc.scenario import parse_scenario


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
