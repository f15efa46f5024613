"""The infrared image one imager of a passive stereo camera takes of a HeightMap scene.

A D405 has no projector: its matcher finds correspondences in the texture of the surface
under ambient light. So each pixel's brightness here is a property of the world point it
sees, never of the pixel: the same point looks the same in both imagers (up to noise),
which is what makes block matching work, and where a point is hidden from one imager the
other sees something unrelated, which is what makes occlusion holes.

    I = 255 * exposure * albedo(x, y) * (ambient + (1 - ambient) * max(n . l, 0)) + noise

- albedo: a speckle texture fixed to world (x, y) (`WorldTexture`): a tile of Gaussian
  noise blurred to a feature size (FWHM `feature_mm`) plus a coarser mottle at 4x, wrapped
  over the world (period 256 features: far beyond any disparity search). A function of
  (x, y), as if printed from above: on a steep flank it stretches, as paint laid on would.
- shading: Lambertian, the light at the camera (a point source at `light_mm`; ambient light
  from the camera's side is the D405's working condition), n from the height raster's
  gradient at the point (one cell ahead in x and y) so both views shade alike;
  no 1/r^2 falloff (under 3 % across a bead at 10 cm).
- noise: additive, given by the caller (grey levels), then rounded and clipped to uint8.
Pixels without a surface (NaN depth) are black.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cellctl.physics.heightmap import HeightMap

AMBIENT = 0.25  # share of the light that does not depend on the normal (inter-reflections)
EXPOSURE = 1.0  # a flat surface of mean albedo reads ~128 grey: little saturates
CONTRAST = 0.22  # albedo RMS around its mean 0.5 (fine speckle and mottle together)
OPTICS_BLUR_PX = 0.7  # the lens's blur and the pixel's area, as a Gaussian (sigma, px)
_TILE = 1024  # texture cells per tile side, 4 per feature


@dataclass(frozen=True)
class WorldTexture:
    """Albedo (0..1, float32 tile) at world (x, y): cell (j, i) covers x = j * cell_mm."""

    tile: np.ndarray
    cell_mm: float

    def sample(self, x_mm: np.ndarray, y_mm: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Bilinear albedo at world points (float32 maps); wraps over the tile."""
        inv = 1.0 / self.cell_mm
        mx = cv2.multiply(x_mm, inv)
        my = cv2.multiply(y_mm, inv)
        period = float(self.tile.shape[0])
        if max(float(np.abs(mx).max()), float(np.abs(my).max())) > 30000.0:
            np.remainder(mx, period, out=mx)  # remap's fixed point needs short coordinates
            np.remainder(my, period, out=my)
        cv2.remap(self.tile, mx, my, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_WRAP)
        return out


def world_texture(feature_mm: float, seed: int = 0) -> WorldTexture:
    """A speckle texture of features `feature_mm` across (FWHM), deterministic in `seed`."""
    if not feature_mm > 0:
        raise ValueError(f"feature_mm must be > 0; got {feature_mm}")
    gen = np.random.default_rng(seed)
    cell = feature_mm / 4.0
    sigma = 4.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))  # FWHM of 4 cells

    def band(s: float) -> np.ndarray:
        raw = gen.standard_normal((_TILE, _TILE)).astype(np.float32)
        pad = int(math.ceil(4.0 * s))  # blurred wrapped, so the tile repeats seamlessly
        b = cv2.GaussianBlur(np.pad(raw, pad, mode="wrap"), (0, 0), s)[pad:-pad, pad:-pad]
        return (b - b.mean()) / b.std()

    albedo = 0.5 + CONTRAST * (0.8 * band(sigma) + 0.6 * band(4.0 * sigma))
    return WorldTexture(np.clip(albedo, 0.02, 1.0).astype(np.float32), cell)


class IrRenderer:
    """IR images of one camera (K, size) from its exact depth; keeps scratch buffers, so one
    instance is not for concurrent use."""

    def __init__(self, K: np.ndarray, width: int, height: int) -> None:
        K = np.asarray(K, float)
        ki = np.linalg.inv(K)
        cols, rows = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        self._u = (ki[0, 0] * cols + ki[0, 1] * rows + ki[0, 2]).astype(np.float32)
        self._v = (ki[1, 0] * cols + ki[1, 1] * rows + ki[1, 2]).astype(np.float32)
        shape = (height, width)
        self._b = {n: np.empty(shape, np.float32) for n in (
            "x", "y", "z", "t", "mx", "my", "a", "b", "gx", "gy", "albedo", "lx", "ly", "lz")}
        self._none = np.empty(shape, np.uint8)
        self._zeros = np.zeros(shape, np.uint8)
        self._black = np.zeros(shape, np.float32)

    def render(self, depth_m: np.ndarray, T_world_camera: np.ndarray, hm: HeightMap,
               texture: WorldTexture, light_mm: np.ndarray, noise: np.ndarray | None = None,
               *, out: np.ndarray | None = None) -> np.ndarray:
        """The uint8 IR image of the view whose exact camera-z depth is `depth_m` (metres,
        NaN: no surface), taken from T_world_camera (metres); `light_mm` the light's world
        position (mm); `noise` an additive float32 image in grey levels."""
        b = self._b
        T = np.asarray(T_world_camera, float)
        R, c = T[:3, :3], 1e3 * T[:3, 3]
        t = b["t"]
        cv2.multiply(np.asarray(depth_m, np.float32), 1e3, dst=t)  # mm along the axis
        cv2.compare(t, 0.0, cv2.CMP_GT, dst=self._zeros)  # NaN compares false:
        cv2.bitwise_not(self._zeros, dst=self._none)  # not (t > 0) is "no surface"
        self._zeros.fill(0)
        cv2.patchNaNs(t, 0.0)  # finite from here on (the camera's own point), masked at the end
        # world point = c + t R (u, v, 1)
        for axis, name in enumerate(("x", "y", "z")):
            w = cv2.addWeighted(self._u, float(R[axis, 0]), self._v, float(R[axis, 1]),
                                float(R[axis, 2]), dst=b["a"])
            cv2.multiply(t, w, dst=b[name])
            cv2.add(b[name], float(c[axis]), dst=b[name])
        x, y, z = b["x"], b["y"], b["z"]
        albedo = texture.sample(x, y, b["albedo"])
        # the height raster's gradient at the point: one cell ahead in x and in y against
        # the hit's own height (the hit solves z = h(x, y); a half-cell lag is invisible in
        # shading, and two remaps are ~6 ms a view cheaper than central differences)
        res = hm.resolution_mm
        ox, oy = hm.origin_mm
        mx, my = b["mx"], b["my"]
        cv2.subtract(x, ox, dst=mx)
        cv2.multiply(mx, 1.0 / res, dst=mx)
        cv2.subtract(y, oy, dst=my)
        cv2.multiply(my, 1.0 / res, dst=my)
        heights = hm.heights_mm
        cv2.add(mx, 1.0, dst=b["a"])
        cv2.remap(heights, b["a"], my, cv2.INTER_LINEAR, dst=b["gx"],
                  borderMode=cv2.BORDER_REPLICATE)
        cv2.add(my, 1.0, dst=b["a"])
        cv2.remap(heights, mx, b["a"], cv2.INTER_LINEAR, dst=b["gy"],
                  borderMode=cv2.BORDER_REPLICATE)
        for g in (b["gx"], b["gy"]):
            cv2.subtract(g, z, dst=g)
            cv2.multiply(g, 1.0 / res, dst=g)
        gx, gy = b["gx"], b["gy"]
        # n . l with n ~ (-gx, -gy, 1) and l ~ light - point, both normalised
        lx, ly, lz = b["lx"], b["ly"], b["lz"]
        cv2.subtract(float(light_mm[0]), x, dst=lx)
        cv2.subtract(float(light_mm[1]), y, dst=ly)
        cv2.subtract(float(light_mm[2]), z, dst=lz)
        dot = b["a"]
        cv2.multiply(gx, lx, dst=dot)
        cv2.multiply(gy, ly, dst=b["b"])
        cv2.add(dot, b["b"], dst=dot)
        cv2.subtract(lz, dot, dst=dot)  # (-gx lx - gy ly + lz)
        norm = b["b"]
        cv2.magnitude(gx, gy, magnitude=norm)
        cv2.multiply(norm, norm, dst=norm)
        cv2.add(norm, 1.0, dst=norm)
        cv2.sqrt(norm, dst=norm)  # |n|
        cv2.magnitude(lx, ly, magnitude=gx)
        cv2.magnitude(gx, lz, magnitude=gx)  # |l|
        cv2.multiply(norm, gx, dst=norm)
        cv2.divide(dot, norm, dst=dot)
        cv2.max(dot, 0.0, dst=dot)
        cv2.multiply(dot, 1.0 - AMBIENT, dst=dot)
        cv2.add(dot, AMBIENT, dst=dot)
        img = albedo
        cv2.multiply(img, dot, dst=img, scale=255.0 * EXPOSURE)
        cv2.patchNaNs(img, 0.0)
        cv2.copyTo(self._black, self._none, img)  # no surface: black, before the optics
        if OPTICS_BLUR_PX > 0:
            cv2.GaussianBlur(img, (0, 0), OPTICS_BLUR_PX, dst=b["a"])
            img = b["a"]
        if noise is not None:
            cv2.add(img, noise, dst=img)
        if out is None:
            out = np.empty(img.shape, np.uint8)
        cv2.max(img, 0.0, dst=img)
        cv2.convertScaleAbs(img, dst=out)  # rounds and saturates to 0..255
        return out
