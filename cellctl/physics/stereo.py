"""A passive stereo depth camera (a RealSense D405): two IR views matched by OpenCV's
semi-global block matcher, so the depth carries real matching artefacts.

Where SensorModel (sensor_model.py) imitates what stereo does to an exact depth frame, this
does it: for the depth origin (the left imager, as librealsense reports a D4xx's extrinsics)
and for the right imager `baseline_mm` along the camera's +x, the exact depth is ray cast
(HeightMapRenderer), each view becomes an IR image of a world-fixed texture, shaded, with
sensor noise (ir_image.py); the pair is rectified by construction (same K, a pure x
translation), and cv2.StereoSGBM matches it. Its disparity d (1/16 px: a parabola through
the cost minimum) is refined below a pixel (`subpixel`, below), becomes depth z = f B / d
aligned to the left imager, then uint16 in `depth_scale_m` units (0 = no match), as a
RealSense delivers.
Nothing is blurred or shadowed by hand: edges smear across the matching window, slopes
step with the sub-pixel estimate, and the left-right check leaves holes on the left of near
edges where the right imager cannot see (and the band of the first minDisparity +
numDisparities columns, which no search can reach).

Matcher choices (OpenCV's documented recommendations, as a D4xx's own block matcher):
- mode SGBM: 5 aggregation paths in one pass (HH: 8 paths, about twice the time and memory
  for little on a textured scene; 3WAY: 3 paths, a little faster, streakier);
- P1 = 8 block^2, P2 = 32 block^2: the smoothness penalties for a one-channel image;
- uniqueness 10 %: the best cost must beat the second by that, else no depth (the D4xx's
  "second peak threshold");
- disp12MaxDiff 1 px: the left-right consistency check, which makes occlusions holes;
- speckle filter: blobs under 100 px differing by more than 2 px from their surround go;
- preFilterCap 31 (the x-derivative prefilter's clip).
The search covers the configured depth range: minDisparity = floor(f B / far) and
numDisparities the multiple of 16 reaching ceil(f B / near).
Measured (benchmarks/stereo_camera.py, one core of this 2-core VM, 848x480): 92-102 ms a
frame median (block 5 or 7): SGBM 49-59 ms, the two views 33-40 ms. The sensor model takes
7 ms. That is 10-11 fps, not the camera's 90, so the model stays the fake camera's default.
Sub-pixel (`subpixel`): SGBM's parabola locks towards whole pixels. A flat plate reads up to
0.2 px of disparity off, by its fractional disparity (0.2-0.5 mm at 9-14 cm, a different
offset for every surface: no calibration can take it out). Intel quotes a D4xx's sub-pixel
RMS as 0.03-0.08 px on a well-textured scene (librealsense issue 3904), so plain SGBM is
harsher than the camera. `refined` (the default) takes one Lucas-Kanade step on the
matcher's block: the right view is warped onto the left by SGBM's disparity, and the residual
shift is the window's sum of gradient x difference over its sum of squared gradients. A
plate then reads within 0.045 px mean and 0.05-0.08 px RMS (the camera's figure), for 6-8 ms
more a frame; `sgbm` keeps the matcher's own estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from cellctl.physics.heightmap import HeightMap
from cellctl.physics.heightmap_render import HeightMapRenderer
from cellctl.physics.ir_image import IrRenderer, world_texture

BLOCKS = (5, 7)
SUBPIXEL = ("refined", "sgbm")
_MAX_STEP_PX = 1.0  # a refinement step never moves a match further than this
_BANK_PAD = 64
_BANK_FRAMES = 3


@dataclass(frozen=True)
class StereoParams:
    """Defaults: a D405 (18 mm baseline, 0.1 mm depth unit) working at 8-20 cm."""

    baseline_mm: float = 18.0
    block: int = 5  # matcher block, px (odd)
    near_m: float = 0.08  # the search range: nearest depth the matcher can report ...
    far_m: float = 0.20  # ... and farthest
    depth_scale_m: float = 1e-4
    texture_mm: float = 0.4  # speckle feature size on the surface (FWHM)
    ir_noise: float = 2.0  # sensor noise of the IR images, grey levels RMS
    texture_seed: int = 0  # the world's texture (not the noise: that is the caller's rng)
    subpixel: str = "refined"  # "refined": one gradient step below a pixel; "sgbm": SGBM's own

    def __post_init__(self) -> None:
        if self.block not in BLOCKS:
            raise ValueError(f"block must be one of {BLOCKS}; got {self.block}")
        if self.subpixel not in SUBPIXEL:
            raise ValueError(f"subpixel must be one of {SUBPIXEL}; got {self.subpixel!r}")
        if not 0 < self.near_m < self.far_m:
            raise ValueError(f"need 0 < near_m < far_m; got {self.near_m}, {self.far_m}")
        if not self.baseline_mm > 0:
            raise ValueError(f"baseline_mm must be > 0; got {self.baseline_mm}")
        if not self.depth_scale_m > 0:
            raise ValueError(f"depth_scale_m must be > 0; got {self.depth_scale_m}")
        if not self.ir_noise >= 0:
            raise ValueError(f"ir_noise must be >= 0; got {self.ir_noise}")


def right_imager_pose(T_world_left: np.ndarray, baseline_mm: float) -> np.ndarray:
    """T_world_camera of the right imager: `baseline_mm` along the left one's +x."""
    T = np.asarray(T_world_left, float).copy()
    T[:3, 3] = T[:3, 3] + T[:3, 0] * (1e-3 * baseline_mm)
    return T


def disparity_range(fx_px: float, params: StereoParams) -> tuple[int, int]:
    """(minDisparity, numDisparities) covering near..far: f B / far rounded down, and a
    multiple of 16 reaching f B / near."""
    fb = fx_px * 1e-3 * params.baseline_mm
    d_min = max(1, int(math.floor(fb / params.far_m)))
    d_max = int(math.ceil(fb / params.near_m))
    return d_min, 16 * max(1, math.ceil((d_max - d_min + 1) / 16))


def make_matcher(block: int, min_disparity: int, num_disparities: int) -> cv2.StereoSGBM:
    """cv2.StereoSGBM as the module docstring explains."""
    return cv2.StereoSGBM_create(
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=block,
        P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1, preFilterCap=31,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM)


class StereoSensor:
    """The stereo camera for one K and image size: `frame(hm, T_world_camera, rng)` gives
    the uint16 depth frame of the left imager. Keeps scratch buffers: one thread at a time."""

    def __init__(self, K: np.ndarray, width: int, height: int,
                 params: StereoParams = StereoParams()) -> None:
        self.K = np.asarray(K, float)
        if abs(self.K[0, 1]) > 1e-12:
            raise ValueError("K must be pinhole intrinsics without skew (rectified rows)")
        self.width, self.height = int(width), int(height)
        self.params = params
        self.depth_scale_m = params.depth_scale_m
        self.renderer = HeightMapRenderer(self.K, self.width, self.height)
        self.ir = IrRenderer(self.K, self.width, self.height)
        self.texture = world_texture(params.texture_mm, params.texture_seed)
        self.min_disparity, self.num_disparities = disparity_range(self.K[0, 0], params)
        self.matcher = make_matcher(params.block, self.min_disparity, self.num_disparities)
        shape = (self.height, self.width)
        self._depth = (np.empty(shape, np.float32), np.empty(shape, np.float32))
        self._ir = (np.empty(shape, np.uint8), np.empty(shape, np.uint8))
        self._disp = np.empty(shape, np.float32)
        self._invalid = np.empty(shape, np.uint8)
        self._zeros = np.zeros(shape, np.float32)
        self._noise = np.random.default_rng(params.texture_seed + 1).standard_normal(
            (_BANK_FRAMES, self.height + _BANK_PAD, self.width + _BANK_PAD), dtype=np.float32)
        self._noise *= np.float32(params.ir_noise)

    def views(self, hm: HeightMap, T_world_camera: np.ndarray, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray]:
        """The (left, right) uint8 IR images, rectified; left is the depth origin's. Views of
        scratch buffers: copy them to keep them past the next call."""
        T_left = np.asarray(T_world_camera, float)
        T_right = right_imager_pose(T_left, self.params.baseline_mm)
        # the light: at the camera body, midway between the imagers
        light = 1e3 * (T_left[:3, 3] + T_left[:3, 0] * (0.5e-3 * self.params.baseline_mm))
        for T, depth, ir in zip((T_left, T_right), self._depth, self._ir, strict=True):
            self.renderer.render(hm, T, out=depth)
            noise = self._window(rng) if self.params.ir_noise > 0 else None
            self.ir.render(depth, T, hm, self.texture, light, noise, out=ir)
        return self._ir

    def frame(self, hm: HeightMap, T_world_camera: np.ndarray, rng: np.random.Generator, *,
              out: np.ndarray | None = None) -> np.ndarray:
        """The uint16 depth frame (units of depth_scale_m, 0 = no match) of the left imager
        at T_world_camera (metres) looking at `hm`."""
        left, right = self.views(hm, T_world_camera, rng)
        refine = (left, right) if self.params.subpixel == "refined" else None
        return self.depth_from_disparity(self.matcher.compute(left, right), out=out,
                                         refine=refine)

    def depth_from_disparity(self, disparity16: np.ndarray, *, out: np.ndarray | None = None,
                             refine: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """z = f B / d in depth units from SGBM's fixed-point disparity (16 d); 0 where it
        found no match (it marks those below minDisparity). `refine`: the (left, right) IR
        pair it came from, to refine d below a pixel first (`refine_disparity`)."""
        disp = self._disp
        np.copyto(disp, disparity16, casting="unsafe")
        cv2.compare(disp, 16.0 * self.min_disparity - 0.5, cv2.CMP_LT, dst=self._invalid)
        cv2.max(disp, 1.0, dst=disp)  # (no division by zero; masked below)
        if refine is not None:
            disp *= np.float32(1.0 / 16.0)
            refine_disparity(refine[0], refine[1], disp, self.params.block, out=disp)
            disp *= np.float32(16.0)
        scale = 16.0 * float(self.K[0, 0]) * 1e-3 * self.params.baseline_mm / self.depth_scale_m
        cv2.divide(scale, disp, dst=disp)
        cv2.threshold(disp, 65535.0, 0.0, cv2.THRESH_TOZERO_INV, dst=disp)  # beyond uint16
        cv2.copyTo(self._zeros, self._invalid, disp)
        if out is None:
            out = np.empty(disp.shape, np.uint16)
        cv2.multiply(disp, 1.0, dst=out, dtype=cv2.CV_16U)  # rint
        return out

    def _window(self, rng: np.random.Generator) -> np.ndarray:
        """A random frame of the noise bank at a random offset (a view)."""
        i = int(rng.integers(_BANK_FRAMES))
        y, x = (int(v) for v in rng.integers(0, _BANK_PAD + 1, size=2))
        return self._noise[i, y:y + self.height, x:x + self.width]


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray, block: int,
                     *, out: np.ndarray | None = None) -> np.ndarray:
    """One Lucas-Kanade step on the disparity (float32 px, left image's pixels) over the
    matcher's `block` window: the right view warped onto the left by the disparity, the
    residual shift sum(g (R_w - L)) / sum(g^2), g the mean x gradient of L and R_w. Where the
    window has no texture (no gradient) the disparity stays; a step is clipped to
    +-`_MAX_STEP_PX` (a wrong match is not the refinement's to mend)."""
    h, w = left.shape
    L = left.astype(np.float32)
    map_x = np.arange(w, dtype=np.float32)[None, :] - disparity_px
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    warped = cv2.remap(right.astype(np.float32), map_x, np.ascontiguousarray(map_y),
                       cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    g = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3, scale=0.0625)
    g += cv2.Sobel(warped, cv2.CV_32F, 1, 0, ksize=3, scale=0.0625)  # the mean of the two
    warped -= L
    warped *= g
    num = cv2.boxFilter(warped, -1, (block, block), normalize=True)
    g *= g
    den = cv2.boxFilter(g, -1, (block, block), normalize=True)
    cv2.max(den, 1e-3, dst=den)
    step = cv2.divide(num, den)
    np.clip(step, -_MAX_STEP_PX, _MAX_STEP_PX, out=step)
    if out is None:
        out = disparity_px.copy()
    elif out is not disparity_px:
        np.copyto(out, disparity_px)
    out += step
    return out
