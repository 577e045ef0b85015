"""Collision counting from PyBullet contact points: one count per onset of contact per pair of bodies."""

from __future__ import annotations

import math
from collections.abc import Iterable

import pybullet as p

RELEASE = 0.002  # m: a touching pair counts as apart again only once its gap exceeds this (hysteresis)


class ContactCounter:
    """Counts robot-robot and robot-obstacle contact onsets; ground contacts are not collisions.

    A pair is in contact when a contact point between them has distance <= 0 and stays in
    contact until no point is nearer than RELEASE, so resting contact that chatters around zero
    distance counts once.
    """

    def __init__(self, cid: int, robots: Iterable[int], obstacles: Iterable[int], ground: int) -> None:
        self._cid = cid
        self.ground = ground
        self.robots = frozenset(robots)
        self.obstacles = frozenset(obstacles)
        self._bodies = self.robots | self.obstacles
        self.touching: set[tuple[int, int]] = set()  # pairs of body ids, the smaller first
        self.count = 0
        self.onsets: list[tuple[int, int]] = []

    def update(self) -> None:
        """Check the contact points of the last physics step and count the new onsets."""
        near: dict[tuple[int, int], float] = {}
        ground, robots, bodies = self.ground, self.robots, self._bodies
        for c in p.getContactPoints(physicsClientId=self._cid):
            a, b = c[1], c[2]
            if a == ground or b == ground or a == b:  # most points: rollers on the ground
                continue
            if (a in robots or b in robots) and a in bodies and b in bodies:
                key = (a, b) if a < b else (b, a)
                d = c[8]
                if d < near.get(key, math.inf):
                    near[key] = d
        now = {k for k, d in near.items() if d <= 0.0 or (k in self.touching and d < RELEASE)}
        for a, b in self.touching - now:  # Bullet reports no positive distances here, so measure the gap itself
            if p.getClosestPoints(a, b, RELEASE, physicsClientId=self._cid):
                now.add((a, b))
        new = now - self.touching
        self.touching = now
        self.onsets.extend(sorted(new))
        self.count += len(new)
