"""Communication topology of the followers and the extended graph with the leader (Eq. 1, 29)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TOPOLOGIES = ("complete", "ring", "chain", "star")


class TopologyError(ValueError):
    """An adjacency that is malformed or violates Assumption 1 (spanning tree at the leader)."""


@dataclass(frozen=True, eq=False)
class Topology:
    """Follower adjacency A (a_ij > 0: i receives from j) and leader links b (b_i > 0: i hears it).

    Assumption 3 of the paper (every follower receives the leader's state) holds for the
    desired poses whatever b is; b only sets the leader's weight in L_ff and D_i.
    """

    adjacency: np.ndarray
    leader_links: np.ndarray

    def __post_init__(self) -> None:
        a = np.asarray(self.adjacency, dtype=float)
        n = a.shape[0] if a.ndim == 2 else 0
        if a.ndim != 2 or a.shape != (n, n) or n == 0:
            raise TopologyError(f"adjacency: expected a square n x n matrix, n >= 1; got shape {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise TopologyError(f"adjacency: expected finite, non-negative weights, got {a.tolist()}")
        if np.any(np.diag(a) != 0):
            raise TopologyError(
                f"adjacency: expected a zero diagonal (a_ii = 0, no self-loops), got {np.diag(a).tolist()}"
            )
        b = np.asarray(self.leader_links, dtype=float)
        if b.shape not in ((), (n,)):
            raise TopologyError(f"leader links: expected one weight or {n} values (one per follower), got {b.tolist()}")
        b = np.broadcast_to(b, (n,)).copy()
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            raise TopologyError(f"leader links: expected finite, non-negative weights, got {b.tolist()}")
        object.__setattr__(self, "adjacency", a)
        object.__setattr__(self, "leader_links", b)
        unreached = self._unreached_from_leader()
        if unreached:
            raise TopologyError(
                "the extended graph has no spanning tree rooted at the virtual leader "
                f"(Assumption 1): followers {unreached} receive nothing, directly or through "
                "neighbours, from the leader; add leader links or edges toward them"
            )

    def _unreached_from_leader(self) -> list[int]:
        reached = set(np.flatnonzero(self.leader_links > 0).tolist())
        frontier = list(reached)
        while frontier:
            j = frontier.pop()
            for i in np.flatnonzero(self.adjacency[:, j] > 0).tolist():
                if i not in reached:
                    reached.add(i)
                    frontier.append(i)
        return [i for i in range(self.n) if i not in reached]

    @property
    def n(self) -> int:
        return self.adjacency.shape[0]

    @property
    def laplacian(self) -> np.ndarray:
        """L = D - A of the follower subgraph."""
        return np.diag(self.adjacency.sum(axis=1)) - self.adjacency

    @property
    def l_ff(self) -> np.ndarray:
        """L_ff = L - diag(L_lf), with L_lf = -b (Eq. 1)."""
        return self.laplacian + np.diag(self.leader_links)

    @property
    def l_bar(self) -> np.ndarray:
        """The extended Laplacian of the leader plus followers (Eq. 1, Eq. 29 for 3 followers)."""
        out = np.zeros((self.n + 1, self.n + 1))
        out[1:, 0] = -self.leader_links
        out[1:, 1:] = self.l_ff
        return out

    @property
    def in_degree(self) -> np.ndarray:
        """D_i: in-degree of follower i in the extended graph (neighbours plus the leader)."""
        return self.adjacency.sum(axis=1) + self.leader_links

    def neighbours(self, i: int) -> list[int]:
        """N_i: the followers that follower i receives from."""
        return np.flatnonzero(self.adjacency[i] > 0).tolist()

    def weights(self, i: int) -> dict[int, float]:
        """a_ij for each neighbour j of follower i."""
        return {j: float(self.adjacency[i, j]) for j in self.neighbours(i)}


def named_adjacency(name: str, n: int) -> np.ndarray:
    """Adjacency of a named undirected topology: complete, ring, chain, or star (hub = follower 0)."""
    if n < 1:
        raise TopologyError(f"topology {name!r}: expected at least one follower, got {n}")
    a = np.zeros((n, n))
    if name == "complete":
        a[:] = 1.0
    elif name == "ring":
        for i in range(n):
            a[i, (i + 1) % n] = a[i, (i - 1) % n] = 1.0
    elif name == "chain":
        for i in range(n - 1):
            a[i, i + 1] = a[i + 1, i] = 1.0
    elif name == "star":
        a[0, 1:] = a[1:, 0] = 1.0
    else:
        raise TopologyError(
            f"unknown topology {name!r}; expected one of {', '.join(TOPOLOGIES)} or an adjacency matrix"
        )
    np.fill_diagonal(a, 0.0)
    return a


def build_topology(
    spec: str | Sequence[Sequence[float]] | np.ndarray,
    n: int,
    leader_links: Sequence[float] | float = 1.0,
) -> Topology:
    """Topology from a name or an adjacency matrix for n followers."""
    if isinstance(spec, str):
        adjacency = named_adjacency(spec, n)
    else:
        rows = [np.size(row) for row in spec]  # before numpy, which cannot make an array of ragged rows
        adjacency = np.asarray(spec, dtype=float) if rows == [n] * n else None
        if adjacency is None or adjacency.shape != (n, n):
            raise TopologyError(f"adjacency: expected a {n} x {n} matrix for {n} followers, got rows of {rows} entries")
    return Topology(adjacency, np.asarray(leader_links, dtype=float))
