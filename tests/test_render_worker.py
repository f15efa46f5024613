"""The fake camera rendering in a worker process (camera.fake.render_process): the same
frames as rendering in the camera's thread (up to the sensor noise, drawn from another
stream), the scene painted in the parent seen by the worker, and nothing left behind."""

from __future__ import annotations

import os

import numpy as np

from cellctl.config import load_settings
from cellctl.link.motion import plan_job
from cellctl.physics.scene import TrajectoryScene
from cellctl.sim.scenarios import cell_job
from devices.fake_camera import FakeDepthCamera, footprint_margin_mm

SHARED: set[str] = set()  # the shared-memory blocks the render workers made


def _frame(render_process: bool, at_s: float) -> tuple[np.ndarray, FakeDepthCamera]:
    s = load_settings(None, [f"camera.fake.render_process={str(render_process).lower()}",
                             "camera.fake.realtime=false"])
    traj = plan_job(cell_job())
    t0 = float(traj.t[0])
    scene = TrajectoryScene(traj, raster_mm=0.1, margin_mm=footprint_margin_mm(s.camera))
    cam = FakeDepthCamera(s.camera, scene, lambda _now: t0 + at_s)
    cam.start()
    if cam._worker is not None:
        SHARED.update((cam._worker._hm_shm.name, cam._worker._out_shm.name))
    try:
        return cam.read(10.0).depth, cam
    finally:
        cam.stop()


def test_the_worker_renders_what_the_thread_renders() -> None:
    a, _ = _frame(False, 3.0)
    b, cam = _frame(True, 3.0)  # 3 s into the job: a bead painted in the parent
    valid_a, valid_b = a > 0, b > 0
    assert valid_a.sum() > 100_000
    assert (valid_a != valid_b).mean() < 0.01  # the dropouts are random, the surface is not
    both = valid_a & valid_b
    assert np.median(np.abs(a[both].astype(int) - b[both].astype(int))) <= 2  # noise only
    # the bead is there: the parent's painting reached the worker
    empty, _ = _frame(True, -5.0)
    assert np.abs(b[both & (empty > 0)].astype(int) - empty[both & (empty > 0)]).max() > 10
    # the worker's blocks are gone (only its own: another test's cell may run beside this)
    assert cam._worker is None and SHARED and not {n.lstrip("/") for n in SHARED} & set(
        os.listdir("/dev/shm"))
