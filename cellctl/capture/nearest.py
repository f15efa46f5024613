"""The nearest of many points in the plane, asked once per slice and per control tick.

A layer of a large part holds 10^5 slices; a linear scan per question (what the layer below
measured here, where the neighbouring bead runs) would grow with the part until it shows in
the frame budget. Points arrive one by one while questions come in between, so a k-d tree
(scipy's) is kept over most of them and rebuilt only when the points added since outgrow a
quarter of it; those few are scanned directly.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

MIN_REBUILD = 256  # a tail this short is scanned, never worth a rebuild


class NearestPoints:
    """Points (x, y) with a value each."""

    def __init__(self) -> None:
        self._xy = np.empty((64, 2))
        self._values = np.empty(64)
        self._n = 0
        self._tree: cKDTree | None = None
        self._built = 0  # the tree holds the first `_built` points

    def __len__(self) -> int:
        return self._n

    def add(self, x: float, y: float, value: float) -> None:
        self.extend(np.array([[x, y]]), np.array([value]))

    def extend(self, xy: np.ndarray, values: np.ndarray) -> None:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        values = np.asarray(values, dtype=float).reshape(-1)
        need = self._n + len(xy)
        if need > len(self._xy):
            size = max(need, 2 * len(self._xy))
            self._xy = np.resize(self._xy, (size, 2))
            self._values = np.resize(self._values, size)
        self._xy[self._n:need] = xy
        self._values[self._n:need] = values
        self._n = need

    def nearest_many(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances and values of the nearest point to each of `xy` (M, 2); inf and NaN
        when there are no points."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if not self._n:
            return np.full(len(xy), np.inf), np.full(len(xy), np.nan)
        d, idx = self._query(xy)
        return d, self._values[idx]

    def nearest(self, x: float, y: float) -> tuple[float, float, np.ndarray] | None:
        """(distance, value, point) of the nearest point, or None when there is none."""
        if not self._n:
            return None
        d, idx = self._query(np.array([[x, y]], float))
        i = int(idx[0])
        return float(d[0]), float(self._values[i]), self._xy[i].copy()

    def _query(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest distance and index for each row of `xy` (there are points): the tree over
        the first `_built`, a scan over the rest."""
        if self._n - self._built > max(MIN_REBUILD, self._built // 4):
            self._tree = cKDTree(self._xy[:self._n].copy())
            self._built = self._n
        d = np.full(len(xy), np.inf)
        idx = np.zeros(len(xy), int)
        if self._tree is not None and self._built:
            d, idx = self._tree.query(xy)
            d, idx = np.asarray(d, float), np.asarray(idx, int)
        if self._n > self._built:
            tail = self._xy[self._built:self._n]
            dt = np.hypot(xy[:, None, 0] - tail[None, :, 0], xy[:, None, 1] - tail[None, :, 1])
            j = np.argmin(dt, axis=1)
            dj = dt[np.arange(len(xy)), j]
            better = dj < d
            d = np.where(better, dj, d)
            idx = np.where(better, self._built + j, idx)
        return d, idx
