"""The fake depth camera: a DepthCamera that renders the simulated part through the real
camera's model (devices/fake_camera.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cellctl.config import load_settings
from cellctl.link.jobs import Job
from cellctl.link.motion import plan_job
from cellctl.physics.scene import TrajectoryScene
from cellctl.profiler.frame import profile_frame
from devices.camera import CameraError, CameraTimeout, DepthCamera
from devices.factory import make_camera
from devices.fake_camera import FakeDepthCamera, footprint_margin_mm
from devices.mount import CameraMount

JOB = Job.model_validate({"name": "one", "speed_mm_s": 20.0, "width_mm": 6.0, "layers": [
    {"height_mm": 2.0, "beads": [{"id": 1, "points": [[0, 0], [0, 60]]}]}]})
TRAJ = plan_job(JOB)
BEAD_START = next(e.t for e in TRAJ.events if e.kind == "bead_start")


def camera(*sets: str, at_s: float = 2.0) -> FakeDepthCamera:
    """A camera whose clock puts the tool `at_s` seconds into the bead when it starts."""
    settings = load_settings(None, ["camera.fake.realtime=false", *sets])
    scene = TrajectoryScene(TRAJ, margin_mm=footprint_margin_mm(settings.camera))
    t0 = time.monotonic()
    cam = FakeDepthCamera(settings.camera, scene, lambda pc: BEAD_START + at_s + (pc - t0))
    cam.start()
    return cam


def test_it_is_a_depth_camera_with_the_models_stream() -> None:
    cam = camera()
    assert isinstance(cam, DepthCamera)
    info = cam.info
    assert (info.width, info.height, info.depth_scale_m) == (848, 480, 1e-4)
    assert info.K[0, 0] == pytest.approx(446.8, abs=0.5)  # the D405's 87 degree field of view
    sr = camera("camera.model=sr300", "camera.width=640", "camera.height=480").info
    assert sr.K[0, 0] == pytest.approx(465.9, abs=0.5)


def test_frames_show_the_bead_laid_behind_the_nozzle_and_the_profiler_measures_it() -> None:
    cam = camera(at_s=2.0)  # 40 mm of the bead laid (ramp: a little less)
    frame = cam.read(1.0)
    assert frame.depth.dtype == np.uint16 and frame.depth.shape == (480, 848)
    assert frame.counter == 1 and frame.pc_t <= frame.arrival_pc_t
    depth = frame.depth_m()
    assert np.isfinite(depth).mean() > 0.85  # shadow, the stereo band and dropouts only
    traj_t = cam.scene.t
    position, orientation = cam.scene.tool_at(traj_t)
    T = CameraMount(cam.cfg).world_camera(position, orientation)
    settings = load_settings(None, [])
    from cellctl.profiler.frame import SliceGeometry

    y_behind = position[1] - 15.0  # 15 mm behind the nozzle: laid
    geom = SliceGeometry(np.array([0.0, y_behind / 1000.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                         np.array([1.0, 0.0, 0.0]), 1.25e-3, 15e-3)
    prof = profile_frame(depth, cam.K, T, settings.profiler, geometry=geom)
    assert prof.ok, prof.reason
    assert prof.width_mm == pytest.approx(6.0, abs=0.4)
    assert prof.height_mm == pytest.approx(2.0, abs=0.15)
    ahead = SliceGeometry(np.array([0.0, (position[1] + 15.0) / 1000.0, 0.0]),
                          geom.along, geom.across, 1.25e-3, 15e-3)
    assert not profile_frame(depth, cam.K, T, settings.profiler, geometry=ahead).ok  # not laid


def test_depth_is_quantised_to_the_configured_unit() -> None:
    frame = camera("camera.depth_units_m=0.0005").read(1.0)
    assert frame.depth_scale_m == 0.0005
    valid = frame.depth[frame.depth > 0].astype(float) * 0.0005
    assert valid.min() > 0.08 and valid.max() < 0.105  # 95 mm over the substrate


def test_dropped_frames_skip_the_counter_like_a_device() -> None:
    cam = camera("camera.fake.drop_frames=0.5", "camera.fake.seed=3")
    counters = [cam.read(1.0).counter for _ in range(20)]
    assert counters == sorted(counters) and len(set(counters)) == 20
    assert counters[-1] - 20 == cam.dropped > 0


def test_real_time_paces_frames_at_the_configured_fps() -> None:
    settings = load_settings(None, ["camera.fps=30"])
    scene = TrajectoryScene(TRAJ, margin_mm=footprint_margin_mm(settings.camera))
    cam = FakeDepthCamera(settings.camera, scene, lambda pc: BEAD_START)
    cam.start()
    cam.read(1.0)  # the first render builds the noise bank: it may fall behind a tick
    stamps = [cam.read(1.0).device_t for _ in range(8)]
    assert np.diff(stamps) == pytest.approx(1 / 30, abs=1e-9)  # the ticks, exactly


def test_injected_faults() -> None:
    cam = camera()
    cam.inject("stall", 5.0)
    with pytest.raises(CameraTimeout, match="within 0.05 s"):
        cam.read(0.05)
    cam.inject("dead")
    with pytest.raises(CameraError, match="died"):
        cam.read(0.05)
    with pytest.raises(ValueError, match="allowed: stall, dead"):
        cam.inject("smoke")


def test_the_factory_picks_the_driver_and_explains_what_the_fake_needs() -> None:
    settings = load_settings(None, [])
    with pytest.raises(CameraError, match="renders the simulated cell"):
        make_camera(settings.camera)
    scene = TrajectoryScene(TRAJ, margin_mm=50.0)
    assert isinstance(make_camera(settings.camera, scene=scene, scene_clock=lambda t: 0.0),
                      FakeDepthCamera)
    from devices.realsense import RealSenseCamera

    real = load_settings(None, ["camera.driver=realsense"])
    assert isinstance(make_camera(real.camera), RealSenseCamera)
    with pytest.raises(CameraError, match="no IR projector"):
        make_camera(load_settings(None, ["camera.driver=realsense",
                                         "camera.realsense.laser_power=100"]).camera)
