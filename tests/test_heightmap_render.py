"""The fast HeightMap ray caster (cellctl.physics.heightmap_render) against closed forms and
against the exact renderer.

Measured here (D405 intrinsics, camera 0.12 m up; a window of the 848x480 image around the
optical axis, so the rasters stay small):
- 7 x 3 mm parabolic bead, 0.05 mm raster (its toes off the grid nodes), against the closed
  form: max 21-24 um, RMS 0.2-0.3 um, straight down / tilted 20 deg and yawed 25 deg; the
  max sits at the toes, where bilinear interpolation rounds the kink between substrate and
  flank over one cell; off the toes it is 1-3 um.
- a tilted plane: within 0.3 um (OpenCV's 1/32-cell interpolation weights), 0.02 um exact.
- a rasterised two-bead scene (0.1 mm) against ray_depths of the same raster: max ~2 um
  (1/32-cell weights), < 0.3 um with exact=True; against ray_depths of the true surface:
  max ~45 um at the toes, RMS ~1 um.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.physics.beads import Bead, Surface
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics, ray_depths
from cellctl.physics.heightmap import HeightMap
from cellctl.physics.heightmap_render import HeightMapRenderer
from tests import ray_truth

FULL_W, FULL_H = 848, 480
W, H = 200, 150  # a window of the D405 image around its principal point
K = d405_intrinsics(FULL_W, FULL_H)
K[0, 2] -= (FULL_W - W) / 2
K[1, 2] -= (FULL_H - H) / 2


def rays(T: np.ndarray, K: np.ndarray = K, w: int = W, h: int = H):
    return ray_truth.rays(T, K, w, h)


def plane_depth(T, tan_x, tan_y, offset_m, K=K, w=W, h=H):
    return ray_truth.plane_depth(T, tan_x, tan_y, offset_m, K, w, h)


def parabolic_bead_depth(T, width_mm, height_mm):
    return ray_truth.parabolic_bead_depth(T, width_mm, height_mm, K, W, H)


def looking_at_origin(height_m: float, tilt_deg: float = 0.0, yaw_deg: float = 0.0):
    """A camera whose optical axis meets the substrate at the world origin."""
    T = camera_looking_down(height_m, tilt_deg=tilt_deg, yaw_deg=yaw_deg)
    T[:3, 3] -= height_m * T[:3, 2] / -T[2, 2]
    T[2, 3] = height_m
    return T


@pytest.fixture(scope="module")
def bead_raster() -> HeightMap:
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    # origin off the bead's toes (x = +-3.5 mm), so they fall inside cells, as in general
    return HeightMap.from_surface(surface.z, (-40.0317, 40.0), (-40.0, 40.0), 0.05)


def test_flat_substrate_is_the_plane_exactly():
    hm = HeightMap.empty((-80.0, 80.0), (-80.0, 80.0), 0.1, base_mm=1.5)
    for T in (looking_at_origin(0.12), looking_at_origin(0.12, tilt_deg=20.0, yaw_deg=30.0)):
        got = HeightMapRenderer(K, W, H).render(hm, T)
        assert got.dtype == np.float32 and got.shape == (H, W)
        assert np.abs(got - plane_depth(T, 0.0, 0.0, 1.5e-3)).max() < 5e-8  # float32 ulps


@pytest.mark.parametrize("exact, tol_m", [(False, 0.5e-6), (True, 0.05e-6)])
def test_tilted_plane_every_pixel_iterated(exact, tol_m):
    """Nothing is at the start height: every pixel goes through the iteration."""
    plane = Surface([], tilt_x_deg=10.0, tilt_y_deg=-5.0, offset_mm=2.0)
    hm = HeightMap.from_surface(plane.z, (-60.0, 60.0), (-60.0, 60.0), 0.1)
    T = looking_at_origin(0.12, tilt_deg=20.0, yaw_deg=25.0)
    ref = plane_depth(T, math.tan(math.radians(10.0)), math.tan(math.radians(-5.0)), 2e-3)
    got = HeightMapRenderer(K, W, H, exact=exact).render(hm, T)
    assert np.isfinite(got).all()
    assert np.abs(got - ref).max() < tol_m


@pytest.mark.parametrize("T", [looking_at_origin(0.12),
                               looking_at_origin(0.12, tilt_deg=20.0, yaw_deg=25.0),
                               looking_at_origin(0.12, tilt_deg=5.0, yaw_deg=90.0)])
def test_parabolic_bead_against_the_closed_form(bead_raster, T):
    got = HeightMapRenderer(K, W, H).render(bead_raster, T)
    ref, x_hit = parabolic_bead_depth(T, 7.0, 3.0)
    assert np.isfinite(got).all()
    err = np.abs(got - ref)
    assert err.max() < 30e-6  # the toes: bilinear across the kink, ~slope x cell / 4
    assert np.sqrt(np.mean(err**2)) < 3e-6  # (the toes' share of the pixels sets this)
    off_toes = np.abs(np.abs(x_hit) - 3.5) > 0.1
    assert err[off_toes].max() < 1e-6


def test_against_the_exact_renderer_on_a_rasterised_scene():
    surface = Surface([Bead("parabolic", 6.0, 2.0, centre_mm=-3.0),
                       Bead("cosine", 5.0, 1.5, centre_mm=3.5, yaw_deg=15.0)],
                      tilt_x_deg=3.0)
    hm = HeightMap.from_surface(surface.z, (-45.0, 45.0), (-45.0, 45.0), 0.1)
    T = looking_at_origin(0.12, tilt_deg=20.0, yaw_deg=25.0)
    fast = HeightMapRenderer(K, W, H).render(hm, T).astype(float)
    exact = HeightMapRenderer(K, W, H, exact=True).render(hm, T).astype(float)
    same_raster = ray_depths(hm.z_at, K, T, W, H)
    truth = ray_depths(surface.z, K, T, W, H)
    assert np.isfinite(fast).all() and np.isfinite(exact).all()
    ok = np.isfinite(same_raster)  # plain iteration may not converge on steep flanks
    assert ok.mean() > 0.99
    assert np.abs(fast - same_raster)[ok].max() < 3e-6
    assert np.abs(exact - same_raster)[ok].max() < 0.3e-6
    ok = np.isfinite(truth)
    err = np.abs(fast - truth)[ok]
    assert err.max() < 60e-6 and np.sqrt(np.mean(err**2)) < 3e-6


def march_first_hit(hm: HeightMap, T: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                    z_max: float) -> np.ndarray:
    """Camera depth of the first crossing down each ray: 20 um steps from above the top,
    then bisection inside the first step that ends in the material. Slow, but sure (for
    material thicker than 20 um along the ray)."""
    r, c = rays(T)
    w = r[rows, cols]
    x0, y0 = 1e3 * c[0] - 1e3 * c[2] * w[:, 0] / w[:, 2], 1e3 * c[1] - 1e3 * c[2] * w[:, 1] / w[:, 2]
    dx, dy = w[:, 0] / w[:, 2], w[:, 1] / w[:, 2]

    def inside(z: np.ndarray) -> np.ndarray:
        return hm.z_at(x0[:, None] + z * dx[:, None], y0[:, None] + z * dy[:, None]) >= z

    z = np.arange(z_max + 0.01, -0.05, -0.02)[None, :]  # down through the substrate
    sunk = inside(z)
    assert sunk.any(axis=1).all() and not sunk[:, 0].any()
    first = np.argmax(sunk, axis=1)
    hi, lo = z[0, first - 1], z[0, first]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        sunk = inside(mid[:, None])[:, 0]
        lo, hi = np.where(sunk, mid, lo), np.where(sunk, hi, mid)
    return 1e-3 * (0.5 * (lo + hi) - 1e3 * c[2]) / w[:, 2]


@pytest.mark.parametrize("shape, occlusion", [("parabolic", True), ("box", True),
                                              ("box", False)])
def test_steep_flanks_seen_obliquely_give_the_first_hit(shape, occlusion):
    """Slope x off-nadir tangent > 1 on the far flank: plain iteration diverges there, and the
    ground just behind the bead is hidden by it. Checked by marching down every ray that
    passes over the bead; without the occlusion check the hidden ground shows through."""
    hm = HeightMap.from_surface(Surface([Bead(shape, 7.0, 3.0)]).z, (-60.0, 60.0),
                                (-60.0, 60.0), 0.1)
    T = looking_at_origin(0.12, tilt_deg=35.0, yaw_deg=90.0)  # looking across the bead
    got = HeightMapRenderer(K, W, H, occlusion=occlusion).render(hm, T)
    assert np.isfinite(got).all()
    r, c = rays(T)
    t_ground = -c[2] / r[..., 2]
    x_ground = 1e3 * (c[0] + t_ground * r[..., 0])
    rows, cols = np.nonzero(np.abs(x_ground) < 3.5 + 3.0 * 1.2)  # the rays over the bead
    err = np.abs(got[rows, cols] - march_first_hit(hm, T, rows, cols, 3.0))
    if occlusion:
        assert err.max() < 3e-6
    else:
        assert err.max() > 1e-3  # the ground behind the bead, a millimetre or more too far


def test_off_the_raster_is_nan():
    hm = HeightMap.empty((-10.0, 10.0), (-5.0, 5.0), 0.1, base_mm=0.0)
    T = looking_at_origin(0.12)
    got = HeightMapRenderer(K, W, H).render(hm, T)
    r, c = rays(T)
    t = -c[2] / r[..., 2]
    x, y = 1e3 * (c[0] + t * r[..., 0]), 1e3 * (c[1] + t * r[..., 1])
    inside = (np.abs(x) < 10.0 - 0.1) & (np.abs(y) < 5.0 - 0.1)
    outside = (np.abs(x) > 10.0) | (np.abs(y) > 5.0)
    assert inside.any() and outside.any()
    assert np.isfinite(got[inside]).all() and np.isnan(got[outside]).all()


def test_rays_up_and_hits_behind_the_camera_are_nan():
    hm = HeightMap.empty((-300.0, 300.0), (-300.0, 300.0), 1.0)
    T = camera_looking_down(0.12, tilt_deg=90.0)  # optical axis horizontal: top half looks up
    K_full = d405_intrinsics(FULL_W, FULL_H)
    got = HeightMapRenderer(K_full, FULL_W, FULL_H).render(hm, T)
    assert np.isnan(got[: FULL_H // 2]).all()
    steep = np.arange(FULL_H) > K_full[1, 2] + K_full[1, 1] * 0.12 / 0.28  # hit within 280 mm
    assert np.isfinite(got[steep]).all()
    below = HeightMap.empty((-100.0, 100.0), (-100.0, 100.0), 1.0, base_mm=130.0)
    assert np.isnan(HeightMapRenderer(K, W, H).render(below, camera_looking_down(0.12))).all()


def test_rays_the_iteration_cannot_settle_are_bracketed(bead_raster):
    """One secant step settles nothing off the substrate; those rays go to the bracketing
    search, and still come out right."""
    T = looking_at_origin(0.12, tilt_deg=10.0)
    got = HeightMapRenderer(K, W, H, max_iterations=1, occlusion=False).render(bead_raster, T)
    ref, x_hit = parabolic_bead_depth(T, 7.0, 3.0)
    assert np.isfinite(got).all()
    off_toes = np.abs(np.abs(x_hit) - 3.5) > 0.1
    assert np.abs(got - ref)[off_toes].max() < 2e-6
    assert np.abs(got - ref).max() < 30e-6


def test_any_start_height_finds_the_same_hits(bead_raster):
    """The start plane only decides which rays need iterating: from 1 mm up every ray
    iterates, down to the substrate too."""
    T = looking_at_origin(0.12, tilt_deg=10.0)
    renderer = HeightMapRenderer(K, W, H)
    default = renderer.render(bead_raster, T).copy()
    high = renderer.render(bead_raster, T, z_start_mm=1.0)
    assert np.isfinite(high).all()
    assert np.abs(high - default).max() < 3e-6


def test_out_buffer_is_filled_and_returned(bead_raster):
    renderer = HeightMapRenderer(K, W, H)
    out = np.full((H, W), -1.0, np.float32)
    T = looking_at_origin(0.12)
    assert renderer.render(bead_raster, T, out=out) is out
    assert np.array_equal(out, renderer.render(bead_raster, T))
