"""The as-built fusion in a process of its own: the daemon's loop only crops and sends.

Fused in the loop, a frame's 3-10 ms held up the next frame's slices and valve write (the
simulated cell's frame-to-valve p99 went from 16 to 40-60 ms on this 2-core VM). Here the
loop cuts the frame to the pixels that can see the region of interest (a tenth of it) and
copies them into a slot of a ring the worker shares; a thread sends the slot's number and the
frame's pose over a pipe; the worker fuses it, at a lower priority than everything on the
valve's path. (Pickling the ~100 kB crop through the pipe instead cost the daemon's core its
GIL and 4 ms of the frame-to-valve p99: 15.8 against 11.3 ms.) At most MAX_IN_FLIGHT frames
wait for it: a busy worker skips frames (counted) rather than queueing them, and a cell is
seen for seconds, by hundreds of frames, so the map loses little.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import threading
from typing import Any

import numpy as np

from cellctl.asbuilt.fusion import HeightFusion, image_box
from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.next_layer import LayerScales, next_layer_scales
from cellctl.link.motion import Trajectory

MAX_IN_FLIGHT = 2
RING_SLOTS = MAX_IN_FLIGHT + 1  # the slot written next is never one the worker may still read
SLOT_BYTES = 1280 * 720 * 2  # a whole z16 frame of the largest D4xx stream; a bigger crop goes
# through the pipe itself
NICE = 10  # below the daemon and the devices' peers: the map never holds up the valve
START_TIMEOUT_S = 30.0  # the worker's start (its imports), which the daemon waits for
MAPS_TIMEOUT_S = 30.0


class FusionWorker:
    def __init__(self, *, cpus: list[int] | None = None, **fusion: Any) -> None:
        """Started with the daemon (spawning takes tens of ms: not in the middle of a job);
        the grid is placed by `start_grid` at the job's first bead."""
        ctx = mp.get_context("spawn")  # not fork: the daemon's process has threads
        self._conn, child = ctx.Pipe()
        self._done = ctx.Value("q", 0, lock=False)
        self._ring = ctx.RawArray("B", RING_SLOTS * SLOT_BYTES)
        self._proc = ctx.Process(target=_serve, args=(child, self._done, self._ring, fusion,
                                                      cpus),
                                 name="cellctl-asbuilt", daemon=True)
        self._proc.start()
        child.close()
        self.sent = 0
        self.skipped = 0
        self._closed = False
        self._ready = threading.Event()  # the worker has imported what it needs
        # the worker's answers, read by a thread of their own: next-layer factors as they
        # come (polled by the loop), the maps once at the end
        self.scales: queue.SimpleQueue[tuple[int, LayerScales | str]] = queue.SimpleQueue()
        self._maps: queue.SimpleQueue[dict[int, bytes]] = queue.SimpleQueue()
        self._receiver = threading.Thread(target=self._recv_loop, name="asbuilt-recv",
                                          daemon=True)
        self._receiver.start()
        # the pipe's writes block until the worker reads (a crop is ~100 kB, the pipe's buffer
        # 64 kB): a thread of its own does them, so the loop only copies the crop
        self._queue: queue.Queue[tuple | None] = queue.Queue()
        self._sender = threading.Thread(target=self._send_loop, name="asbuilt-send",
                                        daemon=True)
        self._sender.start()

    def _send_loop(self) -> None:
        while (msg := self._queue.get()) is not None:
            try:
                self._conn.send(msg)
            except (OSError, BrokenPipeError):
                return

    def _recv_loop(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                return
            if msg[0] == "ready":
                self._ready.set()
            elif msg[0] == "scales":
                self.scales.put((msg[1], msg[2]))
            elif msg[0] == "maps":
                self._maps.put(msg[1])
                return

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> bool:
        """Block until the worker has started (its imports: 1-2 s of a core). Started while a
        job runs, that burst took the fake valve's core in the simulated cell, and the first
        bead's frame-to-valve times with it (11-16 ms). False if it did not within
        `timeout_s`, or died."""
        return not self._closed and self._ready.wait(timeout_s) and self._proc.is_alive()

    def start_grid(self, centre_xy_mm: tuple[float, float]) -> None:
        self._queue.put(("grid", tuple(map(float, centre_xy_mm))))

    def plans(self, design: Trajectory, jobs: Trajectory) -> None:
        """The part as designed and the job the robot runs, for the next-layer factors."""
        self._queue.put(("plans", design, jobs))

    def request_scales(self, layer: int, **params: float) -> None:
        """Ask for `layer`'s factors from the map of the layer below, once the frames sent so
        far are fused; the answer, (layer, LayerScales or a str saying why there are none),
        comes on `scales`."""
        self._queue.put(("next", layer, params))

    def add(self, depth: np.ndarray, depth_scale_m: float | None, K: np.ndarray,
            T_world_camera: np.ndarray, layer: int,
            roi_mm: tuple[float, float, float, float, float, float]) -> bool:
        """Send the frame's pixels that can see `roi_mm`; False when skipped (busy)."""
        if self._closed or self.sent - self._done.value >= MAX_IN_FLIGHT \
                or not self._proc.is_alive():
            self.skipped += 1
            return False
        box = image_box(roi_mm, K, np.asarray(T_world_camera, float), depth.shape)
        if box is None:
            return False
        rows, cols = box
        view = depth[rows, cols]
        if view.nbytes <= SLOT_BYTES:  # copied into the shared slot: the frame's buffer is
            slot = self.sent % RING_SLOTS  # reused (the camera's ring)
            shared = _slot(self._ring, slot, view.dtype, view.shape)
            shared[...] = view
            pixels: tuple | np.ndarray = (slot, view.dtype.str, view.shape)
        else:
            pixels = view.copy()
        self._queue.put(("frame", pixels, depth_scale_m, np.asarray(K, float),
                         np.asarray(T_world_camera, float), layer, roi_mm,
                         (rows.start, cols.start), tuple(depth.shape)))
        self.sent += 1
        return True

    def layers(self) -> dict[int, LayerGrid]:
        """Every layer's map (once the frames sent are fused), as HeightFusion.layers; stops
        the worker."""
        try:
            self._queue.put(("maps",))
            self._queue.put(None)
            self._sender.join(MAPS_TIMEOUT_S)
            blobs = self._maps.get(timeout=MAPS_TIMEOUT_S)
            return {layer: LayerGrid.from_bytes(b) for layer, b in blobs.items()}
        except queue.Empty:
            return {}
        finally:
            self.close()

    def close(self) -> None:
        """Stop the worker and release everything it holds: it ends on "stop", or when the
        pipe closes (a worker that never reads again); the receiver's read ends with it. The
        process's own pipes are closed here, not left to the garbage collector (a busy
        machine's collector runs late: the suite counts them as leaked)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(("stop",))
        self._queue.put(None)
        self._sender.join(timeout=5.0)
        self._proc.join(timeout=5.0)
        with contextlib.suppress(OSError):
            self._conn.close()
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5.0)
        self._receiver.join(timeout=5.0)
        with contextlib.suppress(ValueError):  # still running after a kill: left to the OS
            self._proc.close()


def _slot(ring, slot: int, dtype: np.dtype | str, shape: tuple[int, ...]) -> np.ndarray:
    """Slot `slot` of the shared ring as an array of `shape`."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    return np.frombuffer(ring, dtype=np.uint8, count=n, offset=slot * SLOT_BYTES
                         ).view(dtype).reshape(shape)


def _serve(conn, done, ring, fusion: dict[str, Any], cpus: list[int] | None) -> None:
    with contextlib.suppress(AttributeError, OSError):  # not every OS can
        if cpus:
            os.sched_setaffinity(0, set(cpus))
        os.nice(NICE)
    conn.send(("ready",))  # this module's imports are done: numpy, scipy, the fusion
    f: HeightFusion | None = None
    plans: tuple[Trajectory, Trajectory] | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "grid":
            f = HeightFusion(msg[1], **fusion)
        elif msg[0] == "frame" and f is None:
            done.value += 1  # no grid yet: nothing to fuse into
        elif msg[0] == "frame":
            _, pixels, scale, K, T, layer, roi, at, shape = msg
            crop = pixels if isinstance(pixels, np.ndarray) else _slot(ring, *pixels)
            f.add(crop, scale, K, T, layer, roi, crop_at=at, frame_shape=shape)
            done.value += 1  # the slot is free again
        elif msg[0] == "plans":
            plans = msg[1], msg[2]
        elif msg[0] == "next":
            conn.send(("scales", msg[1], next_layer_scales(f, plans, msg[1], **msg[2])))
        elif msg[0] == "stop":
            return
        elif msg[0] == "maps":
            conn.send(("maps", {} if f is None
                       else {layer: g.to_bytes() for layer, g in f.layers().items()}))
            return
