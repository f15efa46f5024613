"""What a stereo or structured-light depth sensor does to an exact depth frame.

SensorModel.apply turns exact camera-z depth (float32 metres, NaN = no surface) into the
uint16 frame a RealSense delivers, in this order:

1. shadows: the second viewpoint (the other imager of a stereo pair, the projector of a
   structured-light camera) sits `shadow_baseline_mm` along the camera x axis and cannot see
   some surface the reference camera sees. With the pair rectified, a pixel at column u and
   depth z appears in the second view at u' = u -/+ f b / z; it is hidden if some pixel on
   its row, on the baseline's side, lands at or beyond u' (np.maximum.accumulate along the
   row; done here as a windowed max by doubling shifts of cv2.max, as an occluder can be no
   farther than the row's disparity spread f b (1/z_min - 1/z_max), and only on rows where
   that spread reaches a pixel: a 1.6 ms numpy scan becomes ~0.2 ms). Exact for an
   epipolar-aligned baseline. Pixels whose u' leaves the second view's image are invalid
   too (the D4xx's invalid band, f b / z columns on the left; set after the blur, as what it
   hides is surface, not a hole).
2. edge blur: stereo matching windows smear depth across discontinuities (flying pixels):
   a Gaussian of `edge_blur_px`, normalised over valid pixels so holes stay holes.
3. noise: Gaussian, sigma(z) = noise_mm_at_100mm * (z / 0.1 m)^2, the triangulation law.
4. range: outside (min_range_m, max_range_m] invalid; quantised to depth_scale_m with rint.
5. dropout: a `dropout` fraction of pixels invalid at random (low texture, specular glints).

Fresh normals for 400k pixels cost ~4 ms a frame, more than the render, so noise and
dropout come from a bank of `bank_frames` precomputed frames, 64 px larger than the image
each way, each frame taking a random bank frame and offset (3 x 65 x 65 patterns; the noise
and the holes at independent offsets). Scratch buffers are reused per thread: a fresh
frame-sized temporary costs ~0.3 ms of page faults here. Measured
(benchmarks/fake_camera_render.py, a D405 848x480 frame of a bead patch): ~2.5-3.5 ms.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

_BANK_PAD = 64  # the bank's frames are this much larger than the image, for random offsets
_BANKS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
SIDES = ("left", "right", "none")


@dataclass(frozen=True)
class SensorModel:
    """Defaults: a RealSense D405 at 848x480 (Intel datasheet figures where cited)."""

    # D405's default depth unit (0.1 mm; the D415/D435 default to 1 mm)
    depth_scale_m: float = 1e-4
    # Intel's stereo RMS law Z^2 s / (f B): Z = 0.1 m, B = 18 mm, f = 447 px (848 wide) and a
    # subpixel accuracy s ~ 0.05 px gives 0.06 mm; a textured target at 1280x720 reaches
    # ~0.04. Raise it for shiny, poorly textured metal.
    noise_mm_at_100mm: float = 0.05
    # stereo matching windows are ~7-9 px; a Gaussian of 1 px is the smear they leave
    edge_blur_px: float = 1.0
    # D405: the depth origin is the left imager, the right one 18 mm along +x
    shadow_baseline_mm: float = 18.0
    # where, in the image, shadows fall beside near objects: the second view on +x hides
    # what lies left of a near edge ("left"), a second view on -x the right; or "none"
    shadow_side: str = "left"
    # invalid where the second view's column leaves its image (the D4xx's left invalid band)
    fov_band: bool = True
    # a few holes per thousand on a well-textured scene
    dropout: float = 0.002
    # D405 at 848x480: min-Z 7 cm, ideal range up to 50 cm (datasheet)
    min_range_m: float = 0.07
    max_range_m: float = 0.5
    bank_frames: int = 3
    bank_seed: int = 0

    def __post_init__(self) -> None:
        if self.shadow_side not in SIDES:
            raise ValueError(f"shadow_side must be one of {SIDES}; got {self.shadow_side!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1); got {self.dropout}")
        if not self.depth_scale_m > 0:
            raise ValueError(f"depth_scale_m must be > 0; got {self.depth_scale_m}")

    def apply(self, depth_m: np.ndarray, K: np.ndarray, rng: np.random.Generator, *,
              out: np.ndarray | None = None) -> np.ndarray:
        """The sensor's uint16 frame (units of depth_scale_m, 0 = invalid) of exact depth
        `depth_m` (metres, NaN or <= 0 invalid); `depth_m` is not modified. Scratch buffers
        are kept per thread and image size; pass `out` (uint16) to reuse the result's too."""
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2:
            raise ValueError(f"depth must be 2-D; got shape {depth_m.shape}")
        sc = _scratch(depth_m.shape)
        z = sc.z
        np.copyto(z, depth_m, casting="unsafe")
        cv2.patchNaNs(z, 0.0)  # from here on 0 marks "invalid"
        cv2.threshold(z, 0.0, 0.0, cv2.THRESH_TOZERO, dst=z)
        cv2.compare(z, 0.0, cv2.CMP_GT, dst=sc.valid)
        band = False
        if self.shadow_side != "none" and self.shadow_baseline_mm > 0:
            hidden, band = self._hide(z, float(K[0, 0]) * self.shadow_baseline_mm * 1e-3, sc)
            if hidden:
                cv2.copyTo(sc.zeros, sc.hidden, z)
                cv2.compare(z, 0.0, cv2.CMP_GT, dst=sc.valid)
        if self.edge_blur_px > 0:
            z = _blur_valid(z, sc, self.edge_blur_px)
        if band:  # after the blur: what the band hides is real surface, not a hole to avoid
            cv2.copyTo(sc.zeros, sc.band, z)
        noise, holes = self._bank(z.shape)
        if self.noise_mm_at_100mm > 0:
            k = self.noise_mm_at_100mm * 1e-3 / 0.1**2  # sigma = k z^2 (metres)
            cv2.multiply(z, z, dst=sc.tmp, scale=k)
            cv2.multiply(sc.tmp, _window(noise, z.shape, rng), dst=sc.tmp)
            cv2.add(z, sc.tmp, dst=z)
        hi = min(self.max_range_m, 65535.0 * self.depth_scale_m)
        cv2.threshold(z, self.min_range_m, 0.0, cv2.THRESH_TOZERO, dst=z)  # z > min or 0
        cv2.threshold(z, hi, 0.0, cv2.THRESH_TOZERO_INV, dst=z)  # z <= max or 0
        if out is None:
            out = np.empty(z.shape, np.uint16)
        cv2.multiply(z, 1.0 / self.depth_scale_m, dst=out, dtype=cv2.CV_16U)  # rint
        if self.dropout > 0:
            cv2.bitwise_and(out, _window(holes, z.shape, rng), dst=out)  # 0 at the holes
        return out

    def _hide(self, z: np.ndarray, fb: float, sc: _Scratch) -> tuple[bool, bool]:
        """Mark in sc.hidden the pixels the second viewpoint cannot see for a near surface,
        in sc.band those outside its image; returns whether there are any of each.
        z is 0 where invalid, sc.valid its mask."""
        h, w = z.shape
        d = sc.d
        cv2.divide(fb, z, dst=d)  # disparity, px (inf where invalid ...)
        row_min = d.min(axis=1)  # (numpy: cv2.reduce along rows is 15x slower)
        cv2.threshold(d, 1e30, 0.0, cv2.THRESH_TOZERO_INV, dst=d)  # ... 0: never occludes
        row_max = d.max(axis=1)
        left = self.shadow_side == "left"
        band = False
        if self.fov_band:  # u' = u -/+ d outside the second view's image: d > u + 1/2 (left)
            cv2.compare(d, sc.band_left if left else sc.band_right, cv2.CMP_GT, dst=sc.band)
            band = cv2.countNonZero(sc.band) > 0
        # An occluder u2 of u needs d(u2) - d(u) >= |u2 - u| >= 1: only rows whose spread
        # of disparity reaches 1 px can hide anything, and no farther than that spread.
        with np.errstate(invalid="ignore"):
            spread = row_max - row_min  # -inf on a row without a valid pixel
        rows = np.flatnonzero(spread >= 1.0)
        if not rows.size:
            return False, band
        r0, r1 = int(rows[0]), int(rows[-1]) + 1
        reach = int(math.ceil(float(spread[r0:r1].max())))
        # q = -u' (second view on +x, occluders to the right) or u' (on -x, occluders left):
        # u is hidden when an occluder on that side has a q at least its own
        dr = d[r0:r1]
        q = sc.q[r0:r1]
        cv2.subtract(dr, sc.cols[r0:r1], dst=q) if left else cv2.add(dr, sc.cols[r0:r1], dst=q)
        # m(u) = max of q over [u, u + span) (left) or (u - span, u] (right), span doubling
        m, spare = sc.m[r0:r1], sc.spare[r0:r1]
        if left:
            cv2.max(q[:, :-1], q[:, 1:], dst=m[:, :-1])
            m[:, -1] = q[:, -1]
        else:
            cv2.max(q[:, 1:], q[:, :-1], dst=m[:, 1:])
            m[:, 0] = q[:, 0]
        span = 2
        while span < reach and span < w:
            if left:
                cv2.max(m[:, :-span], m[:, span:], dst=spare[:, :-span])
                spare[:, -span:] = m[:, -span:]
            else:
                cv2.max(m[:, span:], m[:, :-span], dst=spare[:, span:])
                spare[:, :span] = m[:, :span]
            m, spare = spare, m
            span *= 2
        hidden = sc.hidden
        hidden.fill(0)
        hr = hidden[r0:r1]
        if left:  # an occluder strictly right of u: m at u + 1 covers (u, u + span]
            cv2.compare(m[:, 1:], q[:, :-1], cv2.CMP_GE, dst=hr[:, :-1])
        else:
            cv2.compare(m[:, :-1], q[:, 1:], cv2.CMP_GE, dst=hr[:, 1:])
        cv2.bitwise_and(hr, sc.valid[r0:r1], dst=hr)
        return cv2.countNonZero(hr) > 0, band

    def _bank(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        key = (shape, self.bank_frames, self.bank_seed, self.dropout)
        bank = _BANKS.get(key)
        if bank is None:
            gen = np.random.default_rng(self.bank_seed)
            size = (max(1, self.bank_frames), shape[0] + _BANK_PAD, shape[1] + _BANK_PAD)
            noise = gen.standard_normal(size, dtype=np.float32)
            holes = np.where(gen.random(size) >= self.dropout, 0xFFFF, 0).astype(np.uint16)
            if len(_BANKS) >= 4:
                _BANKS.pop(next(iter(_BANKS)))
            bank = _BANKS[key] = (noise, holes)
        return bank


class _Scratch:
    """Frame-sized buffers, reused: a fresh 1.6 MB temporary costs ~0.3 ms in page faults
    here, more than the operation that fills it."""

    def __init__(self, shape: tuple[int, int]) -> None:
        for name in ("z", "tmp", "d", "q", "m", "spare", "den", "weight", "blur"):
            setattr(self, name, np.empty(shape, np.float32))
        for name in ("valid", "hidden", "band", "invalid"):
            setattr(self, name, np.zeros(shape, np.uint8))
        self.zeros = np.zeros(shape, np.float32)
        self.cols = np.broadcast_to(np.arange(shape[1], dtype=np.float32), shape).copy()
        self.band_left = self.cols + np.float32(0.5)  # u - d < -1/2
        self.band_right = np.float32(shape[1] - 0.5) - self.cols  # u + d > w - 1/2


_LOCAL = threading.local()


def _scratch(shape: tuple[int, int]) -> _Scratch:
    cache = getattr(_LOCAL, "scratch", None)
    if cache is None or cache[0] != shape:
        cache = _LOCAL.scratch = (shape, _Scratch(shape))
    return cache[1]


def _window(bank: np.ndarray, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A random frame of the bank at a random offset (a view)."""
    i = int(rng.integers(bank.shape[0]))
    y, x = (int(v) for v in rng.integers(0, _BANK_PAD + 1, size=2))
    return bank[i, y:y + shape[0], x:x + shape[1]]


def _blur_valid(z: np.ndarray, sc: _Scratch, sigma: float) -> np.ndarray:
    """Gaussian blur over the valid pixels only (normalised convolution); invalid stay 0.
    z is 0 where invalid, sc.valid its mask; returns the blurred buffer. The normalisation
    runs only on the rows near invalid pixels: elsewhere the weights sum to one."""
    k = 2 * int(math.ceil(3.0 * sigma)) + 1
    cv2.GaussianBlur(z, (k, k), sigma, dst=sc.blur, borderType=cv2.BORDER_REPLICATE)
    rows = np.flatnonzero(sc.valid.min(axis=1) == 0)
    if not rows.size:
        return sc.blur
    h, r = z.shape[0], k // 2
    r0, r1 = max(int(rows[0]) - r, 0), min(int(rows[-1]) + r + 1, h)  # rows to normalise
    e0, e1 = max(r0 - r, 0), min(r1 + r, h)  # ... and their context
    weight, den = sc.weight[e0:e1], sc.den[e0:e1]
    np.copyto(weight, sc.valid[e0:e1])  # 0 / 255
    cv2.GaussianBlur(weight, (k, k), sigma, dst=den, borderType=cv2.BORDER_REPLICATE)
    inner = slice(r0 - e0, r1 - e0)
    blur = sc.blur[r0:r1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cv2.divide(blur, den[inner], dst=blur, scale=255.0)
    cv2.bitwise_not(sc.valid[r0:r1], dst=sc.invalid[r0:r1])
    cv2.copyTo(sc.zeros[r0:r1], sc.invalid[r0:r1], blur)
    return sc.blur


def sensor_model_for(model: str) -> SensorModel:
    """Presets: "d405" (the project's camera) and "sr300" (the thesis's).

    SR300 (coded light, Intel): depth unit 1/8 mm (0.125 mm, Zabatani et al., TPAMI 2020;
    librealsense reports 0.0001249 m, read-only); range 0.2-1.5 m (librealsense camera
    specs; 0.2-1.2 m "optimised"). The rest is approximate, not from a datasheet: noise
    0.1 mm at 0.1 m (0.4 mm at 0.2 m, 2.5 mm at 0.5 m, the order published SR300
    characterisations report), the projector ~50 mm from the IR camera on the +x side
    (the side is a guess: check a unit), no invalid band (the projector's field of view
    covers the camera's), sharper edges than stereo (temporal code, no matching window).
    """
    name = model.strip().lower()
    if name == "d405":
        return SensorModel()
    if name == "sr300":
        return SensorModel(depth_scale_m=0.000125, noise_mm_at_100mm=0.1, edge_blur_px=0.7,
                           shadow_baseline_mm=50.0, shadow_side="left", fov_band=False,
                           dropout=0.005, min_range_m=0.2, max_range_m=1.5)
    raise ValueError(f"unknown sensor model {model!r}; known: d405, sr300")
