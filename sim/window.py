"""pybullet's window closed by the user: the run stops as on Ctrl-C and keeps the ticks it ran."""

from __future__ import annotations

import pybullet as p


class WindowClosed(KeyboardInterrupt):
    """The user closed the window (its close button or Escape), which ends pybullet's physics server with it."""


def check_window(cid: int) -> None:
    """Raise WindowClosed once the window's physics server is gone; every later pybullet call would fail."""
    if not p.isConnected(physicsClientId=cid):
        raise WindowClosed("pybullet's window was closed")
