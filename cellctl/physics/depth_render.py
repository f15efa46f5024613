"""Render a height field through a pinhole depth camera: exact depth frames for tests and
benchmarks.

The analytic counterpart of a ray-casting fake camera: each pixel's ray is intersected with
z = surface(x, y) by fixed-point iteration on the ray's depth t, starting on z = 0:
t <- (surface(ray(t)) - camera_z) / ray_z. It contracts by |grad z . ray_xy / ray_z| (slope
times the ray's off-nadir tangent), so a camera looking roughly down converges in a handful of
steps. Measured against analytic intersections (tests/test_depth_render.py), D405 848x480 at
0.12 m: a 7 x 3 mm parabolic bead (edge slope 1.7) is within 1e-10 m after 8-12 iterations
(3 deg tilt, or 30 deg yaw and 10 mm off-axis), a plane tilted 10 deg within 3e-10 m after
12-30. Iteration stops when no depth moves by more than 1 nm; a pixel still moving after 30
steps (a steep face seen obliquely) is returned invalid rather than wrong. Occlusion is not
modelled: the result is the first hit only while slope x off-nadir tangent < 1 along the
ray (the same condition), true for beads near the image centre.

Units: world in metres (z up, z = 0 the substrate), the surface callable in millimetres
(as cellctl.physics.beads.Surface.z).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

SurfaceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

_TOL_M = 1e-9  # converged when the depth moves less than this (1 nm) in one step


def pinhole_intrinsics(width: int, height: int, hfov_deg: float, vfov_deg: float) -> np.ndarray:
    """K for a camera of the given full fields of view; principal point at the image centre
    (pixel centres at integer coordinates, as deproject assumes)."""
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
    fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2.0)
    return np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fy, (height - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def d405_intrinsics(width: int = 848, height: int = 480) -> np.ndarray:
    """RealSense D405 depth: 87 deg x 58 deg FOV (Intel datasheet, +-3 / +-1 deg).

    At 848x480 this gives fx = 446.8, fy = 433.0 px (a real unit's calibration differs by a
    few per cent; tests only need the right order)."""
    return pinhole_intrinsics(width, height, 87.0, 58.0)


def sr300_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """RealSense SR300 depth: 69 deg x 54 deg FOV (the thesis's camera).

    At 640x480 this gives fx = 465.9, fy = 471.0 px."""
    return pinhole_intrinsics(width, height, 69.0, 54.0)


def camera_looking_down(
    height_m: float,
    *,
    x_m: float = 0.0,
    y_m: float = 0.0,
    tilt_deg: float = 0.0,
    yaw_deg: float = 0.0,
) -> np.ndarray:
    """T_world_camera of a camera at (x_m, y_m, height_m) with its optical axis straight down.

    Untilted and unyawed, image columns grow along world +x and rows along world -y, so the
    image's "up" (row 0) looks towards world +y, the default travel direction. `tilt_deg`
    turns the camera about its own x axis, positive pitching the optical axis towards the
    image's up (it then meets the substrate at y_m + height_m * tan(tilt)); `yaw_deg` turns the
    whole camera about world z (counter-clockwise seen from above).
    """
    base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = yaw @ base @ tilt
    T[:3, 3] = (x_m, y_m, height_m)
    return T


def ray_depths(
    surface_z_mm: SurfaceFn,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    width: int,
    height: int,
    *,
    iterations: int = 30,
) -> np.ndarray:
    """Exact float64 depth (camera z, metres) of every pixel's first surface hit; NaN where the
    ray misses (points up) or the iteration did not converge."""
    R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
    u = (np.arange(width) - K[0, 2]) / K[0, 0]
    v = (np.arange(height) - K[1, 2]) / K[1, 1]
    # world direction of each ray per unit camera depth: R @ (u, v, 1)
    wx = R[0, 0] * u[None, :] + R[0, 1] * v[:, None] + R[0, 2]
    wy = R[1, 0] * u[None, :] + R[1, 1] * v[:, None] + R[1, 2]
    wz = R[2, 0] * u[None, :] + R[2, 1] * v[:, None] + R[2, 2]
    down = wz < -1e-9
    wx, wy, wz = wx[down], wy[down], wz[down]
    t = -c[2] / wz  # where the ray meets z = 0
    step = np.full(t.shape, np.inf)
    for _ in range(iterations):
        zs = 1e-3 * surface_z_mm(1e3 * (c[0] + t * wx), 1e3 * (c[1] + t * wy))
        t_new = (zs - c[2]) / wz
        step = np.abs(t_new - t)
        t = t_new
        if not step.max(initial=0.0) > _TOL_M:
            break
    t[(step > _TOL_M) | ~(t > 0)] = np.nan
    out = np.full((height, width), np.nan)
    out[down] = t
    return out


def render_depth(
    surface_z_mm: SurfaceFn,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    width: int,
    height: int,
    *,
    depth_scale: float | None = 1e-4,
    noise_mm: float = 0.0,
    dropout: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """A depth image of the surface: uint16 in units of depth_scale metres (0 = invalid), or
    float32 metres (0 = invalid) when depth_scale is None.

    `noise_mm` adds Gaussian noise to each depth, `dropout` invalidates that fraction of
    pixels at random (holes). `rng` defaults to a fixed seed, so renders are reproducible.
    """
    depth = ray_depths(surface_z_mm, np.asarray(K, float), np.asarray(T_world_camera, float),
                       width, height)
    rng = rng if rng is not None else np.random.default_rng(0)
    if noise_mm > 0:
        depth = depth + rng.normal(0.0, noise_mm * 1e-3, depth.shape)
    if dropout > 0:
        depth[rng.random(depth.shape) < dropout] = np.nan
    valid = np.isfinite(depth) & (depth > 0)
    if depth_scale is None:
        return np.where(valid, depth, 0.0).astype(np.float32)
    units = np.where(valid, np.rint(depth / depth_scale), 0.0)
    units[units > np.iinfo(np.uint16).max] = 0  # out of the sensor's range: invalid
    return units.astype(np.uint16)
