"""Ray-cast a HeightMap through a pinhole depth camera in a few milliseconds.

A ray of pixel p meets world height z at X_z(p) = X0(p) + z D(p) (horizontal, linear in z),
so its first hit solves z = h(X_z(p)), h the raster's bilinear height; its camera depth is
t = (z - c_z) / w_z. In stages:

1. every pixel: the rays' points on the plane z0 (the raster's lowest height) are a
   homography of the pixel, so one cv2.warpPerspective samples h there for the whole frame.
   Where that height is z0 (the bare substrate, most of a frame) the ray has hit already.
2. the other pixels, gathered into flat float32 arrays: secant steps on g(z) = h(X_z) - z
   sampled by cv2.remap, the first through (z0, h(X_z0)), compacting the set as pixels
   settle, until no pixel moves by 1 um. A first hit has dh/dz < 1 along the ray, so the
   secant slope is clamped below 1 (and above -50): where plain fixed-point iteration
   diverges (slope x off-nadir tangent > 1) the secant still converges.
3. rays stage 2 cannot settle (on a ramp steeper than ~30, a vertical wall in the raster,
   OpenCV's 1/32-cell weights make a staircase whose risers a ray passes between) continue
   on exact float32 bilinear sampling (numpy, 4 gathers); with exact=True every ray does.
4. occlusion: a stretch of d pixels hidden behind a height difference dz obeys
   d <= f tan dz / t, so only pixels near a hit standing that much higher can be hidden
   (a few max-dilations of the hit heights find them: cliffs, not smooth flanks). Those,
   and rays still unsettled, are sampled from their hit up to the top every 0.25 mm of the
   ray's sideways travel (and just under the top); where a sample is inside material the
   crossing above it is bracketed and solved by regula falsi.
A ray is NaN if it points up, meets the raster only off its edge at z0 (a miss: a tall
feature at the very edge of the raster is missed with it), meets NaN cells, or cannot be
settled or bracketed. Known limits: an occluder thinner than the 0.25 mm sample spacing
along the ray (a ray grazing a crest) can be missed; OpenCV's 1/32-cell weights put hits
within ~|grad h| x resolution / 64 of the raster's bilinear surface (exact=True: 1 um).

Measured (tests/test_heightmap_render.py; benchmarks/fake_camera_render.py):
- against closed forms, D405 at 0.12 m: a 7 x 3 mm parabolic bead on a 0.05 mm raster is
  within 21-24 um at its toes (bilinear interpolation rounds the substrate-flank kink over
  a cell), 0.2 um elsewhere, RMS 0.04-1.9 um by how many pixels see the toes; a tilted
  plane within 0.3 um (0.02 um with exact=True).
- against an exact cast of the same raster (ray_depths of HeightMap.z_at, a march down the
  ray where that misses an occluder): the benchmark's 2-layer patch, 0.1 mm raster, 848x480,
  max 0.1 um straight down and 2.2 um tilted 20 deg, RMS < 0.01 um; 120 / 218 pixels are
  hidden behind the second layer's overhanging bead ends, which ray_depths gets wrong.
- speed, that frame: 3.5-4 ms straight down, 4-6 ms tilted (2 cores or 1, median;
  noisy machine); ~160 ms with ray_depths.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from cellctl.physics.heightmap import HeightMap

_COARSE_TOL_MM = 4e-3  # stage 2 stops here: just above OpenCV's 1/32-cell staircase
_EXACT_STEPS = 12  # stage 3 budget (it needs 1-3 after stage 2)
_SLOPE_MIN, _SLOPE_MAX = -50.0, 0.9  # secant slope clamp; a first hit has slope < 1
_OCCLUSION_STEP_MM = 0.25  # occlusion check: a ray moves at most this sideways between samples
_OCCLUSION_SAMPLES_MAX = 24
_BRACKET_STEPS = 40
_MAX_REMAP_COLS = 32000  # cv2.remap refuses maps with a side >= SHRT_MAX (32767)
_NAN = np.float32(np.nan)


class HeightMapRenderer:
    """Depth frames of HeightMaps for one camera (K, size); caches per-pixel ray slopes and
    scratch buffers, so one instance is not for concurrent use from several threads.

    `tol_mm`: a ray has settled when a step moves its hit height less than this.
    `max_iterations`: secant steps before a ray goes to the bracketing search.
    `exact`: sample the raster's exact bilinear surface throughout (~+1 ms a frame) instead
    of OpenCV's 1/32-cell weights (within |grad h| x resolution / 64 of it).
    `occlusion`: look for hits hidden behind a nearer surface (~+1 ms on a bead patch).
    """

    def __init__(self, K: np.ndarray, width: int, height: int, *, tol_mm: float = 1e-3,
                 max_iterations: int = 30, exact: bool = False, occlusion: bool = True) -> None:
        self.K = np.asarray(K, dtype=float)
        self.width, self.height = int(width), int(height)
        self.tol_mm = float(tol_mm)
        self.max_iterations = int(max_iterations)
        self.exact = bool(exact)
        self.occlusion = bool(occlusion)
        self._f_max = float(max(abs(self.K[0, 0]), abs(self.K[1, 1])))
        self._K_inv = np.linalg.inv(self.K)
        cols, rows = np.meshgrid(np.arange(self.width, dtype=float),
                                 np.arange(self.height, dtype=float))
        ki = self._K_inv
        # camera-frame ray (u, v, 1) per unit depth for every pixel (K may be skewed)
        self._u = (ki[0, 0] * cols + ki[0, 1] * rows + ki[0, 2]).astype(np.float32)
        self._v = (ki[1, 0] * cols + ki[1, 1] * rows + ki[1, 2]).astype(np.float32)
        corners = np.array([[0, 0, 1], [self.width - 1, 0, 1], [0, self.height - 1, 1],
                            [self.width - 1, self.height - 1, 1]], float)
        self._corner_rays = corners @ ki.T
        shape = (self.height, self.width)
        self._z = np.empty(shape, np.float32)  # hit height per pixel (mm)
        self._w_z = np.empty(shape, np.float32)
        self._tmp = np.empty(shape, np.float32)
        self._mask = np.empty(shape, np.uint8)
        self._near = np.empty(shape, np.uint8)

    # -- public -------------------------------------------------------------------------------

    def render(self, hm: HeightMap, T_world_camera: np.ndarray, *, out: np.ndarray | None = None,
               z_start_mm: float | None = None) -> np.ndarray:
        """Camera-z depth (metres, float32 (H, W)) of each pixel's first hit on `hm`; NaN
        where there is none (ray up or off the raster, NaN cells, hit behind the camera).

        T_world_camera is in metres (camera x right = columns, y down = rows, z optical axis);
        `hm` is in millimetres. `out`: a float32 (H, W) array to fill and return (the result
        is otherwise a new array). `z_start_mm` overrides the start height (default: the
        lowest height on a grid of ~128 x 128 raster cells; any start finds the same hits,
        a poor one only costs iterations).
        """
        T = np.asarray(T_world_camera, dtype=float)
        R, c = T[:3, :3], 1e3 * T[:3, 3]
        if out is None:
            out = np.empty((self.height, self.width), np.float32)
        heights = hm.heights_mm
        if z_start_mm is None:
            sy, sx = (max(1, n // 128) for n in heights.shape)
            z0 = float(np.nanmin(heights[::sy, ::sx]))
        else:
            z0 = float(z_start_mm)
        if not math.isfinite(z0):
            out.fill(np.nan)
            return out
        res = hm.resolution_mm
        ox, oy = hm.origin_mm
        z = self._z

        # 1. the plane z0 through a homography: pixel -> raster cell coordinates
        P = np.stack([(c[0] - ox) * R[2] + (z0 - c[2]) * R[0],
                      (c[1] - oy) * R[2] + (z0 - c[2]) * R[1],
                      res * R[2]]) @ self._K_inv
        cv2.warpPerspective(heights, P, (self.width, self.height), dst=z,
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        cv2.addWeighted(self._u, R[2, 0], self._v, R[2, 1], R[2, 2], dst=self._w_z)
        all_down = (self._corner_rays @ R[2]).max() < -1e-9  # w_z is linear: corners bound it
        if not all_down:
            np.copyto(z, _NAN, where=self._w_z >= -1e-9)

        # 2-3. pixels off the bare z0 plane
        cv2.absdiff(z, z0, dst=self._tmp)
        cv2.compare(self._tmp, self.tol_mm, cv2.CMP_GT, dst=self._mask)
        moving = np.flatnonzero(_as_bool(self._mask))
        z_top = z0 + self.tol_mm
        if moving.size:
            top, tan_max, stuck = self._solve(moving, heights, R, c, res, ox, oy, z0)
            z_top = max(z_top, top)
            if (self.occlusion or stuck.size) and c[2] > z_top:
                near = (self._occludable(moving, z_top, tan_max, c[2]) if self.occlusion
                        else np.empty(0, np.intp))
                self._first_hits(heights, R, c, res, ox, oy, z0, z_top, tan_max,
                                 np.union1d(near, stuck), stuck)

        # depth along the optical axis, metres; none behind the camera
        cv2.subtract(z, c[2], dst=self._tmp)
        cv2.divide(self._tmp, self._w_z, dst=out, scale=1e-3)
        if not (all_down and c[2] > z_top):  # else no hit can be behind the camera
            cv2.compare(out, 0.0, cv2.CMP_LE, dst=self._mask)
            if cv2.countNonZero(self._mask):
                np.copyto(out, _NAN, where=_as_bool(self._mask))
        return out

    # -- the iteration ------------------------------------------------------------------------

    def _rays(self, idx: np.ndarray, R: np.ndarray, c: np.ndarray, res: float, ox: float,
              oy: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ax, ay, bx, by), float32: pixel idx's ray is at raster cell (a + b z) at height z.
        float32 is enough: ~1e-7 relative on b puts a ray ~25 nm (0.1 mm cells) off."""
        # (Python floats: a numpy float64 scalar would promote the float32 arrays)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        cx, cy, cz = c.tolist()
        u, v = self._u.ravel().take(idx), self._v.ravel().take(idx)
        w_x = u * r00 + v * r01 + r02
        w_y = u * r10 + v * r11 + r12
        per_cell = 1.0 / ((u * r20 + v * r21 + r22) * res)
        bx, by = w_x * per_cell, w_y * per_cell
        return (cx - ox) / res - cz * bx, (cy - oy) / res - cz * by, bx, by

    def _solve(self, idx: np.ndarray, heights: np.ndarray, R: np.ndarray, c: np.ndarray,
               res: float, ox: float, oy: float, z0: float) -> tuple[float, float, np.ndarray]:
        """Solve z = h(X_z) for the flat pixel indices `idx`, writing into self._z (NaN where
        it fails); returns the highest hit (-inf if none), the largest off-nadir tangent among
        the rays and the pixels whose iteration did not settle (on the raster, not NaN)."""
        rays = self._rays(idx, R, c, res, ox, oy)
        tan_max = res * math.sqrt(float(np.max(rays[2] * rays[2] + rays[3] * rays[3])))
        z_flat = self._z.ravel()
        z1 = z_flat[idx]
        # stage 2: OpenCV's interpolation; the previous point is the plane z0 and its height
        z, slope, ok = _secant(rays, z1, np.full_like(z1, np.float32(z0)), z1, None,
                               lambda mx, my: _remap(heights, mx, my),
                               _COARSE_TOL_MM if self.exact else self.tol_mm, self.max_iterations)
        # stage 3: exact bilinear, from stage 2's slope, for every pixel if asked, else for
        # those stage 2 could not settle: on a ramp steeper than ~30 (a vertical wall in the
        # raster) the 1/32-cell staircase has risers a ray can pass between treads
        redo = np.isfinite(z) if self.exact else ~ok & np.isfinite(z)
        if redo.any():
            sub = tuple(r[redo] for r in rays)
            z3, _, ok3 = _secant(sub, z[redo], None, None, slope[redo],
                                 lambda mx, my: _bilinear(heights, mx, my), self.tol_mm,
                                 _EXACT_STEPS)
            z[redo], ok[redo] = z3, ok3
        z_flat[idx] = np.where(ok, z, np.nan)
        top = float(z[ok].max()) if ok.any() else -math.inf
        return top, tan_max, idx[~ok & np.isfinite(z)]

    def _occludable(self, moving: np.ndarray, z_top: float, tan_max: float,
                    c_z: float) -> np.ndarray:
        """Pixels whose hit might lie behind a nearer surface (flat indices).

        A stretch of d pixels hidden behind a height difference dz obeys d <= f tan dz / t:
        so p can be hidden only if some pixel q has a hit higher than p's by more than
        kappa |q - p|, kappa = t_min / (f tan_max) (mm per pixel; the slope x tan > 1
        condition, seen in the image). Tested by max-dilations of the hit heights over
        rings of Chebyshev radius (r_prev, r], each against kappa (r_prev + 1), over the
        bounding box of the iterated pixels: smooth flanks drop out, cliffs stay in."""
        if not (tan_max > 0 and c_z > z_top):
            return np.empty(0, np.intp)
        kappa = (c_z - z_top) / (self._f_max * tan_max)
        h, w = self.height, self.width
        relief = z_top - float(np.nanmin(self._z.ravel()[moving]))
        if not relief > kappa:  # nothing stands high enough to hide even one pixel
            return np.empty(0, np.intp)
        radius = int(math.ceil(relief / kappa)) + 1
        cols = moving % w  # (moving is sorted: its rows are its ends')
        r0, r1 = max(int(moving[0]) // w - radius, 0), min(int(moving[-1]) // w + radius + 1, h)
        c0, c1 = max(int(cols.min()) - radius, 0), min(int(cols.max()) + radius + 1, w)
        z = self._tmp[r0:r1, c0:c1]
        np.copyto(z, self._z[r0:r1, c0:c1])
        cv2.patchNaNs(z, -1e30)  # no hit: never higher
        near = self._near[r0:r1, c0:c1]
        near.fill(0)
        grown = np.empty_like(z)
        prev = 0
        while prev < radius:
            r = min(max(2 * prev, 1), radius)
            cv2.dilate(z, np.ones((2 * r + 1, 2 * r + 1), np.uint8), dst=grown)
            grown -= z
            near |= grown > kappa * (prev + 1)
            prev = r
        near &= z > -1e29
        rr, cc = np.nonzero(near)
        return (rr + r0) * w + (cc + c0)

    def _first_hits(self, heights: np.ndarray, R: np.ndarray, c: np.ndarray, res: float,
                    ox: float, oy: float, z0: float, z_top: float, tan_max: float,
                    idx: np.ndarray, stuck: np.ndarray) -> None:
        """Bracket the first crossing for rays `idx` the iteration may have got wrong: hits
        behind a nearer surface (occlusion) and rays that did not settle (`stuck`, kinks of
        steep walls). Each is sampled at heights spaced so that the ray moves
        <= _OCCLUSION_STEP_MM sideways between samples, from its hit (z0 if stuck) up to
        the top; where a sample is inside the material, the crossing above the highest
        such sample is solved by regula falsi. An occluder thinner than the spacing can be
        missed."""
        z_flat = self._z.ravel()
        z_flat[stuck] = z0  # search their whole range
        z_hit = z_flat[idx]
        known = np.isfinite(z_hit)
        idx, z_hit = idx[known], z_hit[known]
        is_stuck = np.isin(idx, stuck, assume_unique=True) if stuck.size else None
        span = np.maximum(z_top - z_hit, 0.0).astype(np.float32)
        n = int(math.ceil(tan_max * float(span.max(initial=0.0)) / _OCCLUSION_STEP_MM))
        n = min(max(n, 2), _OCCLUSION_SAMPLES_MAX)
        ax, ay, bx, by = self._rays(idx, R, c, res, ox, oy)

        def g(z: np.ndarray, sel: np.ndarray) -> np.ndarray:
            mx, my = ax[sel] + bx[sel] * z, ay[sel] + by[sel] * z
            h = _bilinear(heights, mx, my) if self.exact else _remap(heights, mx, my)
            return h - z  # > 0: the ray is inside the material

        # samples k / n of the way up, and one just under the top (a flat-topped occluder,
        # grazed near its edge, may be inside only there); all at once, top first
        top = 1.0 - 4.0 * self.tol_mm / max(float(span.max(initial=0.0)), 1e-9)
        top = min(max(top, (n - 0.5) / n), 1.0 - 1e-6)
        fractions = np.array([1.0, top] + [k / n for k in range(n - 1, 0, -1)], np.float32)
        z_s = z_hit[None, :] + fractions[1:, None] * span[None, :]
        mx, my = ax[None, :] + bx[None, :] * z_s, ay[None, :] + by[None, :] * z_s
        h = (_bilinear(heights, mx.ravel(), my.ravel()) if self.exact
             else _remap(heights, mx.ravel(), my.ravel())).reshape(z_s.shape)
        inside = h - z_s > self.tol_mm
        found = inside.any(axis=0)
        k_in = np.argmax(inside, axis=0)  # the highest sample inside
        level = np.where(found, fractions[1:][k_in], np.float32(0.0))
        above = fractions[:-1][k_in]  # the sample above it: outside
        redo = level > 0
        if is_stuck is not None:
            redo |= is_stuck  # with nothing inside above, the crossing is in the lowest step
        sel = np.flatnonzero(redo)
        if not sel.size:
            return
        first = level[sel] == 0  # stuck, nothing inside above: the lowest step
        lo = z_hit[sel] + level[sel] * span[sel]  # inside (or on the start plane): g >= 0
        hi = z_hit[sel] + np.where(first, np.float32(1.0 / n), above[sel]) * span[sel]
        g_lo, g_hi = g(lo, sel), g(hi, sel)
        bracketed = (g_lo >= -self.tol_mm) & (g_hi <= self.tol_mm)
        with np.errstate(invalid="ignore", divide="ignore"):
            for _ in range(_BRACKET_STEPS):  # regula falsi, halving the kept end (Illinois)
                z_new = hi - g_hi * (hi - lo) / (g_hi - g_lo)
                z_new = np.where(np.isfinite(z_new), z_new, 0.5 * (lo + hi))
                g_new = g(z_new, sel)
                up = g_new < 0  # the new point is above the surface: it replaces hi
                g_lo = np.where(up, g_lo * 0.5, g_new)
                lo = np.where(up, lo, z_new)
                g_hi = np.where(up, g_new, g_hi * 0.5)
                hi = np.where(up, z_new, hi)
                if not (np.abs(hi - lo) >= self.tol_mm).any():
                    break
        good = bracketed & (np.abs(hi - lo) < self.tol_mm)
        # not bracketed (e.g. a pit below the start plane): an occlusion candidate keeps its
        # hit, a stuck ray is invalid
        fallback = z_hit[sel] if is_stuck is None else np.where(is_stuck[sel], np.nan, z_hit[sel])
        z_flat[idx[sel]] = np.where(good, 0.5 * (lo + hi), fallback)


def _as_bool(mask: np.ndarray) -> np.ndarray:
    """A cv2 mask (0 / 255) as a numpy bool array, in place (0 / 1 bytes: a valid bool)."""
    cv2.bitwise_and(mask, 1, dst=mask)
    return mask.view(bool)


def _secant(rays: tuple[np.ndarray, ...], z: np.ndarray, z_prev: np.ndarray | None,
            f_prev: np.ndarray | None, slope: np.ndarray | None, sample, tol: float,
            steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Secant steps z <- z + (h - z) / (1 - s) for pixels whose rays are at raster cells
    a + b z, rays = (ax, ay, bx, by) (float32). The first step uses `slope` if given, else
    the secant through (z_prev, f_prev). Returns (z, last slope, converged) in the pixels'
    order; a pixel is converged once a step moved it less than `tol`, and finishes
    unconverged on a NaN (off the raster) or after `steps` steps."""
    n = z.size
    z_out, s_out, ok_out = z.copy(), np.zeros(n, np.float32), np.zeros(n, bool)
    ax, ay, bx, by = rays
    pos = np.arange(n)  # the working set's pixels
    live = np.ones(n, bool)
    s = np.zeros(n, np.float32) if slope is None else slope.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(steps):
            f = sample(ax + bx * z, ay + by * z)
            if k > 0 or slope is None:  # NaN (0 / 0) only for pixels already finished
                s = (f - f_prev) / (z - z_prev)
                np.clip(s, _SLOPE_MIN, _SLOPE_MAX, out=s)
            step = np.where(live, (f - z) / (1.0 - s), np.float32(0.0))  # finished stay put
            z_next = z + step
            finished = live & ~(np.abs(step) >= tol)  # NaN finishes, unconverged
            if finished.any():
                at = pos[finished]
                z_out[at], s_out[at] = z_next[finished], s[finished]
                ok_out[at] = np.isfinite(z_next[finished])
                live &= ~finished
            n_live = int(np.count_nonzero(live))
            if n_live == 0:
                break
            if n_live < live.size // 2:  # the tail: iterate on the live pixels only
                keep = np.flatnonzero(live)
                ax, ay, bx, by = ax[keep], ay[keep], bx[keep], by[keep]
                pos, z_next, z, f, s = pos[keep], z_next[keep], z[keep], f[keep], s[keep]
                live = np.ones(n_live, bool)
            z_prev, f_prev, z = z, f, z_next
    np.nan_to_num(s_out, copy=False, nan=0.0)
    return z_out, s_out, ok_out


def _remap(heights: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """cv2.remap at flat coordinate arrays (1/32-cell weights); NaN off the raster. In
    chunks, as remap refuses maps with a side of SHRT_MAX or more."""
    f = np.empty_like(mx)
    for i in range(0, mx.size, _MAX_REMAP_COLS):
        j = min(i + _MAX_REMAP_COLS, mx.size)
        cv2.remap(heights, mx[None, i:j], my[None, i:j], cv2.INTER_LINEAR, dst=f[None, i:j],
                  borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return f


def _bilinear(heights: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Exact float32 bilinear height at cell coordinates; NaN outside [0, n - 1)."""
    ny, nx = heights.shape
    fx, fy = np.floor(mx), np.floor(my)
    ix, iy = fx.astype(np.intp), fy.astype(np.intp)
    inside = ix.view(np.uintp) < nx - 1  # a negative index is huge unsigned: one compare
    inside &= iy.view(np.uintp) < ny - 1
    k = iy * nx
    k += ix
    k *= inside  # off the raster: read cell 0, made NaN below
    flat = heights.ravel()  # the four taps through offset views: no index arithmetic
    h00, h01 = flat.take(k), flat[1:].take(k)
    h10, h11 = flat[nx:].take(k), flat[nx + 1:].take(k)
    ax, ay = mx - fx, my - fy
    h01 -= h00
    h01 *= ax
    h01 += h00  # top edge
    h11 -= h10
    h11 *= ax
    h11 += h10  # bottom edge
    h11 -= h01
    h11 *= ay
    h01 += h11
    h01[~inside] = np.nan
    return h01
