"""Depth frame to slice profile: crop, deproject, bead frame (cellctl.profiler.frame)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.physics.beads import Bead, Surface
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics, render_depth
from cellctl.profiler import PARABOLIC, ProfilerParams
from cellctl.profiler.frame import crop_box, frame_slice_points, profile_frame, slice_geometry
from devices.camera import CameraFrame

W, H = 848, 480
K = d405_intrinsics(W, H)
PARAMS = ProfilerParams()
WIDTH, HEIGHT = 7.0, 3.0


def bead_in_world(travel_deg: float = 90.0, centre_mm: float = 0.0):
    """World-mm surface of the 7 x 3 mm parabolic bead running along travel_deg (from +x)
    through the world origin, with its centre `centre_mm` across (bead-frame x)."""
    surface = Surface([Bead("parabolic", WIDTH, HEIGHT, centre_mm=centre_mm)])
    c, s = math.cos(math.radians(travel_deg)), math.sin(math.radians(travel_deg))

    def z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return surface.z(x * s - y * c, x * c + y * s)  # across = (s, -c), along = (c, s)

    return z


def travel(deg: float) -> np.ndarray:
    return np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])


def depth_m(surface, T, **kw) -> np.ndarray:
    return render_depth(surface, K, T, W, H, depth_scale=None, **kw)


def assert_bead(prof, centre_mm: float = 0.0) -> None:
    assert prof.ok, prof.reason
    assert abs(prof.width_mm - WIDTH) < 0.1
    assert abs(prof.height_mm - HEIGHT) < 0.05
    assert abs(prof.centre_mm - centre_mm) < 0.1


def test_straight_down_recovers_the_bead():
    T = camera_looking_down(0.12)
    prof = profile_frame(depth_m(bead_in_world(), T), K, T, PARAMS, shape=PARABOLIC)
    assert_bead(prof)
    assert prof.y_mm == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("deg", [0.0, 30.0, 90.0, 135.0])
def test_travel_direction(deg):
    T = camera_looking_down(0.12, x_m=0.002, y_m=-0.001)
    d = depth_m(bead_in_world(deg), T)
    prof = profile_frame(d, K, T, PARAMS, travel_dir=travel(deg), shape=PARABOLIC)
    # the slice centre (2, -1) mm sits off the bead axis by its across component
    across = np.array([math.sin(math.radians(deg)), -math.cos(math.radians(deg))])
    assert_bead(prof, centre_mm=-float(np.array([2.0, -1.0]) @ across))
    assert prof.y_mm == pytest.approx(float(np.array([2.0, -1.0]) @ travel(deg)), abs=1e-9)


def test_explicit_roi_centres_the_slice_on_it():
    T = camera_looking_down(0.12)
    d = depth_m(bead_in_world(centre_mm=4.0), T)
    roi = np.array([-0.011, 0.019, 0.005, 0.0075])  # 30 mm across, 2.5 mm along, x centre 4 mm
    prof = profile_frame(d, K, T, PARAMS, roi=roi, shape=PARABOLIC)
    assert_bead(prof, centre_mm=0.0)
    assert prof.y_mm == pytest.approx(6.25)


def test_tilted_camera_along_travel():
    T = camera_looking_down(0.12, tilt_deg=5.0)  # looks 10.5 mm ahead along the bead
    prof = profile_frame(depth_m(bead_in_world(), T), K, T, PARAMS, shape=PARABOLIC)
    assert_bead(prof)
    assert prof.y_mm == pytest.approx(120.0 * math.tan(math.radians(5.0)), rel=1e-9)


def test_tilted_camera_across_travel():
    T = camera_looking_down(0.12, tilt_deg=5.0, yaw_deg=90.0)  # aims at x = -10.5 mm
    aim = -120.0 * math.tan(math.radians(5.0))
    prof = profile_frame(depth_m(bead_in_world(centre_mm=aim), T), K, T, PARAMS,
                         shape=PARABOLIC)
    assert_bead(prof, centre_mm=0.0)


@pytest.mark.parametrize("scale", [1e-4, None])
def test_uint16_and_float_depth(scale):
    T = camera_looking_down(0.12)
    d = render_depth(bead_in_world(), K, T, W, H, depth_scale=scale)
    assert d.dtype == (np.uint16 if scale else np.float32)
    metres = d.astype(np.float32) * np.float32(scale) if scale else d
    assert_bead(profile_frame(metres, K, T, PARAMS, shape=PARABOLIC))


def test_raw_units_convert_only_the_crop_and_give_the_same_profile():
    """The daemon hands the device's raw frame and its scale: the crop alone is converted,
    exactly as CameraFrame.depth_m converts the whole frame, so the slice is the same."""
    T = camera_looking_down(0.12)
    raw = render_depth(bead_in_world(), K, T, W, H, depth_scale=1e-4, noise_mm=0.05,
                       rng=np.random.default_rng(3))
    raw[240, 400:420] = 0  # no depth there
    metres = CameraFrame(raw, 1e-4, 0.0, 1, 0.0).depth_m()
    a = profile_frame(metres, K, T, PARAMS, shape=PARABOLIC)
    b = profile_frame(raw, K, T, PARAMS, shape=PARABOLIC, depth_scale_m=1e-4)
    assert_bead(b)
    assert b.to_dict() == a.to_dict()
    pa = frame_slice_points(metres, K, T, PARAMS)
    pb = frame_slice_points(raw, K, T, PARAMS, depth_scale_m=1e-4)
    assert np.array_equal(pa[0], pb[0])


def test_dropout_and_noise():
    T = camera_looking_down(0.12)
    d = depth_m(bead_in_world(), T, dropout=0.05, noise_mm=0.01, rng=np.random.default_rng(3))
    full = frame_slice_points(depth_m(bead_in_world(), T), K, T, PARAMS)[0]
    prof = profile_frame(d, K, T, PARAMS, shape=PARABOLIC)
    assert_bead(prof)
    assert 0.9 * full.shape[0] < prof.n_points < 0.99 * full.shape[0]


def test_nan_and_zero_pixels_are_ignored():
    T = camera_looking_down(0.12)
    d = depth_m(bead_in_world(), T)
    rows, cols = crop_box(slice_geometry(T, span_mm=15, slice_mm=2.5), K, T, d.shape)
    n_valid = int((d[rows, cols] > 0).sum())
    d[rows.start:rows.start + 4, :] = np.nan
    d[:, cols.start:cols.start + 10] = 0.0
    d[rows.stop - 3, cols.stop - 20] = -1.0
    pts, _ = frame_slice_points(d, K, T, PARAMS)
    assert np.isfinite(pts).all()
    assert pts.shape[0] < n_valid
    assert_bead(profile_frame(d, K, T, PARAMS, shape=PARABOLIC))


def test_points_are_in_the_slice_rectangle_in_mm():
    T = camera_looking_down(0.12, x_m=0.003)
    pts, y_mm = frame_slice_points(depth_m(bead_in_world(30.0), T), K, T, PARAMS,
                                   travel_dir=travel(30.0))
    assert np.abs(pts[:, 0]).max() <= PARAMS.span_mm
    assert np.abs(pts[:, 0]).max() > PARAMS.span_mm - 0.5
    assert np.abs(pts[:, 1]).max() <= PARAMS.slice_mm / 2
    assert pts[:, 2].min() == pytest.approx(0.0, abs=1e-4)
    assert pts[:, 2].max() == pytest.approx(HEIGHT, abs=0.01)
    assert y_mm == pytest.approx(3.0 * math.cos(math.radians(30.0)))


def test_crop_is_a_small_part_of_the_frame():
    T = camera_looking_down(0.12)
    geom = slice_geometry(T, span_mm=15, slice_mm=2.5)
    rows, cols = crop_box(geom, K, T, (H, W))
    assert (rows.stop - rows.start) * (cols.stop - cols.start) < 0.02 * W * H
    # the slice centre projects to the image centre
    assert rows.start < K[1, 2] < rows.stop and cols.start < K[0, 2] < cols.stop


def test_plane_correction_is_applied_first():
    T = camera_looking_down(0.12)
    d = depth_m(bead_in_world(), T)
    wrong = T.copy()
    wrong[2, 3] += 0.001  # calibration 1 mm too high
    correction = np.eye(4)
    correction[2, 3] = -0.001
    prof = profile_frame(d, K, wrong, PARAMS, plane_correction=correction, shape=PARABOLIC)
    assert_bead(prof)
    pts, _ = frame_slice_points(d, K, wrong, PARAMS, plane_correction=correction)
    assert pts[:, 2].min() == pytest.approx(0.0, abs=1e-4)


def test_flat_frame_has_no_bead():
    T = camera_looking_down(0.12)
    prof = profile_frame(depth_m(Surface([]).z, T), K, T, PARAMS)
    assert not prof.ok
    assert "no bead" in prof.reason


@pytest.mark.parametrize("value", [0.0, np.nan])
def test_empty_frame_has_no_bead(value):
    T = camera_looking_down(0.12)
    prof = profile_frame(np.full((H, W), value, np.float32), K, T, PARAMS)
    assert not prof.ok
    assert "no bead" in prof.reason and "no valid depth" in prof.reason


def look(axis: list[float]) -> np.ndarray:
    """A camera at 0.12 m whose optical axis points along `axis` (world)."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.cross([0.3, 0.5, 0.8], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = (0.0, 0.0, 0.12)
    return T


@pytest.mark.parametrize("axis", [[0, 0, 1], [1, 0, 0], [0.6, 0.0, 0.8]])
def test_camera_not_looking_down(axis):
    d = np.full((H, W), 0.12, np.float32)
    prof = profile_frame(d, K, look(axis), PARAMS)
    assert not prof.ok
    assert "optical axis" in prof.reason and "down" in prof.reason


def test_camera_below_the_substrate():
    T = camera_looking_down(-0.05)
    prof = profile_frame(np.full((H, W), 0.1, np.float32), K, T, PARAMS)
    assert not prof.ok
    assert "behind the camera" in prof.reason


def test_roi_outside_the_image():
    T = camera_looking_down(0.12)
    roi = np.array([0.5, 0.53, 0.0, 0.0025])
    prof = profile_frame(depth_m(bead_in_world(), T), K, T, PARAMS, roi=roi)
    assert not prof.ok
    assert "outside" in prof.reason and "image" in prof.reason


def test_roi_behind_the_camera():
    prof = profile_frame(np.full((H, W), 0.1, np.float32), K, look([0, 0, 1]), PARAMS,
                         roi=np.array([-0.015, 0.015, 0.0, 0.0025]))
    assert not prof.ok
    assert "behind the camera" in prof.reason


@pytest.mark.parametrize("kw", [{"travel_dir": np.array([0.0, 0.0])},
                                {"travel_dir": np.array([np.nan, 1.0])},
                                {"roi": np.array([0.01, -0.01, 0.0, 0.0025])},
                                {"roi": np.array([0.0, 0.01, 0.0])}])
def test_bad_slice_arguments_fail_with_a_reason(kw):
    T = camera_looking_down(0.12)
    prof = profile_frame(np.full((H, W), 0.12, np.float32), K, T, PARAMS, **kw)
    assert not prof.ok
    assert ("travel_dir" in prof.reason) or ("roi" in prof.reason)


def test_bad_arrays_fail_with_a_reason():
    T = camera_looking_down(0.12)
    assert "HxW" in profile_frame(np.zeros(10), K, T, PARAMS).reason
    assert "K" in profile_frame(np.zeros((H, W)), np.eye(2), T, PARAMS).reason
    bad_T = T.copy()
    bad_T[0, 3] = np.nan
    assert "T_world_camera" in profile_frame(np.zeros((H, W)), K, bad_T, PARAMS).reason


def test_slice_geometry_axes():
    geom = slice_geometry(camera_looking_down(0.1, x_m=0.01, y_m=0.02), span_mm=15,
                          slice_mm=2.5, travel_dir=np.array([0.0, -2.0]))
    assert np.allclose(geom.along, [0, -1, 0]) and np.allclose(geom.across, [-1, 0, 0])
    assert np.allclose(geom.origin, [0.01, 0.02, 0.0])
    assert geom.half_along_m == pytest.approx(0.00125) and geom.half_across_m == 0.015
    assert geom.y_mm == pytest.approx(-20.0)
    roi = slice_geometry(np.eye(4), roi=np.array([0.0, 0.03, 0.0, 0.01]), span_mm=15,
                         slice_mm=2.5, travel_dir=travel(30.0))
    assert np.allclose(roi.origin, [0.015, 0.005, 0.0])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert roi.half_along_m == pytest.approx(0.5 * (0.03 * c + 0.01 * s))
    assert roi.half_across_m == pytest.approx(0.5 * (0.03 * s + 0.01 * c))


def test_previous_only_warm_starts():
    T = camera_looking_down(0.12)
    d = depth_m(bead_in_world(), T)
    first = profile_frame(d, K, T, PARAMS, shape=PARABOLIC)
    again = profile_frame(d, K, T, PARAMS, shape=PARABOLIC, previous=first)
    assert again.width_mm == pytest.approx(first.width_mm, abs=1e-3)


def test_yawed_bead_far_from_the_origin_keeps_its_centre():
    # profile_slice pivots its de-yaw on y_mm: the points' y must be measured like y_mm
    T = camera_looking_down(0.12, y_m=0.05)
    slope = math.tan(math.radians(8.0))
    yawed = Bead("parabolic", WIDTH, HEIGHT, centre_mm=lambda y: slope * (y - 50.0))
    d = depth_m(Surface([yawed]).z, T)
    prof = profile_frame(d, K, T, PARAMS, shape=PARABOLIC)
    assert prof.ok and prof.y_mm == pytest.approx(50.0)
    assert prof.yaw_deg == pytest.approx(8.0, abs=0.5)
    assert abs(prof.centre_mm) < 0.05
