"""The paper's metrics (Eq. 30-36) for N robots, exactly as DESIGN.md defines them, and safety figures."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

TRACK_WEIGHTS = (0.8, 0.2)  # Eq. 34
CONS_WEIGHTS = (0.8, 0.2)  # Eq. 35
OVERALL_WEIGHTS = (0.7, 0.3)  # Eq. 36


@dataclass(frozen=True)
class Series:
    """Per-sample metric series, one value per control tick."""

    mae_dist: np.ndarray
    mae_rad: np.ndarray
    sigma_scale: np.ndarray
    sigma_circ: np.ndarray


@dataclass(frozen=True)
class Metrics:
    """What metrics.json holds (clearance is None where the world has no obstacles)."""

    rmse_dist: float
    rmse_rad: float
    rmse_sigma_scale: float
    rmse_sigma_circ: float
    j_track: float
    j_cons: float
    j_overall: float
    min_robot_distance: float | None
    collisions: int
    min_clearance: float | None
    control_effort: float | None
    chattering: float | None
    success: bool | None = None

    def to_dict(self) -> dict:
        """JSON values: a metric the run cannot give (NaN, where a robot's pose was lost) is None, JSON's null."""
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in asdict(self).items()}


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi]."""
    w = np.remainder(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def _pair_distances(p: np.ndarray) -> np.ndarray:
    """Distances of every pair i < j: (T, N, 2) -> (T, N(N-1)/2)."""
    i, j = np.triu_indices(p.shape[1], k=1)
    return np.linalg.norm(p[:, i] - p[:, j], axis=-1)


def series(poses: np.ndarray, targets: np.ndarray) -> Series:
    """Eq. 30-33 at every sample from actual and desired poses, each (T, N, 3)."""
    poses, targets = np.asarray(poses, dtype=float), np.asarray(targets, dtype=float)
    if poses.shape != targets.shape or poses.ndim != 3 or poses.shape[2] != 3:
        raise ValueError(
            f"metrics: expected poses and targets of one shape (T, N, 3), got {poses.shape}, {targets.shape}"
        )
    e_d = np.linalg.norm(targets[..., :2] - poses[..., :2], axis=-1)  # e_d,i
    e_a = np.abs(_wrap(targets[..., 2] - poses[..., 2]))  # e_a,i
    if poses.shape[1] >= 2:
        d, t = _pair_distances(poses[..., :2]), _pair_distances(targets[..., :2])
        ratio = np.divide(d, t, out=np.full_like(d, np.nan), where=t > 0)  # d_ij / t_ij; none for one target
        sigma_scale = ratio.std(axis=1, ddof=0)  # Eq. 32, population std
    else:
        sigma_scale = np.zeros(poses.shape[0])
    th = poses[..., 2]
    r = np.hypot(np.cos(th).mean(axis=1), np.sin(th).mean(axis=1))
    r = np.clip(r, np.finfo(float).tiny, 1.0)
    sigma_circ = np.sqrt(np.maximum(-2.0 * np.log(r), 0.0))  # Eq. 33
    return Series(e_d.mean(axis=1), e_a.mean(axis=1), sigma_scale, sigma_circ)


def rmse(x: np.ndarray) -> float:
    """sqrt(mean over samples of x(t)^2)."""
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def collision_events(close: np.ndarray, known: np.ndarray | None = None) -> int:
    """Count onsets of contact: a pair counts once per interval in which it stays in contact.

    known (same shape) marks the samples that were measured; an unknown one (a lost pose) keeps the
    pair's last known state, so a gap in the middle of a contact does not count it twice.
    """
    close = np.asarray(close, dtype=bool)
    if close.ndim == 1:
        close = close[:, None]
    if close.shape[0] == 0:
        return 0
    if known is not None:
        rows = np.where(np.asarray(known, dtype=bool).reshape(close.shape), np.arange(len(close))[:, None], 0)
        close = np.take_along_axis(close, np.maximum.accumulate(rows, axis=0), axis=0)
    onsets = close[1:] & ~close[:-1]
    return int(close[0].sum() + onsets.sum())


def compute(
    poses: np.ndarray,
    targets: np.ndarray,
    commands: np.ndarray | None = None,
    robot_radius: float = 0.15,
    clearance: np.ndarray | None = None,
    collisions: int | None = None,
) -> Metrics:
    """All metrics of a run.

    poses, targets: (T, N, 3). commands: (T, N, 3) body twists, for control effort (mean over
    ticks and robots of ||u||^2) and the chattering index (mean over ticks and robots of
    sum_k |u_k(t) - u_k(t-1)|). clearance: (T, N) distance from each robot's footprint to the
    nearest obstacle. collisions: a count measured by the backend (contact points); without it,
    footprint overlaps between robots (centres closer than 2 robot_radius) and with obstacles
    (clearance < 0) are counted as onsets.
    """
    s = series(poses, targets)
    shape = np.shape(poses)
    for name, given, want in (("commands", commands, shape), ("clearance", clearance, shape[:2])):
        if given is not None and np.shape(given) != want:  # a column too many would count as a robot of its own
            raise ValueError(f"metrics: expected {name} of shape {want}, as the poses give, got {np.shape(given)}")
    rd, rr, rs, rc = rmse(s.mae_dist), rmse(s.mae_rad), rmse(s.sigma_scale), rmse(s.sigma_circ)
    j_track = TRACK_WEIGHTS[0] * rd + TRACK_WEIGHTS[1] * rr
    j_cons = CONS_WEIGHTS[0] * rs + CONS_WEIGHTS[1] * rc
    j_overall = OVERALL_WEIGHTS[0] * j_cons + OVERALL_WEIGHTS[1] * j_track
    pair = _pair_distances(np.asarray(poses, dtype=float)[..., :2])
    min_robot = float(pair.min()) if pair.size else None
    min_clear = None
    clear = None if clearance is None else np.asarray(clearance, dtype=float)
    if collisions is None:
        collisions = collision_events(pair < 2 * robot_radius, ~np.isnan(pair)) if pair.size else 0
        if clear is not None:
            collisions += collision_events(clear < 0, ~np.isnan(clear))
    if clear is not None and np.isnan(clear).any():
        min_clear = math.nan  # a lost pose: the run cannot give it, as min_robot_distance and the RMSEs
    elif clear is not None and np.isfinite(clear).any():
        min_clear = float(clear[np.isfinite(clear)].min())
    effort = chatter = None
    if commands is not None and len(commands):
        u = np.asarray(commands, dtype=float)
        effort = float(np.mean(np.sum(u**2, axis=-1)))
        chatter = float(np.mean(np.sum(np.abs(np.diff(u, axis=0)), axis=-1))) if len(u) > 1 else 0.0
    return Metrics(
        rd,
        rr,
        rs,
        rc,
        j_track,
        j_cons,
        j_overall,
        min_robot,
        int(collisions),
        min_clear,
        effort,
        chatter,
    )
