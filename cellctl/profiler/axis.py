"""Bead axis direction inside a slice (yaw between the bead and the sampling grid).

A few degrees of yaw smear a sampled edge across the slice's 2.5 mm and widen the bead seen
along x by 1/cos(yaw). Each row of the slice gives the bead's centroid; a line through them
is the axis.
"""

from __future__ import annotations

import math

import numpy as np


def axis_slope(
    x: np.ndarray,
    y: np.ndarray,
    h: np.ndarray,
    keep: np.ndarray,
    *,
    left: float,
    right: float,
    threshold: float,
    row_pitch: float,
) -> float:
    """dx/dy of the bead axis from the height-weighted centroid of each row; 0 when the slice
    has fewer than three rows."""
    m = (x >= left) & (x <= right) & (h > threshold) & keep
    ym = y[m]
    if ym.size < 6:
        return 0.0
    hm = h[m]
    row = ((ym - float(ym.min())) * (1.0 / row_pitch) + 0.5).astype(np.intp)
    sw = np.bincount(row, weights=hm)
    if sw.size < 3:
        return 0.0
    sx = np.bincount(row, weights=hm * x[m])
    sy = np.bincount(row, weights=hm * ym)
    ok = sw > 0.25 * float(sw.max())
    if np.count_nonzero(ok) < 3:
        return 0.0
    wt = sw[ok]
    cx, cy = sx[ok] / wt, sy[ok] / wt
    tw = float(wt.sum())
    my = float(np.dot(wt, cy)) / tw
    mx = float(np.dot(wt, cx)) / tw
    dy = cy - my
    den = float(np.dot(wt * dy, dy))
    if den <= 1e-12:
        return 0.0
    slope = float(np.dot(wt * dy, cx - mx)) / den
    # Only a significant slope is applied: on a noisy slice of few rows, a slope that is
    # noise would smear the edges it is meant to sharpen.
    n = int(wt.size)
    if n > 2:
        resid = cx - mx - slope * dy
        var = float(np.dot(wt * resid, resid)) / tw * n / (n - 2)
        se = math.sqrt(var * tw / den) if den > 0 else math.inf
        if not abs(slope) > 3.0 * se:
            return 0.0
    return slope if math.isfinite(slope) else 0.0
