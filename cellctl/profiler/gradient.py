"""The thesis's edge detector (Sandnes 2018, section 3.3.5), kept faithfully as the baseline.

3x3 Gaussian (optional), Sobel or Prewitt gradient magnitude on the ordered cloud, the
gradient averaged along each column of the slice ("back to the last sample"), the largest
average on each side of the bead axis as the two edges, and the height as the mean of the
points between the edges inset by a quarter of the width. Its edges can only fall on sample
columns: that is the quantisation this project exists to remove.
"""

from __future__ import annotations

import cv2
import numpy as np

from cellctl.profiler.binning import cross_section
from cellctl.profiler.fill import fill_fields
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile, failed
from cellctl.profiler.segment import segment
from cellctl.profiler.spacing import MIN_SPACING_MM, point_spacing

_KERNELS = {
    "sobel": np.array([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]),
    "prewitt": np.array([[-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]]),
}


def profile_gradient(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    params: ProfilerParams,
    *,
    expected_centre: float,
    y_mm: float,
) -> SliceProfile:
    n_points = int(x.size)

    def fail(reason: str) -> SliceProfile:
        return failed(reason, method="gradient", n_points=n_points, y_mm=y_mm)

    s = point_spacing(x.size, float(x.max() - x.min()), float(y.max() - y.min()))
    if not s >= MIN_SPACING_MM:
        return fail(f"all points share one x position (point spacing {s:.3g} mm; need >= "
                    f"{MIN_SPACING_MM:g} mm): no cross-section to measure")
    # The thesis calibrated the substrate plane once with RANSAC; the per-slice substrate of
    # the fit method is the same correction without the start-up step (and a fair comparison).
    cs = cross_section(x, z, s)
    h = cs.h
    grid, col_x = _rasterise(x, y, h, s)
    if grid.shape[1] < 3:
        return fail(f"too few columns across the slice ({grid.shape[1]}; need >= 3)")
    if float(np.max(grid.mean(axis=0))) < params.min_bead_height_mm:
        return fail(
            f"no bead: the surface is flat within {float(np.max(grid.mean(axis=0))):.2f} mm "
            f"(a bead must rise at least {params.min_bead_height_mm:.2f} mm)"
        )
    work = grid.astype(np.float32)
    if params.gradient.gaussian:
        work = cv2.GaussianBlur(work, (3, 3), 0, borderType=cv2.BORDER_REPLICATE)
    kx = _KERNELS[params.gradient.kernel].astype(np.float32)
    gx = cv2.filter2D(work, -1, kx, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.filter2D(work, -1, kx.T.copy(), borderType=cv2.BORDER_REPLICATE)
    mean_grad = np.hypot(gx, gy).mean(axis=0)
    rel = col_x - expected_centre
    pos = np.nonzero(rel > 0)[0]
    neg = np.nonzero(rel < 0)[0][::-1]  # outward from the axis, so ties go to the inner column
    if pos.size == 0 or neg.size == 0:
        return fail("the bead axis is not inside the slice: no edge on one side")
    right = float(col_x[pos[int(np.argmax(mean_grad[pos]))]])
    left = float(col_x[neg[int(np.argmax(mean_grad[neg]))]])
    width = right - left
    inset = (x >= left + 0.25 * width) & (x <= right - 0.25 * width)
    mean_height = float(h[inset].mean()) if inset.any() else float("nan")
    between = (col_x >= left) & (col_x <= right)
    col_mean = grid.mean(axis=0)
    area = float(np.trapezoid(col_mean[between], col_x[between])) if between.sum() > 1 else 0.0
    seg = segment(cs.profile, cs.sigma, min_bead_height=params.min_bead_height_mm,
                  expected_centre=expected_centre)
    neighbour = None if isinstance(seg, str) else seg.neighbour
    crest_h = 0.0 if isinstance(seg, str) else seg.crest_h
    height = mean_height if np.isfinite(mean_height) else float(col_mean[between].max())
    return SliceProfile(
        ok=True,
        width_mm=width,
        height_mm=height,
        mean_height_mm=height,
        centre_mm=0.5 * (left + right),
        left_edge_mm=left,
        right_edge_mm=right,
        area_mm2=area,
        **fill_fields(neighbour, crest_h, params.fill),
        y_mm=y_mm,
        method="gradient",
        shape=None,
        yaw_deg=0.0,
        residual_mm=None,
        n_points=n_points,
        extra={"kernel": params.gradient.kernel, "gaussian": params.gradient.gaussian},
    )


def _rasterise(
    x: np.ndarray, y: np.ndarray, h: np.ndarray, s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ordered grid (rows along y, columns across) of mean heights; holes filled along rows."""
    x0, y0 = float(x.min()), float(y.min())
    col = np.rint((x - x0) / s).astype(np.int64)
    row = np.rint((y - y0) / s).astype(np.int64)
    ncol, nrow = int(col.max()) + 1, int(row.max()) + 1
    flat = row * ncol + col
    sums = np.bincount(flat, weights=h, minlength=nrow * ncol)
    counts = np.bincount(flat, minlength=nrow * ncol)
    grid = np.full(nrow * ncol, np.nan)
    have = counts > 0
    grid[have] = sums[have] / counts[have]
    grid = grid.reshape(nrow, ncol)
    cols = np.arange(ncol)
    for r in range(nrow):
        row_vals = grid[r]
        ok = np.isfinite(row_vals)
        if not ok.any():
            grid[r] = 0.0
        elif not ok.all():
            grid[r] = np.interp(cols, cols[ok], row_vals[ok])
    return grid, x0 + cols * s
