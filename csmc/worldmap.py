"""Signed distances to a scenario map's walls, boxes and cylinders (clearance, start checks)."""

from __future__ import annotations

import math

import numpy as np

from csmc.scenario import MapSpec


class WorldMap:
    """The obstacles of a MapSpec as oriented rectangles and discs, for vectorised distance queries."""

    def __init__(self, spec: MapSpec | None) -> None:
        rects = []
        discs = []
        if spec is not None:
            for w in spec.walls:
                (x0, y0), (x1, y1) = w.start, w.to
                rects.append(
                    (
                        (x0 + x1) / 2,
                        (y0 + y1) / 2,
                        math.hypot(x1 - x0, y1 - y0) / 2,
                        w.thickness / 2,
                        math.atan2(y1 - y0, x1 - x0),
                    )
                )
            for b in spec.boxes:
                rects.append((b.center[0], b.center[1], b.size[0] / 2, b.size[1] / 2, math.radians(b.yaw)))
            discs = [(c.center[0], c.center[1], c.radius) for c in spec.cylinders]
        self.rects = np.array(rects, dtype=float).reshape(-1, 5)
        self.discs = np.array(discs, dtype=float).reshape(-1, 3)

    @property
    def empty(self) -> bool:
        return len(self.rects) == 0 and len(self.discs) == 0

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m) from each point (..., 2) to the nearest obstacle; inf with none."""
        p = np.asarray(points, dtype=float)
        flat = p.reshape(-1, 2)
        best = np.full(len(flat), np.inf)
        if len(self.rects):
            cx, cy, hx, hy, yaw = (self.rects[:, k] for k in range(5))
            dx, dy = flat[:, None, 0] - cx, flat[:, None, 1] - cy
            c, s = np.cos(yaw), np.sin(yaw)
            lx, ly = np.abs(c * dx + s * dy) - hx, np.abs(-s * dx + c * dy) - hy
            outside = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
            inside = np.minimum(np.maximum(lx, ly), 0)
            best = np.minimum(best, (outside + inside).min(axis=1))
        if len(self.discs):
            d = np.hypot(flat[:, None, 0] - self.discs[:, 0], flat[:, None, 1] - self.discs[:, 1]) - self.discs[:, 2]
            best = np.minimum(best, d.min(axis=1))
        return best.reshape(p.shape[:-1])
