"""Profile a whole bead cloud: tile it into slices along y and learn the shape across them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cellctl.profiler.learner import ShapeLearner
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile
from cellctl.profiler.slice import DEFAULT_PARAMS, fixed_shape, profile_slice


def tile_slices(points_mm: np.ndarray, slice_mm: float) -> list[tuple[float, np.ndarray]]:
    """Split points into consecutive bands of `slice_mm` along y, from the smallest y.

    Returns (band centre y, points) for every band up to the largest y, empty bands included,
    so a gap in the data shows up as a failed slice instead of silently disappearing.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        return [(0.0, pts.reshape(-1, 3) if pts.size % 3 == 0 else np.empty((0, 3)))]
    finite = np.isfinite(pts).all(axis=1)
    if not finite.any():
        return [(0.0, pts)]
    y = pts[:, 1]
    y0, y1 = float(y[finite].min()), float(y[finite].max())
    count = max(int(np.floor((y1 - y0) / slice_mm)) + 1, 1)
    idx = np.floor((y - y0) / slice_mm)
    idx = np.where(finite, idx, -1).astype(np.int64)
    order = np.argsort(idx, kind="stable")
    sorted_idx = idx[order]
    bands = []
    for k in range(count):
        lo, hi = np.searchsorted(sorted_idx, [k, k + 1])
        bands.append((y0 + (k + 0.5) * slice_mm, pts[order[lo:hi]]))
    return bands


def profile_slices(
    slices: Sequence[tuple[float, np.ndarray]],
    params: ProfilerParams = DEFAULT_PARAMS,
    *,
    neighbour_hint_mm: float | None = None,
) -> list[SliceProfile]:
    """Profile slices of one bead. With `shape: auto`, a first pass learns the family from all
    slices and a second measures each slice against it (offline, so both passes see all)."""
    hint = {"neighbour_hint_mm": neighbour_hint_mm}
    pinned = fixed_shape(params)
    if params.method != "fit" or pinned is not None:
        return [profile_slice(p, params, y_mm=yc, shape=pinned, **hint) for yc, p in slices]
    first = [profile_slice(p, params, y_mm=yc, **hint) for yc, p in slices]
    learner = ShapeLearner(window=max(len(first), 1))
    for prof in first:
        learner.observe(prof)
    shape = learner.shape()
    if shape is None:
        return first
    out: list[SliceProfile] = []
    previous = None
    for yc, p in slices:  # as a printing bead is measured: each slice warm-starts the next
        prof = profile_slice(p, params, y_mm=yc, shape=shape, previous=previous, **hint)
        previous = prof if prof.ok else None
        out.append(prof)
    return out


def profile_cloud(
    points_mm: np.ndarray, params: ProfilerParams = DEFAULT_PARAMS, slice_mm: float | None = None
) -> list[SliceProfile]:
    return profile_slices(tile_slices(points_mm, slice_mm or params.slice_mm), params)
