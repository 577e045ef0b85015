"""A planar 2D LiDAR for every robot at once: one rayTestBatch per tick, REP-117 ranges, seeded noise."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from operator import itemgetter

import numpy as np
import pybullet as p

from csmc.types import LaserScan, LidarSpec
from sim.world import LIDAR_SEES

MAX_BATCH = 16383  # pybullet's MAX_RAY_INTERSECTION_BATCH_SIZE_STREAMING - 1
_UID, _FRACTION = itemgetter(0), itemgetter(2)  # of a rayTestBatch hit (uid, link, fraction, position, normal)


def cast(cid: int, origins: np.ndarray, targets: np.ndarray, hit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """rayTestBatch in chunks of at most MAX_BATCH rays on all threads: (hit body ids, hit fractions).

    hit=None gives each ray's nearest hit; hit=k gives its k-th hit in Bullet's (unsorted) order.
    """
    uids = np.empty(len(origins), dtype=int)
    frac = np.empty(len(origins))
    extra = {} if hit is None else {"reportHitNumber": hit}
    for k in range(0, len(origins), MAX_BATCH):
        res = p.rayTestBatch(
            origins[k : k + MAX_BATCH],  # (n, 3) float arrays parse faster than lists of lists
            targets[k : k + MAX_BATCH],
            numThreads=0,
            collisionFilterMask=LIDAR_SEES,
            physicsClientId=cid,
            **extra,
        )
        uids[k : k + len(res)] = np.fromiter(map(_UID, res), int, len(res))
        frac[k : k + len(res)] = np.fromiter(map(_FRACTION, res), float, len(res))
    return uids, frac


class Lidar:
    """Scans of all robots in one batch. Rays start range_min out from the lidar_link origin.

    A real LiDAR reports nothing nearer than range_min, so starting there loses nothing, and with
    range_min beyond the housing's 0.035 m radius the ray starts outside the robot's own housing.
    The scan plane moves with the body 0.115 m above the rest of its collision shapes (the
    footprint box), so no beam of the shipped robot can reach its own body, however it tilts. For a
    description whose shapes cross the scan plane, beams whose nearest hit is the robot itself are
    re-cast listing every hit along the beam, and the nearest hit on anything else is kept. A
    robot whose lidar frame is not finite (a blown-up body) reads NaN on every beam (REP-117).

    `clearance` gives a lower bound on each scan origin's distance (n, 3) -> (n,) to anything
    else the beams can meet. For a robot nearer than range_min to something, its beams are also
    cast from the origin out to range_min, and each that meets anything but the robot itself
    there reads -inf (REP-117: too close to measure) instead of whatever lies beyond, or an
    obstacle's far face if the beam starts inside it.
    """

    def __init__(
        self,
        cid: int,
        spec: LidarSpec,
        rng: np.random.Generator,
        clearance: Callable[[np.ndarray], np.ndarray],
    ) -> None:
        self._cid = cid
        self.spec = spec
        self._rng = rng
        self._clearance = clearance
        a = spec.angle_min + spec.angle_increment * np.arange(spec.beams)
        self._dirs = np.column_stack((np.cos(a), np.sin(a), np.zeros_like(a)))
        self.batches = 0  # rayTestBatch calls of the first pass, one per tick (tests check it)

    def scan(
        self, stamp: float, frames: Sequence[tuple[np.ndarray, np.ndarray]], bodies: Sequence[int], names: Sequence[str]
    ) -> tuple[list[LaserScan], list[np.ndarray]]:
        """One scan per robot from its lidar frame (origin, rotation); also the body id each beam hit."""
        s = self.spec
        n, b = len(frames), s.beams
        rot = np.array([r for _, r in frames])
        dirs = (self._dirs @ rot.transpose(0, 2, 1)).reshape(n * b, 3)  # each robot's R d_k
        origins = np.array([o for o, _ in frames])
        origin = np.repeat(origins, b, axis=0)
        start = origin + s.range_min * dirs
        end = origin + s.range_max * dirs
        uids, frac = cast(self._cid, start, end)
        self.batches += 1
        own = np.repeat(np.asarray(bodies), b)
        idx = np.flatnonzero(uids == own)
        if len(idx):
            uids[idx], frac[idx] = self._others(start[idx], end[idx], own[idx])
        dist = s.range_min + frac * (s.range_max - s.range_min)
        ranges = np.where(uids >= 0, dist, np.inf)
        lost = ~(np.isfinite(origins).all(axis=1) & np.isfinite(rot).all(axis=(1, 2)))  # a blown-up body
        close = np.flatnonzero(~(self._clearance(origins) >= s.range_min) & ~lost)  # an unknown clearance is close
        if len(close):
            beams = (close[:, None] * b + np.arange(b)).ravel()
            inner, _ = self._others(origin[beams], start[beams], own[beams])
            ranges[beams[inner >= 0]] = -np.inf
        ranges = s.with_noise(ranges, self._rng)
        ranges.reshape(n, b)[lost] = np.nan  # REP-117: invalid, not "nothing within range_max"
        scans = [
            LaserScan(
                stamp,
                f"{names[i]}/lidar_link",
                s.angle_min,
                s.angle_increment,
                s.range_min,
                s.range_max,
                ranges[i * b : (i + 1) * b].copy(),
            )
            for i in range(n)
        ]
        return scans, [uids[i * b : (i + 1) * b].copy() for i in range(n)]

    def _others(self, start: np.ndarray, end: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit on any body but `own` along each beam, from all its hits (Bullet lists them unsorted)."""
        uid = np.full(len(start), -1)
        frac = np.ones(len(start))
        beams = np.arange(len(start))
        k = 0
        while len(beams):  # a beam without a k-th hit has no later one
            u, f = cast(self._cid, start[beams], end[beams], hit=k)
            better = (u >= 0) & (u != own[beams]) & (f < frac[beams])
            uid[beams[better]], frac[beams[better]] = u[better], f[better]
            beams = beams[u >= 0]
            k += 1
        return uid, frac
