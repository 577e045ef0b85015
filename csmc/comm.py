"""Neighbour messaging between followers, with per-link delay (control ticks) and drop probability."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from csmc.controllers.base import NeighbourMessage
from csmc.graph import Topology


def _per_link(value: float | Sequence[Sequence[float]], n: int, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):  # ragged rows, or not numbers
        arr = np.full((0,), np.nan)
    if arr.ndim == 0:
        arr = np.broadcast_to(arr, (n, n))
    if arr.shape != (n, n) or not np.all(np.isfinite(arr)):
        raise ValueError(f"comm {what}: expected a number or a finite {n} x {n} matrix, got {value!r}")
    return arr


class Comm:
    """Delivers each follower's broadcast to the followers that receive from it (a_ij > 0).

    A link i <- j holds the last message it delivered: a dropped or delayed message leaves the
    receiver with its neighbour's previous one, as a real subscriber would have it.
    """

    def __init__(
        self,
        topology: Topology,
        delay_ticks: float | Sequence[Sequence[float]] = 0,
        drop_prob: float | Sequence[Sequence[float]] = 0.0,
        seed: int = 0,
    ) -> None:
        n = topology.n
        delay = _per_link(delay_ticks, n, "delay_ticks")
        drop = _per_link(drop_prob, n, "drop_prob")
        if np.any(delay < 0) or np.any(delay != np.round(delay)):
            raise ValueError(f"comm delay_ticks: expected whole numbers of control ticks >= 0, got {delay_ticks!r}")
        if np.any(drop < 0) or np.any(drop > 1):
            raise ValueError(f"comm drop_prob: expected probabilities in [0, 1], got {drop_prob!r}")
        self._links = [[(j, int(delay[i, j]), float(drop[i, j])) for j in topology.neighbours(i)] for i in range(n)]
        self._queues: dict[tuple[int, int], deque[tuple[int, NeighbourMessage]]] = {
            (i, j): deque() for i in range(n) for j, _, _ in self._links[i]
        }
        self._held: list[dict[int, NeighbourMessage]] = [{} for _ in range(n)]
        self._rng = np.random.default_rng(seed)
        self._tick = 0
        self.sent = 0
        self.dropped = 0

    def exchange(self, messages: Sequence[NeighbourMessage]) -> list[dict[int, NeighbourMessage]]:
        """Send this tick's broadcasts and return every follower's inbox (sender -> message)."""
        tick = self._tick
        for i, links in enumerate(self._links):
            held = self._held[i]
            for j, delay, drop in links:
                self.sent += 1
                if drop > 0.0 and self._rng.random() < drop:
                    self.dropped += 1
                elif delay == 0:
                    held[j] = messages[j]
                    continue
                else:
                    self._queues[i, j].append((tick + delay, messages[j]))
                queue = self._queues[i, j]
                while queue and queue[0][0] <= tick:
                    held[j] = queue.popleft()[1]
        self._tick += 1
        return self._held
