"""Depth frames of single straight beads through the stereo camera (cellctl.physics.stereo), with
their truth: the reference beads a calibration is fitted on and the held-out beads it is
judged on (benchmarks/stereo_camera.py; later `cellctl calibrate beads`).

A case is one bead of a cross-section shape (parabolic, cosine, elliptical: the rounded
shapes of cellctl.physics.beads), width and crest height, laid straight on a flat substrate;
the D405 looks straight down at it from `distance_mm` above the substrate, its optical axis
through the bead (off by `offset_mm` across it); the baseline runs across the bead (the
bead along world y, the camera's x along world x) or along it (the bead turned 90 degrees
about the camera's axis: along world x); the matcher's block is 5 or 7 px. The raster covers
the whole image, the bead crosses it from edge to edge (no end in view), and each case sees
its own patch of the world's texture (the bead and camera sit at a seeded world position).
Everything follows from the case and its seed: equal cases give equal frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from cellctl.inputs import write_frame_npz
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.stereo import StereoParams, StereoSensor
from cellctl.profiler import ProfilerParams, SliceProfile
from cellctl.profiler.frame import profile_frame
from cellctl.profiler.learner import ShapeLearner
from cellctl.profiler.slice import fixed_shape

SHAPES = ("parabolic", "cosine", "elliptical")
BASELINES = ("across", "along")
BLOCKS = (5, 7)
AREA_FACTOR = {"parabolic": 2.0 / 3.0, "cosine": 2.0 / math.pi, "elliptical": math.pi / 4.0}
# the ranges (issue 13)
WIDTH_MM = (5.0, 10.0)
HEIGHT_MM = (2.0, 4.5)
DISTANCE_MM = (90.0, 140.0)
RASTER_MM = 0.1
IMAGE = (848, 480)


@dataclass(frozen=True)
class StereoBeadCase:
    shape: str
    width_mm: float
    height_mm: float
    distance_mm: float  # camera (left imager) to the substrate
    baseline: str  # "across" or "along" the bead
    block: int
    seed: int = 0
    offset_mm: float = 0.0  # the bead's axis off the optical axis, across the bead

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}; got {self.shape!r}")
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}; got {self.baseline!r}")
        if self.block not in BLOCKS:
            raise ValueError(f"block must be one of {BLOCKS}; got {self.block}")
        if not (0 < self.height_mm < self.distance_mm and self.width_mm > 0):
            raise ValueError(f"need 0 < height < distance and width > 0; got {self}")

    @property
    def area_mm2(self) -> float:
        """The section laid (exact for the shape)."""
        return AREA_FACTOR[self.shape] * self.width_mm * self.height_mm

    @property
    def travel_dir(self) -> np.ndarray:
        """The bead's direction in world xy: y with the baseline across, x along."""
        return np.array([0.0, 1.0]) if self.baseline == "across" else np.array([1.0, 0.0])


@dataclass(frozen=True)
class StereoBeadFrame:
    """One case's depth frame as a D405 delivers it, and what `cellctl profile` reads."""

    case: StereoBeadCase
    depth: np.ndarray  # (H, W) uint16, depth_scale_m per unit, 0 = no match
    depth_scale_m: float
    K: np.ndarray
    T_world_camera: np.ndarray

    @property
    def depth_m(self) -> np.ndarray:
        """Float metres, 0 invalid: what cellctl.inputs.load_frame makes of `depth`."""
        return self.depth.astype(np.float32) * np.float32(self.depth_scale_m)

    def write(self, path: str | Path) -> Path:
        """The .npz `cellctl profile` reads (its slice: where the optical axis meets z = 0)."""
        return write_frame_npz(path, self.depth, self.K, self.T_world_camera,
                               depth_scale=self.depth_scale_m, travel_dir=self.case.travel_dir)


@lru_cache(maxsize=4)
def _sensor(block: int, width: int, height: int, subpixel: str) -> StereoSensor:
    return StereoSensor(d405_intrinsics(width, height), width, height,
                        StereoParams(block=block, subpixel=subpixel))


def render_case(case: StereoBeadCase, image: tuple[int, int] = IMAGE, *,
                subpixel: str = StereoParams.subpixel) -> StereoBeadFrame:
    """The stereo depth frame of `case` (deterministic in the case); `subpixel`: the
    matcher's sub-pixel estimate (cellctl.physics.stereo)."""
    width, height = image
    sensor = _sensor(case.block, width, height, subpixel)
    rng = np.random.default_rng(case.seed)
    x0, y0 = (float(v) for v in rng.uniform(-40.0, 40.0, 2))  # a patch of the texture
    K = sensor.K
    d = case.distance_mm
    half_x = d * max(K[0, 2], width - 1 - K[0, 2]) / K[0, 0] + 5.0  # the image's footprint
    half_y = d * max(K[1, 2], height - 1 - K[1, 2]) / K[1, 1] + 5.0
    hm = HeightMap.empty((x0 - half_x, x0 + half_x), (y0 - half_y, y0 + half_y), RASTER_MM)
    if case.baseline == "across":  # the bead along y, across the camera's x
        path = np.array([[x0 + case.offset_mm, y0 - half_y], [x0 + case.offset_mm, y0 + half_y]])
    else:  # turned 90 degrees about the camera axis: along x
        path = np.array([[x0 - half_x, y0 + case.offset_mm], [x0 + half_x, y0 + case.offset_mm]])
    deposit_bead(hm, path, 0.0, float(np.hypot(*(path[1] - path[0]))), 0.0, case.width_mm,
                 case.height_mm, case.shape)
    T = camera_looking_down(1e-3 * d, x_m=1e-3 * x0, y_m=1e-3 * y0)
    depth = sensor.frame(hm, T, rng)
    return StereoBeadFrame(case, depth, sensor.depth_scale_m, K.copy(), T)


def benchmark_cases(n: int = 48, seed: int = 13) -> list[StereoBeadCase]:
    """`n` cases spanning the ranges: every shape x baseline x block in turn (12 cells), the
    size, distance and offset drawn per case (uniform; height at most 0.9 x width)."""
    gen = np.random.default_rng(seed)
    cells = [(s, b, k) for k in BLOCKS for b in BASELINES for s in SHAPES]
    out = []
    for i in range(n):
        shape, baseline, block = cells[i % len(cells)]
        width = float(gen.uniform(*WIDTH_MM))
        height = float(gen.uniform(HEIGHT_MM[0], min(HEIGHT_MM[1], 0.9 * width)))
        out.append(StereoBeadCase(shape, round(width, 2), round(height, 2),
                                  round(float(gen.uniform(*DISTANCE_MM)), 1), baseline, block,
                                  seed=int(gen.integers(2**31)),
                                  offset_mm=round(float(gen.uniform(-1.0, 1.0)), 2)))
    return out


def measure(frame: StereoBeadFrame, params: ProfilerParams) -> SliceProfile:
    """The frame's slice as `cellctl profile FRAME.npz` measures one file: the shape learnt
    from it (unless the params pin one), then measured with it."""
    def once(shape=None) -> SliceProfile:
        return profile_frame(frame.depth_m, frame.K, frame.T_world_camera, params,
                             travel_dir=frame.case.travel_dir, shape=shape)

    shape = fixed_shape(params)
    if shape is None and params.method == "fit":
        learner = ShapeLearner(window=1)
        learner.observe(once())
        shape = learner.shape()
    return once(shape)
