"""The printed scene as a height raster, and beads painted onto it increment by increment.

A fake camera needs the scene in a form it can ray-cast in milliseconds; a float32 raster of
absolute heights (mm, z up) is that form (cellctl.physics.heightmap_render casts it). Beads are
painted as swept cross-sections: every cell within half a width of the bead's centre-line
polyline takes max(existing, base + height * unit_section(d / half-width)), d the distance to
the closest point of the polyline part, so corners and curves come out as a swept section
and the two ends of a part as rounded caps. Painting is a max, so a bead laid in increments
s0..s1, s1..s2 gives the same raster as painting s0..s2 at once (exactly for a constant
section; with a section that varies along s each segment is evaluated at its own closest
point). Only the window a part can reach (its bounding box grown by half a width) is
touched: a 2.5 mm increment of a 6 x 2 mm bead at 0.1 mm is ~5k cells, ~0.2 ms.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cellctl.physics.beads import unit_section

SurfaceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
Profile = float | Callable[[np.ndarray], np.ndarray]  # constant, or a function of arc length

_CHUNK_SEGMENTS = 32  # segments evaluated together in one window (bounds the temporaries)
_CHUNK_LENGTH_MM = 10.0  # ... and the length they may span, so a long bead keeps small windows
_PIECE_MM = 4.0  # longer segments are split into pieces of at most this


@dataclass
class HeightMap:
    """Absolute world heights (mm) on a regular grid: row index = y, column = x.

    `origin_mm` is the world (x, y) of the centre of cell [0, 0]; cell [i, j] is at
    origin + (j, i) * resolution. NaN cells are unknown (no surface), rays through them miss.
    """

    origin_mm: tuple[float, float]
    resolution_mm: float
    heights_mm: np.ndarray

    def __post_init__(self) -> None:
        # float32 and C-contiguous: what cv2 samples fastest (and the renderer assumes)
        self.heights_mm = np.ascontiguousarray(self.heights_mm, dtype=np.float32)
        if self.heights_mm.ndim != 2 or min(self.heights_mm.shape) < 2:
            raise ValueError(f"heights_mm must be 2-D, at least 2 x 2; got {self.heights_mm.shape}")
        if not self.resolution_mm > 0:
            raise ValueError(f"resolution_mm must be > 0; got {self.resolution_mm}")
        self.origin_mm = (float(self.origin_mm[0]), float(self.origin_mm[1]))

    @staticmethod
    def _axis(lo: float, hi: float, resolution_mm: float) -> int:
        if not hi > lo:
            raise ValueError(f"empty range ({lo}, {hi})")
        return int(round((hi - lo) / resolution_mm)) + 1

    @classmethod
    def empty(cls, x_range_mm: tuple[float, float], y_range_mm: tuple[float, float],
              resolution_mm: float, base_mm: float = 0.0) -> HeightMap:
        """A flat substrate at `base_mm` whose cell centres span the ranges (both ends kept)."""
        nx = cls._axis(*x_range_mm, resolution_mm)
        ny = cls._axis(*y_range_mm, resolution_mm)
        return cls((x_range_mm[0], y_range_mm[0]), resolution_mm,
                   np.full((ny, nx), base_mm, dtype=np.float32))

    @classmethod
    def from_surface(cls, fn: SurfaceFn, x_range_mm: tuple[float, float],
                     y_range_mm: tuple[float, float], resolution_mm: float) -> HeightMap:
        """Rasterise z = fn(x, y) (mm), e.g. cellctl.physics.beads.Surface.z, at the cell centres."""
        hm = cls.empty(x_range_mm, y_range_mm, resolution_mm)
        ny, nx = hm.heights_mm.shape
        x = hm.origin_mm[0] + resolution_mm * np.arange(nx)
        y = hm.origin_mm[1] + resolution_mm * np.arange(ny)
        rows = max(1, 1_000_000 // nx)  # in bands: a large raster need not exist in float64 twice
        for i in range(0, ny, rows):
            gx, gy = np.meshgrid(x, y[i:i + rows])
            hm.heights_mm[i:i + rows] = fn(gx, gy)
        return hm

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights_mm.shape  # type: ignore[return-value]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cell centres, mm."""
        ny, nx = self.heights_mm.shape
        x0, y0 = self.origin_mm
        return (x0, x0 + (nx - 1) * self.resolution_mm, y0, y0 + (ny - 1) * self.resolution_mm)

    def z_at(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Bilinear height (float64) at world points; NaN outside the cell centres' hull.

        The exact counterpart of what the renderer samples, for tests and for ray_depths."""
        x_mm, y_mm = np.broadcast_arrays(np.asarray(x_mm, float), np.asarray(y_mm, float))
        ny, nx = self.heights_mm.shape
        fx = (x_mm - self.origin_mm[0]) / self.resolution_mm
        fy = (y_mm - self.origin_mm[1]) / self.resolution_mm
        inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
        fx, fy = np.where(inside, fx, 0.0), np.where(inside, fy, 0.0)
        ix = np.minimum(np.floor(fx).astype(np.intp), nx - 2)
        iy = np.minimum(np.floor(fy).astype(np.intp), ny - 2)
        ax, ay = fx - ix, fy - iy
        h = self.heights_mm
        top = h[iy, ix] + ax * (h[iy, ix + 1].astype(float) - h[iy, ix])
        bottom = h[iy + 1, ix] + ax * (h[iy + 1, ix + 1].astype(float) - h[iy + 1, ix])
        return np.where(inside, top + ay * (bottom - top), np.nan)


def _profile_at(value: Profile, s: np.ndarray) -> np.ndarray:
    return np.asarray(value(s), float) if callable(value) else np.full(s.shape, float(value))


def _section(shape: str, u: np.ndarray, height: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """height * unit_section; a cap takes its aspect from the bead (as beads.Bead does)."""
    if shape == "cap":
        ratio = np.clip(height / np.maximum(half_width, 1e-9), 1e-3, 1.0)
        return height * unit_section(shape, u, ratio)
    return height * unit_section(shape, u)


def deposit_bead(
    hm: HeightMap,
    polyline_xy_mm: np.ndarray,
    s0_mm: float,
    s1_mm: float,
    base_z_mm: float,
    width_mm: Profile,
    height_mm: Profile,
    shape: str = "parabolic",
) -> tuple[slice, slice]:
    """Paint the part s0..s1 (arc length along the polyline) of a bead onto `hm`, in place.

    Width and height may be callables of arc length (volume varying along the bead); they
    are evaluated at each cell's closest point on the part, and the window is sized for the
    widest of them sampled along the part. Returns the (rows, columns) window touched, so a
    caller can track what changed.
    """
    pts = np.asarray(polyline_xy_mm, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        raise ValueError("the polyline needs at least two points")
    unit_section(shape, np.zeros(1))  # refuse an unknown shape before touching anything
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s_node = np.concatenate([[0.0], np.cumsum(length)])
    s0, s1 = max(float(s0_mm), 0.0), min(float(s1_mm), float(s_node[-1]))
    nothing = (slice(0, 0), slice(0, 0))
    if not s1 > s0:
        return nothing

    # the part's segments, clipped to s0..s1 (zero-length ones dropped)
    keep = (s_node[1:] > s0) & (s_node[:-1] < s1) & (length > 0)
    idx = np.flatnonzero(keep)
    a_s = np.maximum(s_node[idx], s0)
    b_s = np.minimum(s_node[idx + 1], s1)
    d_unit = seg[idx] / length[idx, None]
    # long segments in pieces: small windows for diagonal ones, small float32 coordinates
    pieces = np.maximum(np.ceil((b_s - a_s) / _PIECE_MM), 1).astype(int)
    k = np.repeat(np.arange(len(idx)), pieces)
    j = np.arange(len(k)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    a_s, b_s = (a_s[k] + (b_s - a_s)[k] * j / pieces[k],
                a_s[k] + (b_s - a_s)[k] * (j + 1) / pieces[k])
    idx, d_unit = idx[k], d_unit[k]
    a = pts[idx] + (a_s - s_node[idx])[:, None] * d_unit
    b = pts[idx] + (b_s - s_node[idx])[:, None] * d_unit

    probe = np.concatenate([np.linspace(s0, s1, 65), a_s, b_s])
    half_max = 0.5 * float(np.max(_profile_at(width_mm, probe)))
    if not half_max > 0:
        return nothing
    varying = callable(width_mm) or callable(height_mm)

    ny, nx = hm.heights_mm.shape
    res = hm.resolution_mm
    ox, oy = hm.origin_mm
    r_lo, r_hi, c_lo, c_hi = ny, 0, nx, 0
    start = 0
    while start < len(idx):  # chunks of consecutive segments, each in its own window
        stop = start + 1
        while (stop < len(idx) and stop - start < _CHUNK_SEGMENTS
               and b_s[stop] - a_s[start] <= _CHUNK_LENGTH_MM):
            stop += 1
        ca, cb, cs = a[start:stop], b[start:stop], a_s[start:stop]
        lo = np.minimum(ca.min(0), cb.min(0)) - half_max
        hi = np.maximum(ca.max(0), cb.max(0)) + half_max
        c0 = max(int(math.floor((lo[0] - ox) / res)), 0)
        c1 = min(int(math.ceil((hi[0] - ox) / res)) + 1, nx)
        r0 = max(int(math.floor((lo[1] - oy) / res)), 0)
        r1 = min(int(math.ceil((hi[1] - oy) / res)) + 1, ny)
        start = stop
        if c1 <= c0 or r1 <= r0:
            continue
        # Squared distance to each segment from separable terms (|p - a|^2 - 2 t (p - a).d
        # + t^2 |d|^2): ~10 operations per cell x segment, in float32 relative to the window
        # (15 nm worst case, half the time of float64).
        f32 = np.float32
        wx0, wy0 = ox + c0 * res, oy + r0 * res
        px = ((res * np.arange(c1 - c0, dtype=f32))[None, None, :]
              - (ca[:, 0] - wx0).astype(f32)[:, None, None])
        py = ((res * np.arange(r1 - r0, dtype=f32))[None, :, None]
              - (ca[:, 1] - wy0).astype(f32)[:, None, None])
        dx = (cb - ca)[:, 0, None, None].astype(f32)
        dy = (cb - ca)[:, 1, None, None].astype(f32)
        seg_len2 = dx * dx + dy * dy
        dot = px * dx + py * dy
        d2 = px * px + py * py
        t = np.multiply(dot, f32(1.0) / seg_len2)
        np.clip(t, f32(0.0), f32(1.0), out=t)  # the closest point of each segment
        dot *= f32(2.0)
        dot -= t * seg_len2
        dot *= t
        d2 -= dot
        if varying:  # width and height at the closest point's arc length
            seg_len = np.sqrt(seg_len2[:, 0, 0].astype(float))
            best, s_k = d2[0], cs[0] + t[0].astype(float) * seg_len[0]
            for j in range(1, len(ca)):  # a loop: argmin along the first axis is slow
                closer = d2[j] < best
                best = np.where(closer, d2[j], best)
                s_k = np.where(closer, cs[j] + t[j].astype(float) * seg_len[j], s_k)
            dist = np.sqrt(np.maximum(best, 0.0), dtype=float)
            half = 0.5 * _profile_at(width_mm, s_k)
            hgt = _profile_at(height_mm, s_k)
        else:
            dist = np.sqrt(np.maximum(d2.min(axis=0), 0.0), dtype=float)
            half = np.float64(0.5 * float(width_mm))
            hgt = np.float64(height_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(dist < half, _section(shape, dist / half, hgt, half), -np.inf)
        inside = np.isfinite(z)
        if not inside.any():
            continue
        window = hm.heights_mm[r0:r1, c0:c1]
        window[inside] = np.fmax(window[inside], base_z_mm + z[inside])
        r_lo, r_hi, c_lo, c_hi = min(r_lo, r0), max(r_hi, r1), min(c_lo, c0), max(c_hi, c1)
    if r_hi <= r_lo:
        return nothing
    return slice(r_lo, r_hi), slice(c_lo, c_hi)
