"""The analytic depth renderer (cellctl.physics.depth_render) against exact intersections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.inputs import load_frame, write_frame_npz
from cellctl.physics.beads import Bead, Surface
from cellctl.physics.depth_render import (
    camera_looking_down,
    d405_intrinsics,
    ray_depths,
    render_depth,
    sr300_intrinsics,
)
from tests import ray_truth

W, H = 848, 480
K = d405_intrinsics(W, H)


def rays(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return ray_truth.rays(T, K, W, H)


def plane_depth(T, tan_x, tan_y, offset_m):
    return ray_truth.plane_depth(T, tan_x, tan_y, offset_m, K, W, H)


def parabolic_bead_depth(T, width_mm, height_mm):
    return ray_truth.parabolic_bead_depth(T, width_mm, height_mm, K, W, H)[0]


def test_intrinsics_fields_of_view():
    for K_, w, h, hfov, vfov in ((K, W, H, 87.0, 58.0), (sr300_intrinsics(), 640, 480, 69, 54)):
        assert math.degrees(2 * math.atan(w / 2 / K_[0, 0])) == pytest.approx(hfov)
        assert math.degrees(2 * math.atan(h / 2 / K_[1, 1])) == pytest.approx(vfov)
        assert K_[0, 2] == (w - 1) / 2 and K_[1, 2] == (h - 1) / 2 and K_[2, 2] == 1.0
    assert d405_intrinsics(424, 240)[0, 0] == pytest.approx(K[0, 0] / 2)


def test_camera_looking_down_orientation():
    T = camera_looking_down(0.12, x_m=0.01, y_m=0.02)
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(T[:3, 3], [0.01, 0.02, 0.12])
    assert np.allclose(R[:, 2], [0, 0, -1])  # optical axis down
    assert np.allclose(R[:, 0], [1, 0, 0])  # columns grow along +x
    assert np.allclose(-R[:, 1], [0, 1, 0])  # image up looks along +y
    tilted = camera_looking_down(0.12, tilt_deg=5.0)[:3, 2]
    assert tilted[1] == pytest.approx(math.sin(math.radians(5.0))) and tilted[2] < 0
    yawed = camera_looking_down(0.12, yaw_deg=90.0)[:3, :3]
    assert np.allclose(yawed[:, 0], [0, 1, 0]) and np.allclose(-yawed[:, 1], [-1, 0, 0])


@pytest.mark.parametrize("T", [camera_looking_down(0.12),
                               camera_looking_down(0.12, tilt_deg=5.0, yaw_deg=20.0)])
def test_plane_is_exact(T):
    surface = Surface([], tilt_x_deg=10.0, tilt_y_deg=-5.0, offset_mm=2.0)
    ref = plane_depth(T, math.tan(math.radians(10.0)), math.tan(math.radians(-5.0)), 0.002)
    got = ray_depths(surface.z, K, T, W, H)
    assert np.isfinite(got).all()
    assert np.abs(got - ref).max() < 1e-9


@pytest.mark.parametrize("T", [camera_looking_down(0.12),
                               camera_looking_down(0.12, tilt_deg=3.0),
                               camera_looking_down(0.12, x_m=0.01, yaw_deg=30.0)])
def test_parabolic_bead_is_exact(T):
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    got = ray_depths(surface.z, K, T, W, H)
    assert np.isfinite(got).all()
    assert np.abs(got - parabolic_bead_depth(T, 7.0, 3.0)).max() < 1e-9


def test_few_iterations_leave_unconverged_pixels_invalid():
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    T = camera_looking_down(0.12)
    got = ray_depths(surface.z, K, T, W, H, iterations=3)
    ref = parabolic_bead_depth(T, 7.0, 3.0)
    assert np.isnan(got).any()
    ok = np.isfinite(got)
    assert np.abs(got[ok] - ref[ok]).max() < 1e-9  # what is returned is still right


def test_rays_that_miss_are_invalid():
    T = camera_looking_down(0.12, tilt_deg=90.0)  # optical axis horizontal: top half looks up
    d = render_depth(Surface([]).z, K, T, W, H, depth_scale=None)
    assert (d[: H // 2] == 0).all() and (d[H // 2 + 1:] > 0).all()


def test_uint16_and_float_output():
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    T = camera_looking_down(0.12)
    exact = ray_depths(surface.z, K, T, W, H)
    units = render_depth(surface.z, K, T, W, H, depth_scale=1e-4)
    assert units.dtype == np.uint16
    assert np.abs(units * 1e-4 - exact).max() <= 0.5e-4 + 1e-12
    metres = render_depth(surface.z, K, T, W, H, depth_scale=None)
    assert metres.dtype == np.float32 and np.abs(metres - exact).max() < 1e-7


def test_out_of_range_is_invalid():
    T = camera_looking_down(7.0)  # beyond 65535 x 0.1 mm
    d = render_depth(Surface([]).z, K, T, 64, 48, depth_scale=1e-4)
    assert (d == 0).all()


def test_noise_and_dropout():
    T = camera_looking_down(0.12)
    exact = ray_depths(Surface([]).z, K, T, W, H)
    d = render_depth(Surface([]).z, K, T, W, H, depth_scale=None, noise_mm=0.05,
                     dropout=0.1, rng=np.random.default_rng(1))
    holes = d == 0
    assert holes.mean() == pytest.approx(0.1, abs=0.005)
    assert np.std(d[~holes] - exact[~holes]) == pytest.approx(5e-5, rel=0.02)
    again = render_depth(Surface([]).z, K, T, W, H, depth_scale=None, noise_mm=0.05,
                         dropout=0.1)
    assert np.array_equal(again, render_depth(Surface([]).z, K, T, W, H, depth_scale=None,
                                              noise_mm=0.05, dropout=0.1))  # seeded default


def test_write_frame_npz_round_trips(tmp_path):
    T = camera_looking_down(0.12, tilt_deg=5.0)
    units = render_depth(Surface([Bead("parabolic", 7.0, 3.0)]).z, K, T, W, H)
    path = write_frame_npz(tmp_path / "f0001.npz", units, K, T, depth_scale=1e-4,
                           travel_dir=np.array([0.0, 2.0]), roi=np.array([-0.01, 0.01, 0, 0.0025]),
                           timestamp=12.5)
    frame = load_frame(path)
    assert np.allclose(frame.depth_m, units * 1e-4, atol=1e-8)
    assert np.array_equal(frame.K, K) and np.array_equal(frame.T_world_camera, T)
    assert np.allclose(frame.travel_dir, [0, 1]) and frame.roi[1] == 0.01
    assert frame.timestamp == 12.5
    metres = write_frame_npz(tmp_path / "plain", units * np.float32(1e-4), K, T)
    assert metres.name == "plain" and load_frame(metres).travel_dir is None


def test_write_frame_npz_refuses_integer_depth_without_scale(tmp_path):
    with pytest.raises(ValueError, match="depth_scale"):
        write_frame_npz(tmp_path / "f.npz", np.zeros((4, 4), np.uint16), K, np.eye(4))
