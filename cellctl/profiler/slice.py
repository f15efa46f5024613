"""Profile one slice of surface points: the profiler's single entry point for geometry."""

from __future__ import annotations

import numpy as np

from cellctl.profiler.fit_method import profile_fit
from cellctl.profiler.gradient import profile_gradient
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile, failed
from cellctl.profiler.shapes import PRESETS, BeadShape

DEFAULT_PARAMS = ProfilerParams()
_MAX_ABS_MM = 1.0e6  # 1 km: anything larger is not a bead frame in millimetres


def fixed_shape(params: ProfilerParams) -> BeadShape | None:
    """The shape the configuration pins, or None when it is to be learnt ('auto')."""
    return None if params.shape == "auto" else PRESETS[params.shape]


def profile_slice(
    points_mm: np.ndarray,
    params: ProfilerParams = DEFAULT_PARAMS,
    *,
    shape: BeadShape | None = None,
    previous: SliceProfile | None = None,
    expected_centre_mm: float = 0.0,
    neighbour_hint_mm: float | None = None,
    y_mm: float | None = None,
    substrate_z_mm: float | None = None,
    drop_guard_mm: float = 0.0,
) -> SliceProfile:
    """Measure the bead in an (N, 3) array of points in the bead frame, in millimetres.

    `shape` fixes the cross-section family (from a ShapeLearner or the configuration);
    without it the family is fitted freely on this slice alone. `previous`, the last slice of
    the same bead, only warm-starts the fit (beads change slowly over 2.5 mm); the result does
    not depend on it beyond the solver's tolerance. `substrate_z_mm` fixes the surface the
    bead stands on (a bead on the layer below: `fit` only); by default it is the lower
    envelope of the slice. `drop_guard_mm`: how far the camera smears depth across a drop
    below that substrate; the fit leaves the flank that close out (drop_guard.py). Never
    raises on data: a slice without a measurable bead comes back with ok=False and a reason.
    """
    method = params.method
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        return failed(f"points must be an (N, 3) array, got shape {pts.shape}", method=method)
    total = int(pts.shape[0])
    if total and not np.isfinite(pts).all():
        pts = pts[np.isfinite(pts).all(axis=1)]
    n = int(pts.shape[0])
    if n == 0:
        return failed(f"too few valid points (0 of {total}; need >= {params.min_points})",
                      method=method, y_mm=y_mm)
    x, y, z = pts.T  # views; numpy handles the stride at no measurable cost at these sizes
    lo = (float(x.min()), float(y.min()), float(z.min()))
    hi = (float(x.max()), float(y.max()), float(z.max()))
    reach = max(-min(lo), max(hi))
    if reach > _MAX_ABS_MM:
        return failed(f"coordinates reach {reach:.3g} mm: not a bead frame in millimetres",
                      method=method, n_points=n)
    if y_mm is None:
        y_mm = 0.5 * float(lo[1] + hi[1])
    if n < params.min_points:
        return failed(f"too few valid points ({n} of {total}; need >= {params.min_points})",
                      method=method, n_points=n, y_mm=y_mm)
    if method == "gradient":
        return profile_gradient(x, y, z, params, expected_centre=expected_centre_mm, y_mm=y_mm)
    if shape is None:
        shape = fixed_shape(params)
    extent = (lo[0], hi[0], lo[1], hi[1])
    return profile_fit(x, y, z, params, shape=shape, previous=previous, extent=extent,
                       expected_centre=expected_centre_mm, neighbour_hint=neighbour_hint_mm,
                       y_mm=y_mm, substrate_z_mm=substrate_z_mm, drop_guard_mm=drop_guard_mm)
