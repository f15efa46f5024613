"""Collapse a slice's scattered points into a robust 1-D cross-section above the substrate.

A slice is 2.5 mm long, so its points are many noisy looks at one cross-section. Binning
across the bead turns N points into a few dozen weighted samples, which is what makes the
model fit cheap whatever the camera resolution. Wild points (flying pixels, glints) are
screened against their bin's median before any mean is taken. The substrate is found on the
bins: the lower envelope (the bead is always above it), fitted as a line across the bead
(slope = tilt across travel, offset = height error). Tilt along travel changes the height by
under 0.05 mm inside a 2.5 mm slice and averages out in the bins.

Written for few numpy calls: at 150 points each call costs more than its arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAD_TO_SIGMA = 1.4826
NOISE_FLOOR_MM = 0.01  # below any depth camera's noise of one point at a bead's distance
# a point this far (or four noise sigmas) below a held substrate is a drop (a gap between the
# beads below), not a slope: at 0.3 mm the flank of a layer-1 bead over the clog scenario's
# clearing blob counted, and that bead was laid 47 % narrow there (41 % with 1 mm, as without)
DROP_MM = 1.0


@dataclass(slots=True)
class Profile1D:
    """Bin samples sorted by x: mean position, mean height above substrate, point count."""

    x: np.ndarray
    h: np.ndarray
    w: np.ndarray
    bin_width: float

    def __len__(self) -> int:
        return int(self.x.size)


@dataclass(slots=True)
class CrossSection:
    profile: Profile1D
    slope: float  # substrate dz/dx
    offset: float  # substrate z at x = 0
    sigma: float  # depth noise of one point, from the substrate bins' scatter
    h: np.ndarray  # per-point height above the substrate
    keep: np.ndarray  # per-point: survived the wild-point screen
    # per point, with a held substrate: lower than it by a gap's depth (DROP_MM, or 4 sigma:
    # a gap between the beads below, a drop the camera smears across, drop_guard.py); else None
    low: np.ndarray | None = None


def cross_section(
    x: np.ndarray,
    z: np.ndarray,
    bin_width: float,
    *,
    clip_sigmas: float = 4.0,
    clip_floor: float = 0.3,
    substrate_z: float | None = None,
    noise_floor: float = 0.0,
) -> CrossSection:
    """Heights above the substrate line, binned across the bead. `substrate_z` fixes the
    line at that height (a bead on the layer below, whose top cannot be seen beside a wall:
    what lies lower is the layers below, and counts as height 0). With it the noise comes
    from bin-mates' differences, at least `noise_floor` (the camera's, measured by the
    calibration where a substrate shows)."""
    x0 = float(x.min())
    b = ((x - x0) * (1.0 / bin_width)).astype(np.intp)
    nb = int(b.max()) + 1
    counts = np.bincount(b, minlength=nb)
    starts = np.cumsum(counts) - counts
    # by bin, then by z within it: one argsort of the bin plus z scaled into [0, 0.5]
    # (lexsort on the two keys costs twice as much; ties in z leave the medians alone)
    z_lo = float(z.min())
    z_span = float(z.max()) - z_lo
    # a span below 1e-9 mm is flat (a subnormal one made 0.5 / span infinite, and 0 * inf NaN:
    # hypothesis found it)
    order = np.argsort(b + (z - z_lo) * (0.5 / z_span)) if z_span > 1e-9 else np.argsort(b)
    med = z[order[np.minimum(starts + counts // 2, b.size - 1)]]
    occ = counts.nonzero()[0]
    m = med[occ]
    k = m.size
    # Median of three neighbouring bins: a bin holding one or two points (common at half
    # the spacing) cannot vouch for itself, so a wild point alone in its bin still goes.
    padded = np.empty(k + 2)
    padded[1:-1] = m
    padded[0], padded[-1] = m[0], m[-1]
    lo, hi = padded[:-2], padded[2:]
    m = np.maximum(np.minimum(lo, hi), np.minimum(np.maximum(lo, hi), m))
    med[occ] = m
    dev = np.abs(z - med[b])
    half = dev.size // 2
    scratch = dev.copy()
    scratch.partition(half)
    sigma_w = MAD_TO_SIGMA * float(scratch[half])
    # A bin straddling a steep wall keeps both its high and low points (they carry the wall's
    # sub-bin position): its tolerance grows by the step to its occupied neighbours. Only
    # isolated spikes go.
    tol = np.full(nb, max(clip_sigmas * 1.5 * sigma_w, clip_floor))
    if k > 1:
        padded[1:-1] = m
        padded[0], padded[-1] = m[0], m[-1]
        step = np.abs(padded[1:] - padded[:-1])  # k + 1 steps, zero at both ends
        tol[occ] += np.maximum(step[:-1], step[1:])
    keep = dev <= tol[b]
    bk = b[keep]
    wt = np.bincount(bk, minlength=nb).astype(float)
    sx = np.bincount(bk, weights=x[keep], minlength=nb)
    sz = np.bincount(bk, weights=z[keep], minlength=nb)
    ok = wt > 0
    wt = wt[ok]
    px, pz = sx[ok] / wt, sz[ok] / wt
    slope, offset, sigma = _substrate_line(px, pz, wt)
    if substrate_z is not None:
        slope, offset = 0.0, float(substrate_z)
        # No substrate line to take the noise from (what lies lower is the layers below, with
        # valleys between their beads: the line's scatter there read 2 mm, CONTROL_STALE in
        # CI). Nor the scatter about the bin medians: in bins of one or two points, or of
        # depth quantised coarser than its noise, over half of it is exactly 0.
        # Neighbouring pixels of a stereo frame share the matcher's window and the depth is
        # quantised (0.1 mm): in 86 % of the cell's layer-1 slices over half the differences
        # were exactly 0, and the noise read the floor, 0.01 mm against the 0.12 mm the same
        # camera shows on layer 0. The fit's robust loss then treated nearly every point
        # as an outlier, slice by slice differently.
        sigma = max(_pair_noise(b, z), noise_floor)
    ph = pz - (slope * px + offset)
    h = z - (slope * x + offset)
    low = None
    if substrate_z is not None:
        low = h < -max(DROP_MM, 4.0 * sigma)
        np.maximum(ph, 0.0, out=ph)
        np.maximum(h, 0.0, out=h)
    prof = Profile1D(x=px, h=ph, w=wt, bin_width=bin_width)
    return CrossSection(profile=prof, slope=slope, offset=offset, sigma=sigma, h=h, keep=keep,
                        low=low)


def _pair_noise(b: np.ndarray, z: np.ndarray) -> float:
    """Noise of one point from the differences between points that share a bin, taken in
    the image's order (which knows nothing of z): a bin of two points is enough. Floored at
    `NOISE_FLOOR_MM` (a depth quantised coarser than its noise makes most differences 0)."""
    o = np.argsort(b, kind="stable")
    bs, zs = b[o], z[o]
    d = np.abs(np.diff(zs)[bs[1:] == bs[:-1]])
    if d.size == 0:
        return NOISE_FLOOR_MM
    half = d.size // 2
    d.partition(half)
    return max(MAD_TO_SIGMA * float(d[half]) / math.sqrt(2.0), NOISE_FLOOR_MM)


def rebin(cs: CrossSection, x: np.ndarray, bin_width: float) -> CrossSection:
    """The same heights binned at new positions (after de-yawing); the substrate and the
    screen are kept, so this costs a few bincounts, not a second cross-section."""
    keep = cs.keep
    xk = x[keep]
    b = ((xk - float(xk.min())) * (1.0 / bin_width)).astype(np.intp)
    wt = np.bincount(b).astype(float)
    sx = np.bincount(b, weights=xk)
    sh = np.bincount(b, weights=cs.h[keep])
    ok = wt > 0
    wt = wt[ok]
    prof = Profile1D(x=sx[ok] / wt, h=sh[ok] / wt, w=wt, bin_width=bin_width)
    return CrossSection(profile=prof, slope=cs.slope, offset=cs.offset, sigma=cs.sigma, h=cs.h,
                        keep=keep, low=cs.low)


def _substrate_line(
    xb: np.ndarray, zb: np.ndarray, wb: np.ndarray, seed_quantile: float = 0.15,
    seed_band: float = 1.0,
) -> tuple[float, float, float]:
    """Weighted line through the bins on the lower envelope.

    Seeded at a low quantile of the bin heights, then iterated: bins clearly above the line,
    and their neighbours, are excluded (a bead's foot rises out of the noise gradually and
    would otherwise tilt the line towards it). Returns slope, offset and the noise of one
    point (the bins' residual scatter times sqrt(count))."""
    n = zb.size
    k = min(int(seed_quantile * n), n - 1)
    scratch = zb.copy()
    scratch.partition(k)
    seed = float(scratch[k])
    sel = np.abs(zb - seed) < seed_band
    sqw = np.sqrt(wb)
    slope, offset, s = 0.0, seed, 1.0
    for _ in range(2):
        slope, offset = weighted_line(xb, zb, wb * sel)
        r = (zb - (slope * xb + offset)) * sqw
        ar = np.abs(r[sel])
        if ar.size == 0:
            break
        half = ar.size // 2
        ar.partition(half)
        s = max(MAD_TO_SIGMA * float(ar[half]), 1e-4)
        new = np.abs(r) < 3.5 * s
        raised = (r > 5.0 * s).nonzero()[0]
        if raised.size:
            new[max(int(raised[0]) - 3, 0) : int(raised[-1]) + 4] = False
        if np.count_nonzero(new) < 2:
            break
        sel = new
    return slope, offset, s


def weighted_line(x: np.ndarray, z: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Least-squares z = slope * x + offset with weights w (zero weights drop a sample)."""
    sw = float(w.sum())
    if sw <= 0:
        return 0.0, float(z.min())
    wx = w * x
    mx = float(wx.sum()) / sw
    mz = float(np.dot(w, z)) / sw
    sxx = float(np.dot(wx, x)) - sw * mx * mx
    if sxx <= 1e-12 * max(sw, 1.0):
        return 0.0, mz
    slope = (float(np.dot(wx, z)) - sw * mx * mz) / sxx
    return slope, mz - slope * mx
