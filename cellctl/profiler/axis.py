"""Bead axis direction inside a slice (the bead running at an angle to the frame's y).

A bead a few degrees off the travel direction smears a sampled edge across the slice's
2.5 mm and widens the bead seen along x by 1/cos(yaw). The slice is split into its first and
second half along y, each half binned into a profile across the bead, and the shift between
the two profiles found by least squares (the second profile interpolated at the first's
positions and slid until they agree). Comparing profiles at their own sample positions makes
the estimate indifferent to which samples each half happens to hold: with a sampling grid
turned against the bead, rows are ragged and row centroids wander far more than the bead.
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
    ceiling: float,
    bin_width: float,
    sigma: float,
) -> float:
    """dx/dy of the bead axis; 0 unless it differs from 0 by three standard errors."""
    lo = left - 2.0 * bin_width
    m = keep & (x >= lo) & (x <= right + 2.0 * bin_width)
    ym = y[m]
    if ym.size < 12:
        return 0.0
    hm = np.minimum(h[m], ceiling)  # a wild point above the crest cannot pull
    y_mid = 0.5 * (float(ym.min()) + float(ym.max()))
    second = ym >= y_mid
    # One pass of bincounts bins both halves: bin index * 2 + (0 first half, 1 second).
    b = ((x[m] - lo) * (1.0 / bin_width)).astype(np.intp) * 2 + second
    nb = int(b.max()) + 2 - (int(b.max()) % 2)
    n = np.bincount(b, minlength=nb).reshape(-1, 2)
    sx = np.bincount(b, weights=x[m], minlength=nb).reshape(-1, 2)
    sh = np.bincount(b, weights=hm, minlength=nb).reshape(-1, 2)
    sy = np.bincount(b, weights=ym, minlength=nb).reshape(-1, 2)
    f, s = n[:, 0] > 0, n[:, 1] > 0
    if np.count_nonzero(f) < 4 or np.count_nonzero(s) < 4:
        return 0.0
    n1, n2 = n[f, 0], n[s, 1]
    x1, h1 = sx[f, 0] / n1, sh[f, 0] / n1
    x2, h2 = sx[s, 1] / n2, sh[s, 1] / n2
    dy = float(sy[s, 1].sum()) / float(n2.sum()) - float(sy[f, 0].sum()) / float(n1.sum())
    half = 0.5 * bin_width  # derivative over a bin: bins split by jitter can sit very close
    use = (x1 > x2[0] + half) & (x1 < x2[-1] - half) & (h1 > threshold)
    if np.count_nonzero(use) < 4 or dy <= 0:
        return 0.0
    xu, hu, wu = x1[use], h1[use], n1[use]
    # Gauss-Newton on the shift d with r = h1(x) - h2(x + d): the first half's profile is the
    # second's moved back by d. Two steps with the derivative at d = 0 (a chord method).
    g = (np.interp(xu + half, x2, h2) - np.interp(xu - half, x2, h2)) * (1.0 / bin_width)
    wg = wu * g
    den = float(np.dot(wg, g))
    if den <= 1e-12:
        return 0.0
    shift = float(np.dot(wg, hu - np.interp(xu, x2, h2))) / den
    se = sigma * math.sqrt(2.0 / den) / dy  # both halves' bin means carry the noise
    if not abs(shift / dy) > 2.0 * se:
        return 0.0  # no yaw worth the cost of looking closer
    shift += float(np.dot(wg, hu - np.interp(xu + shift, x2, h2))) / den
    slope = shift / dy
    if not abs(slope) > 3.0 * se:
        return 0.0
    return slope if math.isfinite(slope) else 0.0
