"""A fake depth camera: renders the simulated part through the real camera's model.

It is a `DepthCamera` like the RealSense driver: frames of uint16 depth units with the
exposure on the PC's monotonic clock and a frame counter. Each frame:
1. the exposure instant: the next tick of `camera.fps` (real time), or now (as fast as it
   renders, `camera.fake.realtime: false`);
2. the scene's clock maps it to trajectory time (the in-process fake robot's program time);
   the scene paints what the tool has laid by then;
3. the camera pose is the true tool pose there times the mount as built: the configured
   one, off by `camera.fake.mount_error_*` (a mount the calipers got wrong, for the plane
   calibration to find), and without `camera.plane_correction` (that corrects an estimate);
4. the frame sensor (`camera.fake.sensor`) makes the depth: `model` ray casts the height map
   (cellctl.physics.heightmap_render) and the sensor model adds what a real sensor does (range
   noise, quantisation, edge smoothing, the second viewpoint's shadow, dropped pixels:
   cellctl.physics.sensor_model); `stereo` renders the two IR views and matches them with
   OpenCV's StereoSGBM (cellctl.physics.stereo), ~10x the cost;
5. the stamp it reports carries `camera.fake.timestamp_jitter_ms` of error, and a share
   `camera.fake.drop_frames` of frames is lost (the counter skips, as a device's does).

`inject` adds faults on demand: a stall (no frame for a while: the daemon's read times out)
or a dead stream.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from cellctl.config.schema import CameraSection
from cellctl.physics.scene import TrajectoryScene
from devices.camera import CameraError, CameraFrame, CameraInfo, CameraTimeout
from devices.fake_sensor import fake_intrinsics, frame_sensor_for
from devices.mount import CameraMount, tool_camera_transform

SceneClock = Callable[[float], float]  # PC time (time.monotonic) -> trajectory time


def footprint_margin_mm(camera: CameraSection, lift_mm: float = 10.0) -> float:
    """How far beyond the tool path the camera can see: what the scene's raster must cover
    so no ray leaves it (the mount's height plus a lift, times the widest ray slope)."""
    K = fake_intrinsics(camera)
    corner = np.linalg.inv(K) @ np.array([camera.width - 1.0, camera.height - 1.0, 1.0])
    slope = float(np.hypot(corner[0], corner[1]))
    height = float(np.linalg.norm(camera.mount.translation_mm)) + lift_mm
    return height * slope + 10.0


class FakeDepthCamera:
    """See the module docstring. Thread-compatible: `read` is called from one thread."""

    def __init__(self, camera: CameraSection, scene: TrajectoryScene, scene_clock: SceneClock,
                 *, now: Callable[[], float] = time.monotonic) -> None:
        self.cfg = camera
        self.scene = scene
        self.scene_clock = scene_clock
        self.mount = CameraMount(camera)
        # the mount as built: the configured one, off by the injected error (in camera axes)
        self.T_mount_error = tool_camera_transform(camera.fake.mount_error_mm,
                                                   camera.fake.mount_error_deg)
        self.K = fake_intrinsics(camera)
        # the uint16 frame is new each time: the loop (and a recorder) may still hold the
        # previous one
        self.sensor = frame_sensor_for(camera)
        self._now = now
        self._rng = np.random.default_rng(camera.fake.seed)
        self._info = CameraInfo(f"fake {camera.model.upper()}", "sim", camera.width,
                                camera.height, camera.fps, self.K, self.sensor.depth_scale_m,
                                "device")
        self._started = False
        self._next_t = 0.0
        self._counter = 0
        self._stall_until = 0.0
        self._dead: str | None = None
        self._lock = threading.Lock()
        self.rendered = 0
        self.dropped = 0
        self._worker = None  # camera.fake.render_process: devices/render_worker.py

    @property
    def info(self) -> CameraInfo:
        return self._info

    def start(self) -> None:
        if self.cfg.fake.render_process and self._worker is None:
            from devices.render_worker import RenderWorker

            self._worker = RenderWorker(self.cfg, self.scene.height_map)
        self._started = True
        self._next_t = self._now()

    def stop(self) -> None:
        self._started = False
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def inject(self, fault: str, seconds: float = 2.0) -> None:
        """'stall': deliver nothing for `seconds`; 'dead': the stream fails for good."""
        with self._lock:
            if fault == "stall":
                self._stall_until = self._now() + seconds
            elif fault == "dead":
                self._dead = "the simulated camera's stream died (injected fault)"
            else:
                raise ValueError(f"unknown camera fault {fault!r}; allowed: stall, dead")

    def read(self, timeout_s: float) -> CameraFrame:
        if not self._started:
            raise CameraError("the fake camera is not started")
        deadline = self._now() + timeout_s
        while True:
            with self._lock:
                dead, stall_until = self._dead, self._stall_until
            if dead:
                raise CameraError(dead)
            exposure = self._next_exposure()
            if exposure > deadline or stall_until > deadline:
                time.sleep(max(0.0, deadline - self._now()))
                raise CameraTimeout(f"no frame from the fake camera within {timeout_s:g} s")
            if stall_until > exposure:
                continue
            self._counter += 1
            if self._rng.random() < self.cfg.fake.drop_frames:
                self.dropped += 1
                continue
            return self._render(exposure)

    def _next_exposure(self) -> float:
        """Wait for the next frame tick (real time) and return it; or now."""
        if not self.cfg.fake.realtime:
            return self._now()
        period = 1.0 / self.cfg.fps
        now = self._now()
        if self._next_t < now - period:  # fell behind (rendering, a stall): skip ticks
            self._next_t = now
        t = self._next_t
        self._next_t += period
        if t > now:
            time.sleep(t - now)
        return t

    def _render(self, exposure: float) -> CameraFrame:
        traj_t = self.scene_clock(exposure)
        self.scene.advance_to(traj_t)
        position, orientation = self.scene.tool_at(traj_t)
        T = self.mount.uncorrected(position, orientation) @ self.T_mount_error  # as built
        if self._worker is not None:
            depth = self._worker.render(T, int(self._rng.integers(2**63)))
        else:
            depth = self.sensor.frame(self.scene.height_map, T, self._rng)
        self.rendered += 1
        stamp = exposure + 1e-3 * self.cfg.fake.timestamp_jitter_ms * self._rng.standard_normal()
        return CameraFrame(depth, self.sensor.depth_scale_m, stamp, self._counter, self._now(),
                           exposure)
