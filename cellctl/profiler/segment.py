"""Find the bead in a cross-section profile: its crest, rough extent, and its neighbour.

"This bead" is the raised region whose crest is nearest the bead axis (x = 0 in the bead
frame, or a caller's hint). The neighbour is the nearest other crest. Between them, the
lowest point of the surface (located to sub-bin precision on the second derivative, as the
thesis proposed with the LoG) decides the fill state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.profiler.binning import Profile1D

_SMOOTH = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0  # binomial ~ Gaussian, sigma = 1 bin


@dataclass(slots=True)
class Neighbour:
    side: int  # -1: left (smaller x), +1: right
    crest_x: float
    crest_h: float
    valley_x: float
    valley_h: float
    touching: bool  # the surface between the crests never returns to the substrate


@dataclass(slots=True)
class Segmentation:
    crest_x: float
    crest_h: float
    rough_left: float  # outermost positions still clearly above the substrate
    rough_right: float
    window_left: float  # x-range of samples that belong to this bead (fit window)
    window_right: float
    threshold: float
    neighbour: Neighbour | None


def smooth(h: np.ndarray) -> np.ndarray:
    if h.size < 5:
        return h.copy()
    padded = np.empty(h.size + 4)
    padded[2:-2] = h
    padded[:2], padded[-2:] = h[0], h[-1]
    return np.convolve(padded, _SMOOTH, mode="valid")


def find_peaks(h: np.ndarray, min_height: float, min_prominence: float) -> list[int]:
    """Indices of crests at least `min_height` high that stand `min_prominence` above the col
    separating them from any higher crest (topographic prominence)."""
    # Candidates: the highest point within three bins either side (noise on a crest makes many
    # tiny local maxima; this keeps one per crest).
    pad = np.full(h.size + 6, -np.inf)
    pad[3:-3] = h
    local = np.maximum(np.maximum(pad[:-6], pad[1:-5]), pad[2:-4])
    np.maximum(local, pad[4:-2], out=local)
    np.maximum(local, pad[5:-1], out=local)
    np.maximum(local, pad[6:], out=local)
    cand = ((h > local) & (h >= min_height)).nonzero()[0]
    if cand.size == 0:
        return []
    order = cand[np.argsort(-h[cand], kind="stable")].tolist()
    kept: list[int] = []
    higher: list[int] = []  # candidates already visited (all at least as high)
    for i in order:
        hi = float(h[i])
        left = [j for j in higher if j < i]
        right = [j for j in higher if j > i]
        col_left = float(h[max(left) : i + 1].min()) if left else float(h[: i + 1].min())
        col_right = float(h[i : min(right) + 1].min()) if right else float(h[i:].min())
        # the higher of the two cols; a side with no higher crest runs to the slice's end
        if hi - max(col_left, col_right) >= min_prominence:
            kept.append(i)
        higher.append(i)
    return sorted(kept)


def _crest(
    x: np.ndarray, hs: np.ndarray, i: int, tol: float
) -> tuple[int, float, float, int, int]:
    """A crest is a point, or the middle of a flat top (a box-like bead, a plateau).
    Returns its index, position and height, and the index range of the top."""
    top = float(hs[i]) - tol
    vals = hs.tolist()
    lo = i
    while lo > 0 and vals[lo - 1] >= top:
        lo -= 1
    hi = i
    while hi < len(vals) - 1 and vals[hi + 1] >= top:
        hi += 1
    if hi - lo >= 3:
        mid = (lo + hi) // 2
        return mid, 0.5 * float(x[lo] + x[hi]), float(max(vals[lo : hi + 1])), lo, hi
    cx, ch = _vertex(x, hs, i)
    return i, cx, ch, lo, hi


def _vertex(x: np.ndarray, h: np.ndarray, i: int) -> tuple[float, float]:
    """Sub-bin extremum: vertex of the parabola through bins i-1, i, i+1 (clamped to them)."""
    if i <= 0 or i >= x.size - 1:
        return float(x[i]), float(h[i])
    x0, x1, x2 = x[i - 1], x[i], x[i + 1]
    h0, h1, h2 = h[i - 1], h[i], h[i + 1]
    # Fit h = A (x-x1)^2 + B (x-x1) + C through three points.
    d0, d2 = float(x0 - x1), float(x2 - x1)
    e0, e2 = float(h0 - h1), float(h2 - h1)
    den = d0 * d2 * (d0 - d2)
    if den == 0:
        return float(x1), float(h1)
    A = (e0 * d2 - e2 * d0) / den
    B = (e2 * d0 * d0 - e0 * d2 * d2) / den
    if A == 0:
        return float(x1), float(h1)
    dx = min(max(-B / (2 * A), d0), d2)
    return float(x1) + dx, float(h1) + B * dx + A * dx * dx


def segment(
    prof: Profile1D,
    sigma: float,
    *,
    min_bead_height: float,
    expected_centre: float = 0.0,
    neighbour_hint: float | None = None,
) -> Segmentation | str:
    """Locate this bead and its neighbour; a string return is the reason there is no bead."""
    x, h = prof.x, prof.h
    n = x.size
    if n < 5:
        return f"too few distinct positions across the slice ({n}; need >= 5)"
    hs = smooth(h)
    hmax = float(hs.max())
    if hmax < min_bead_height:
        return (
            f"no bead: the surface is flat within {hmax:.2f} mm "
            f"(a bead must rise at least {min_bead_height:.2f} mm)"
        )
    sigma_bin = sigma / math.sqrt(max(float(prof.w.sum()) / prof.w.size, 1.0))
    # A hint on (or within two bins of) this bead's own axis says nothing about a side
    # neighbour: it is ignored, as is one whose neighbour cannot be found.
    hinted = None
    if neighbour_hint is not None and abs(neighbour_hint - expected_centre) > 2 * prof.bin_width:
        hinted = _hinted(x, h, hs, expected_centre, neighbour_hint, sigma_bin, sigma)
    if hinted is not None:
        primary, crest_x, crest_h, threshold, neighbour = hinted
        if crest_h < min_bead_height:
            # the neighbour stands high beside an axis with nothing on it (the bead not laid
            # there, or laid elsewhere): the 2 mm fit window then held only the bare layer
            # below, and a fit of no height through it was taken for a 0.5 mm bead
            return (f"no bead on the axis: within half a pitch of it the surface rises "
                    f"{max(crest_h, 0.0):.2f} mm (a bead must rise at least "
                    f"{min_bead_height:.2f} mm); the neighbour's crest beside it is not "
                    f"this bead")
    else:
        prominence = max(3.0 * sigma_bin, 0.04 * hmax, 0.5 * min_bead_height)
        peaks = np.array(find_peaks(hs, min_bead_height, prominence), dtype=np.intp)
        if peaks.size == 0:
            peaks = np.array([int(np.argmax(hs))])
        # This bead is the substantial crest nearest the axis: a bump on a flank (a wild
        # cluster, a drip) is not a bead just because it happens to sit nearer.
        tall = peaks[hs[peaks] >= 0.5 * float(hs[peaks].max())]
        primary = int(tall[np.argmin(np.abs(x[tall] - expected_centre))])
        primary, crest_x, crest_h, top_lo, top_hi = _crest(
            x, hs, primary, max(4.0 * sigma_bin, 0.05 * float(hs[primary])))
        peaks = peaks[(peaks < top_lo) | (peaks > top_hi)]
        threshold = _threshold(sigma_bin, crest_h, sigma)
        neighbour = _find_neighbour(x, h, hs, peaks, primary, crest_h, threshold)
    # Rough extent: walk out from the crest while clearly above the substrate, stopping at a
    # touching neighbour's valley.
    stop_left, stop_right = 0, n - 1
    if neighbour is not None:
        v = int(np.searchsorted(x, neighbour.valley_x))
        if neighbour.side < 0:
            stop_left = min(max(v, 0), primary)
        else:
            stop_right = max(min(v, n - 1), primary)
    above = (hs > threshold).tolist()
    left = primary
    while left > stop_left and above[left - 1]:
        left -= 1
    right = primary
    while right < stop_right and above[right + 1]:
        right += 1
    rough_left, rough_right = float(x[left]), float(x[right])
    extent = max(rough_right - rough_left, prof.bin_width)
    margin = max(0.35 * extent, 4.0 * prof.bin_width)
    window_left, window_right = rough_left - margin, rough_right + margin
    if neighbour is not None:
        cut = neighbour.valley_x
        if neighbour.touching and neighbour.valley_h >= 0.9 * crest_h:
            # No groove left (overfill): this bead's own flank on that side is buried under
            # the plateau; fit only what is visible, the free flank and a little past the crest.
            free = crest_x - rough_left if neighbour.side > 0 else rough_right - crest_x
            cut = crest_x + neighbour.side * 0.6 * free
        if neighbour.side < 0:
            window_left = max(window_left, cut)
        else:
            window_right = min(window_right, cut)
    return Segmentation(
        crest_x=crest_x,
        crest_h=crest_h,
        rough_left=rough_left,
        rough_right=rough_right,
        window_left=window_left,
        window_right=window_right,
        threshold=threshold,
        neighbour=neighbour,
    )


def _threshold(sigma_bin: float, crest_h: float, sigma: float) -> float:
    """Height above which a bin is clearly bead, not substrate noise."""
    return max(4.0 * sigma_bin, 0.06 * crest_h, 0.5 * sigma)


def _hinted(
    x: np.ndarray, h: np.ndarray, hs: np.ndarray, axis: float, hint: float, sigma_bin: float,
    sigma: float,
) -> tuple[int, float, float, float, Neighbour | None] | None:
    """With the neighbour's expected centre known (the daemon has it from the job), each crest
    is the highest point within half a pitch of its own bead's axis, even where no groove is
    left to separate them: a plateau or a ridge between the beads is still judged."""
    r = 0.5 * abs(hint - axis)
    own = np.flatnonzero(np.abs(x - axis) <= r)
    other = np.flatnonzero(np.abs(x - hint) <= r)
    if own.size < 2:
        return None
    primary = int(own[np.argmax(hs[own])])
    crest_x, crest_h = _vertex(x, hs, primary)
    threshold = _threshold(sigma_bin, crest_h, sigma)
    if other.size == 0:
        return primary, crest_x, crest_h, threshold, None
    j = int(other[np.argmax(hs[other])])
    if hs[j] < 0.3 * crest_h:
        return primary, crest_x, crest_h, threshold, None
    return primary, crest_x, crest_h, threshold, _between(x, h, hs, primary, j, crest_h, threshold)


def _find_neighbour(
    x: np.ndarray,
    h: np.ndarray,
    hs: np.ndarray,
    peaks: np.ndarray,
    primary: int,
    crest_h: float,
    threshold: float,
) -> Neighbour | None:
    others = [int(p) for p in peaks if hs[p] >= 0.3 * crest_h]
    if not others:
        return None
    other = min(others, key=lambda p: abs(x[p] - x[primary]))
    return _between(x, h, hs, primary, other, crest_h, threshold)


def _between(
    x: np.ndarray, h: np.ndarray, hs: np.ndarray, primary: int, other: int, crest_h: float,
    threshold: float,
) -> Neighbour:
    lo, hi = sorted((primary, other))
    j = lo + _middle_of_lowest(hs[lo : hi + 1])
    valley_x, valley_h = _valley(x, h, hs, j, lo, hi)
    ncx, nch = _vertex(x, hs, other)
    return Neighbour(
        side=1 if other > primary else -1,
        crest_x=ncx,
        crest_h=nch,
        valley_x=valley_x,
        valley_h=valley_h,
        touching=valley_h > threshold,
    )


def _middle_of_lowest(hs: np.ndarray) -> int:
    """Index of the lowest bin; of several equally low ones, the middle one. A gap over the
    layer below is a run of bins clipped to exactly 0, and argmin's first-of-ties put its
    valley at the left end: next to this bead's own foot when the neighbour lay to its right,
    which cut the fit window at that foot, and next to the neighbour's foot when it lay to its
    left. Layer-1 widths then depended on which way the bead ran (+0.06 to +0.10 mm against
    -0.03 to -0.09 mm per bead, through the stereo camera)."""
    ties = np.flatnonzero(hs == hs.min())
    return int(ties[ties.size // 2])


def _nearest_of_extreme(v: np.ndarray, at: int, *, largest: bool) -> int:
    """Index of v's largest (or smallest) value; of ties, the one nearest `at`, so a flat
    stretch leaves the valley where it was instead of moving it to the stretch's left end."""
    ties = np.flatnonzero(v == (v.max() if largest else v.min()))
    return int(ties[np.argmin(np.abs(ties - at))])


def _valley(
    x: np.ndarray, h: np.ndarray, hs: np.ndarray, j: int, lo: int, hi: int
) -> tuple[float, float]:
    """Groove bottom between two crests: the second-derivative (LoG) peak near the smoothed
    minimum locates it; its height is read from the unsmoothed bins there, because smoothing
    fills narrow grooves (the thesis's complaint about its camera, section 5.1)."""
    if hi - lo >= 4:
        curv = np.zeros_like(hs)
        curv[1:-1] = hs[:-2] - 2 * hs[1:-1] + hs[2:]
        a, b = max(lo + 1, j - 2), min(hi - 1, j + 2)
        j = a + _nearest_of_extreme(curv[a : b + 1], j - a, largest=True)
        # the minimum of the raw bins around the curvature peak
        a, b = max(lo, j - 1), min(hi, j + 1)
        j = a + _nearest_of_extreme(h[a : b + 1], j - a, largest=False)
    vx, vh = _vertex(x, h, j)
    vh = max(min(vh, float(h[j])), float(h[max(lo, j - 1) : min(hi, j + 1) + 1].min()))
    # Only a deep groove is a sharp V; near the top a groove is rounded (filled), and lines
    # through its flanks would cross below it.
    v = _v_bottom(x, h, j, lo, hi) if vh < 0.5 * min(float(h[lo]), float(h[hi])) else None
    if v is not None and v[1] < vh:
        return v
    return vx, vh


def _v_bottom(x: np.ndarray, h: np.ndarray, j: int, lo: int, hi: int) -> tuple[float, float] | None:
    """Bottom of a V-shaped groove that falls between two samples: where lines through the
    two flanks cross. The sampled minimum of a sharp groove sits up to a slope times half a
    spacing above it (a deep underfill would read as a shallow one)."""
    best = None
    for split in (j, j + 1):  # bin j on the left flank, or on the right one
        left = list(range(max(lo, split - 3), split))
        right = list(range(split, min(hi, split + 2) + 1))
        if len(left) < 2 or len(right) < 2:
            continue
        sl, il = _line(x[left], h[left])
        sr, ir = _line(x[right], h[right])
        if not (sl < -0.3 and sr > 0.3):  # a clear V: falling into the groove, rising out
            continue
        xv = (ir - il) / (sl - sr)
        if not (x[left[-1]] <= xv <= x[right[0]]):
            continue
        hv = sl * xv + il
        if best is None or hv < best[1]:
            best = (float(xv), float(hv))
    return best


def _line(x: np.ndarray, h: np.ndarray) -> tuple[float, float]:
    mx, mh = float(x.mean()), float(h.mean())
    dx = x - mx
    den = float(np.dot(dx, dx))
    slope = float(np.dot(dx, h - mh)) / den if den > 0 else 0.0
    return slope, mh - slope * mx
