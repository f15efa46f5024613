"""The fake camera's rendering in a process of its own (`camera.fake.render_process: true`).

Rendering a frame of the simulated part costs ~7 ms of numpy and OpenCV, most of a core at
90 fps. In the daemon's process that work holds the GIL in pieces and delays the daemon's
own loop: the simulation would measure itself, not the daemon. A real camera driver only
copies a finished frame. So the scene's height map lives in shared memory, painted by the
simulation where it runs, and a worker process renders it through the configured frame
sensor (the sensor model, or the stereo pair and its matcher) into a second shared buffer. A
frame is one small message each way over a pipe; painting and rendering still alternate (the
camera thread waits for the worker), so the worker never sees a half-painted map. The worker
runs at normal priority by default: under a busy machine an idle one (SCHED_IDLE) was
starved outright, its frames stopped and the camera failed ("did not answer"), which no real
camera does; `camera.fake.render_priority: idle` keeps the old behaviour for the latency
benchmark (`give_way`).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from cellctl.config.schema import CameraSection
from cellctl.physics.heightmap import HeightMap
from devices.camera import CameraError
from devices.fake_sensor import frame_sensor_for

START_TIMEOUT_S = 60.0  # a spawned interpreter importing numpy, OpenCV and the renderer
FRAME_TIMEOUT_S = 10.0


class RenderWorker:
    """Moves `height_map` into shared memory (the scene keeps painting it there) and renders
    it in a worker process: `render(T_world_camera, seed)` returns the sensor's uint16 frame."""

    def __init__(self, camera: CameraSection, height_map: HeightMap) -> None:
        self._hm_shm = SharedMemory(create=True, size=height_map.heights_mm.nbytes)
        shared = np.ndarray(height_map.heights_mm.shape, np.float32, buffer=self._hm_shm.buf)
        shared[:] = height_map.heights_mm
        height_map.heights_mm = shared  # painted in place from now on
        self._hm = height_map
        self._shape = (camera.height, camera.width)
        self._out_shm = SharedMemory(create=True, size=camera.height * camera.width * 2)
        self._out = np.ndarray(self._shape, np.uint16, buffer=self._out_shm.buf)
        ctx = mp.get_context("spawn")  # not fork: the parent has threads (camera, loop)
        self._conn, child = ctx.Pipe()
        spec = {"camera": camera.model_dump(mode="json", by_alias=True),
                "hm": (self._hm_shm.name, height_map.heights_mm.shape, height_map.origin_mm,
                       height_map.resolution_mm),
                "out": self._out_shm.name}
        self._proc = ctx.Process(target=_serve, args=(child, spec), name="fake-camera-render",
                                 daemon=True)
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(START_TIMEOUT_S) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self.close()
            raise CameraError("the fake camera's render process did not start (its error is "
                              "on stderr; set camera.fake.render_process: false to render in "
                              "the camera's thread)")

    def render(self, T_world_camera: np.ndarray, seed: int) -> np.ndarray:
        self._conn.send((np.asarray(T_world_camera, float), seed))
        if not self._conn.poll(FRAME_TIMEOUT_S):
            raise CameraError("the fake camera's render process did not answer")
        reply = self._conn.recv()
        if reply != "done":
            raise CameraError(f"the fake camera's render process failed: {reply}")
        return self._out.copy()  # the loop may hold this frame while the next is rendered

    def close(self) -> None:
        if self._proc.is_alive():
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(5.0)
        self._conn.close()
        self._proc.close()
        del self._out
        self._hm.heights_mm = np.array(self._hm.heights_mm)  # the scene keeps its part
        for shm in (self._out_shm, self._hm_shm):
            with contextlib.suppress(BufferError):  # a view is still held: freed with it
                shm.close()
            shm.unlink()


def _serve(conn: Connection, spec: dict[str, Any]) -> None:
    """The worker: render requests until None (its views of the shared buffers are gone by
    the time they are closed)."""
    camera = CameraSection.model_validate(spec["camera"])
    if camera.fake.render_priority == "idle":
        give_way()
    name, shape, origin, resolution = spec["hm"]
    hm_shm, out_shm = SharedMemory(name=name), SharedMemory(name=spec["out"])
    try:
        _render_loop(conn, camera, HeightMap(origin, resolution, np.ndarray(
            shape, np.float32, buffer=hm_shm.buf)), out_shm)
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        hm_shm.close()
        out_shm.close()
        conn.close()


def give_way() -> None:
    """Run only on CPU time nothing else wants (SCHED_IDLE; else the lowest nice). The
    rendering stands in for what a real camera does in its own silicon: on a cell PC it is
    not there at all, so in the latency benchmark it must not take a core from the daemon,
    nor from the fake valve whose answers the daemon's latency includes
    (benchmarks/daemon_latency.py). Only there: beside any other busy process it starves."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        with contextlib.suppress(OSError):
            os.nice(19)


def _render_loop(conn: Connection, camera: CameraSection, hm: HeightMap,
                 out_shm: SharedMemory) -> None:
    out = np.ndarray((camera.height, camera.width), np.uint16, buffer=out_shm.buf)
    sensor = frame_sensor_for(camera)
    conn.send("ready")
    while (request := conn.recv()) is not None:
        T, seed = request
        try:
            sensor.frame(hm, T, np.random.default_rng(seed), out=out)
            conn.send("done")
        except Exception as exc:  # the parent raises it as a CameraError
            conn.send(f"{type(exc).__name__}: {exc}")
