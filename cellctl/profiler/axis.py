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

_SCREEN = math.tan(math.radians(0.75))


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
    centre: float,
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
    # Screen: the halves' centroids. Ragged coverage makes them too noisy to measure a yaw,
    # but a yaw that matters (over ~1 degree) moves them; below that, none is worth finding.
    xm = x[m]
    w2 = hm * second
    w1 = hm - w2
    s1, s2 = float(w1.sum()), float(w2.sum())
    if s1 <= 0 or s2 <= 0:
        return 0.0
    moved = float(np.dot(w2, xm)) / s2 - float(np.dot(w1, xm)) / s1
    apart = float(np.dot(w2, ym)) / s2 - float(np.dot(w1, ym)) / s1
    if apart <= 0 or abs(moved) < _SCREEN * apart:
        return 0.0
    # One pass of bincounts bins both halves: bin index * 2 + (0 first half, 1 second).
    b = ((xm - lo) * (1.0 / bin_width)).astype(np.intp) * 2 + second
    nb = int(b.max()) + 2 - (int(b.max()) % 2)
    n = np.bincount(b, minlength=nb).reshape(-1, 2)
    sx = np.bincount(b, weights=xm, minlength=nb).reshape(-1, 2)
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
    # second's moved back by d; two steps with the derivative at d = 0 (a chord method). The
    # shift is found on each flank separately: a real yaw moves both flanks alike, while the
    # scatter of samples on a wall (all high or all low) moves one flank only.
    g = (np.interp(xu + half, x2, h2) - np.interp(xu - half, x2, h2)) * (1.0 / bin_width)
    wg = wu * g
    den = float(np.dot(wg, g))
    if den <= 1e-12:
        return 0.0
    # First the cheap test on the whole profile: most slices show no yaw beyond the noise.
    d0 = float(np.dot(wg, hu - np.interp(xu, x2, h2))) / den
    if not abs(d0) > 3.0 * sigma * math.sqrt(2.0 / den):
        return 0.0
    shifts = []
    steep = np.abs(g) > 0.25 * float(np.abs(g).max())
    for side in (xu < centre, xu >= centre):
        # A flank must rise over several bins to locate it: a wall (one or two bins) is
        # placed by its mixed samples alone, too few to tell a yaw from their scatter.
        if np.count_nonzero(steep & side) < 3:
            return 0.0
        wgs, gs = wg[side], g[side]
        den = float(np.dot(wgs, gs))
        if den <= 1e-12:
            return 0.0
        xs, hs_ = xu[side], hu[side]
        d = float(np.dot(wgs, hs_ - np.interp(xs, x2, h2))) / den
        d += float(np.dot(wgs, hs_ - np.interp(xs + d, x2, h2))) / den
        shifts.append((d, den))
    (dl, den_l), (dr, den_r) = shifts
    shift = 0.5 * (dl + dr)
    se_noise = 0.5 * sigma * math.sqrt(2.0 / den_l + 2.0 / den_r)
    se = max(se_noise, 0.5 * abs(dl - dr))
    if not abs(shift) > 3.0 * se:
        return 0.0
    slope = shift / dy
    return slope if math.isfinite(slope) else 0.0
