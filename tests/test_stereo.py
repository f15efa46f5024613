"""The stereo camera (cellctl.physics.stereo): depth from two rendered IR views through OpenCV's
real matcher. A flat plate comes back at its distance; a step leaves its occlusion hole on
the side the right imager (+x) cannot see; the config switches the fake camera's sensor and
refuses bad values; the render worker gives the thread's frames; the benchmark generator is
deterministic and its frames read as `cellctl profile` reads them."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import ConfigError, Settings, load_settings
from cellctl.evaluation.stereo_beads import StereoBeadCase, measure, render_case
from cellctl.inputs import load_frame
from cellctl.link.motion import plan_job
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics
from cellctl.physics.heightmap import HeightMap
from cellctl.physics.scene import TrajectoryScene
from cellctl.physics.stereo import StereoParams, StereoSensor, disparity_range, right_imager_pose
from cellctl.sim.scenarios import cell_job
from devices.fake_camera import FakeDepthCamera, footprint_margin_mm
from devices.fake_sensor import ModelSensor

W, H = 848, 480
K = d405_intrinsics(W, H)
FB = K[0, 0] * 0.018  # px m
SENSOR = StereoSensor(K, W, H)


def _plate() -> HeightMap:
    return HeightMap.empty((-110.0, 110.0), (-65.0, 65.0), 0.1)


SGBM = StereoSensor(K, W, H, StereoParams(subpixel="sgbm"))


def _plate_disparity_error(sensor: StereoSensor, z: float) -> np.ndarray:
    """Disparity read minus true (px) over a plate at z, clear of the band no search reaches."""
    depth = sensor.frame(_plate(), camera_looking_down(z), np.random.default_rng(1))
    centre = depth[60:420, 200:800]
    assert (centre > 0).mean() > 0.97
    return FB / (centre[centre > 0] * 1e-4) - FB / z


@pytest.mark.parametrize("z", [0.09, 0.11, 0.13])
def test_a_flat_plate_reads_its_distance(z: float) -> None:
    """Refined below a pixel, a plate reads within 0.06 px mean and 0.1 px RMS of disparity
    (Intel quotes 0.03-0.08 px RMS for a D4xx on a textured scene)."""
    err = _plate_disparity_error(SENSOR, z)
    assert abs(float(err.mean())) <= 0.06
    assert float(np.sqrt(np.mean(err**2))) <= 0.1


def test_sgbms_own_sub_pixel_estimate_locks_towards_whole_pixels() -> None:
    """Why the refinement: SGBM's parabola reads a plate up to 0.2 px off, by an amount that
    depends on the plate's fractional disparity (so no calibration can take it out)."""
    means = [float(_plate_disparity_error(SGBM, z).mean()) for z in (0.09, 0.13)]
    assert means[0] < -0.1 and means[1] > 0.1  # one reads far, the other near
    refined = [float(_plate_disparity_error(SENSOR, z).mean()) for z in (0.09, 0.13)]
    assert max(abs(m) for m in refined) < 0.5 * min(abs(m) for m in means)


def test_the_band_no_search_reaches_is_invalid_on_the_left() -> None:
    depth = SENSOR.frame(_plate(), camera_looking_down(0.11), np.random.default_rng(1))
    assert (depth[:, :SENSOR.min_disparity] == 0).all()
    assert (depth[60:420, W // 2:] > 0).mean() > 0.97


def test_a_step_leaves_its_hole_on_the_side_the_right_imager_cannot_see() -> None:
    hm = _plate()
    x = hm.origin_mm[0] + hm.resolution_mm * np.arange(hm.shape[1])
    hm.heights_mm[:, np.abs(x) <= 10.0] = 12.0  # a block 20 mm wide, 12 mm high, along y
    zc = 120.0
    depth = SENSOR.frame(hm, camera_looking_down(zc / 1000.0), np.random.default_rng(2))
    holes = (depth[180:300] == 0).mean(axis=0)

    def col(x_mm: float, z_mm: float) -> float:
        return K[0, 2] + K[0, 0] * x_mm / (zc - z_mm)

    # left of the block: the substrate between where the right imager's ray over the
    # block's top corner lands and the corner itself is seen by the left imager only
    hidden_x = -10.0 - 12.0 * (18.0 + 10.0) / (zc - 12.0)
    lo, hi = int(np.floor(col(hidden_x, 0.0))), int(np.ceil(col(-10.0, 12.0)))
    assert hi - lo >= 6
    assert holes[lo:hi + 1].mean() > 0.5
    # right of it the left imager sees nothing the right one cannot: no hole
    r0 = int(np.ceil(col(10.0, 12.0)))
    assert holes[r0:r0 + (hi - lo)].mean() < 0.05
    band = SENSOR.min_disparity + SENSOR.num_disparities  # (no search reaches these)
    assert holes[band:lo - 8].mean() < 0.01 and holes[hi + 8:r0 - 8].mean() < 0.01


def test_the_right_imager_sits_along_the_left_ones_x() -> None:
    T = camera_looking_down(0.1, yaw_deg=30.0)
    Tr = right_imager_pose(T, 18.0)
    assert np.allclose(Tr[:3, :3], T[:3, :3])
    assert np.allclose(np.linalg.inv(T) @ Tr[:, 3], [0.018, 0.0, 0.0, 1.0])
    d_min, n = disparity_range(K[0, 0], StereoParams())
    assert d_min <= FB / 0.20 and d_min + n >= FB / 0.08 and n % 16 == 0


def _fake(*sets: str, at_s: float = 3.0) -> FakeDepthCamera:
    s = load_settings(None, ["camera.fake.realtime=false", *sets])
    traj = plan_job(cell_job())
    t0 = float(traj.t[0])
    scene = TrajectoryScene(traj, raster_mm=0.1, margin_mm=footprint_margin_mm(s.camera))
    return FakeDepthCamera(s.camera, scene, lambda _now: t0 + at_s)


def test_the_config_switches_the_sensor() -> None:
    assert Settings().camera.fake.sensor == "model"
    assert isinstance(_fake().sensor, ModelSensor)
    cam = _fake("camera.fake.sensor=stereo", "camera.fake.stereo_block=7")
    assert isinstance(cam.sensor, StereoSensor) and cam.sensor.params.block == 7
    assert cam.sensor.params.subpixel == "refined"
    assert _fake("camera.fake.sensor=stereo",
                 "camera.fake.stereo_subpixel=sgbm").sensor.params.subpixel == "sgbm"
    assert cam.info.depth_scale_m == 1e-4


@pytest.mark.parametrize(("override", "says"), [
    ("camera.fake.sensor=sgbm", "'model' or 'stereo'"),
    ("camera.fake.stereo_block=6", "5 or 7"),
    ("camera.fake.stereo_subpixel=lk", "'refined' or 'sgbm'"),
])
def test_bad_stereo_settings_are_refused(override: str, says: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_settings(None, [override])
    assert override.split("=")[0] in str(exc.value) and says in str(exc.value)


def test_a_search_range_that_ends_before_it_starts_is_refused() -> None:
    with pytest.raises(ConfigError) as exc:
        load_settings(None, ["camera.fake.stereo_near_m=0.12", "camera.fake.stereo_far_m=0.1"])
    assert "camera.fake.stereo_far_m" in str(exc.value)
    assert "must be above stereo_near_m (0.12)" in str(exc.value)


def test_stereo_needs_a_stereo_camera() -> None:
    with pytest.raises(ConfigError) as exc:
        load_settings(None, ["camera.fake.sensor=stereo", "camera.model=sr300",
                             "camera.width=640"])
    assert "camera.fake.sensor" in str(exc.value) and "coded light" in str(exc.value)


def _read(cam: FakeDepthCamera) -> np.ndarray:
    cam.start()
    try:
        return cam.read(30.0).depth
    finally:
        cam.stop()


def test_the_render_worker_gives_the_threads_stereo_frame() -> None:
    a = _read(_fake("camera.fake.sensor=stereo"))
    worker = _fake("camera.fake.sensor=stereo", "camera.fake.render_process=true")
    b = _read(worker)
    valid_a, valid_b = a > 0, b > 0
    assert valid_a.mean() > 0.8
    # the IR noise comes from another stream: the matcher disagrees at a few pixels only,
    # and the sub-pixel refinement by its noise (0.05-0.08 px, 1-2 depth units here)
    assert (valid_a != valid_b).mean() < 0.02
    both = valid_a & valid_b
    diff = a[both].astype(int) - b[both].astype(int)
    assert abs(float(diff.mean())) < 0.5 and np.median(np.abs(diff)) <= 2
    assert (np.abs(diff) > 10).mean() < 0.01
    assert worker._worker is None


def test_the_generator_is_deterministic_and_its_frames_read_as_profile_reads_them(
        tmp_path) -> None:
    case = StereoBeadCase("cosine", 7.0, 3.0, 110.0, "along", 5, seed=4, offset_mm=0.3)
    f1, f2 = render_case(case), render_case(case)
    assert f1.depth.dtype == np.uint16 and np.array_equal(f1.depth, f2.depth)
    assert case.area_mm2 == pytest.approx(2.0 / np.pi * 21.0)
    loaded = load_frame(f1.write(tmp_path / "bead.npz"))
    assert np.array_equal(loaded.depth_m, f1.depth_m)
    assert np.allclose(loaded.travel_dir, [1.0, 0.0])
    prof = measure(f1, Settings().profiler)
    assert prof.ok, prof.reason
    assert prof.width_mm == pytest.approx(7.0, abs=2.0)  # uncalibrated: matcher artefacts
    assert prof.height_mm == pytest.approx(3.0, abs=1.0)
    other = render_case(StereoBeadCase("cosine", 7.0, 3.0, 110.0, "along", 5, seed=5,
                                       offset_mm=0.3))
    assert not np.array_equal(other.depth, f1.depth)  # the seed picks texture and noise

