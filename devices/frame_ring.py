"""A depth camera in another process: finished frames in a shared-memory ring, one small
message per frame over a pipe.

The simulated cell renders in a process of its own (cellctl/sim/cell_process.py), as a real
camera does its work in the device: the daemon's process then only copies a finished frame
out, which is what a RealSense driver costs it. `FrameRing` is the memory (created by the
reading side, attached by the writing one), `RingWriter` the device's end, `RingCamera` the
daemon's `DepthCamera`.

A slot is guarded like a seqlock: the writer marks it -1 while it writes and then stores the
frame's counter; the reader copies the slot and keeps the copy only if the slot held that
counter before and after. A reader so far behind that the ring wrapped loses that frame, and
counts it, as a device that overran its queue does.
"""

from __future__ import annotations

import contextlib
import time
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from devices.camera import CameraError, CameraFrame, CameraInfo, CameraTimeout

SLOTS = 4  # 44 ms of frames at 90 fps: far more than the reading thread ever lags


class FrameRing:
    """`SLOTS` uint16 frames of `shape` and a counter per slot, in one shared block."""

    def __init__(self, shape: tuple[int, int], *, name: str | None = None) -> None:
        self.shape = (int(shape[0]), int(shape[1]))
        frame_bytes = self.shape[0] * self.shape[1] * 2
        self._shm = (SharedMemory(create=True, size=8 * SLOTS + SLOTS * frame_bytes)
                     if name is None else SharedMemory(name=name))
        self._owner = name is None
        self.name = self._shm.name
        self.stamps = np.ndarray((SLOTS,), np.int64, buffer=self._shm.buf)
        self.frames = np.ndarray((SLOTS, *self.shape), np.uint16, buffer=self._shm.buf, offset=8 * SLOTS)
        if self._owner:
            self.stamps[:] = -1

    def close(self) -> None:
        """Drop the views, then the block (unlinked by the side that created it)."""
        del self.stamps, self.frames
        with contextlib.suppress(BufferError):
            self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()


class RingWriter:
    """The device's end: `put` a frame, then its message goes over `conn`."""

    def __init__(self, ring: FrameRing, conn: Connection) -> None:
        self.ring, self.conn = ring, conn
        self._next = 0

    def put(self, frame: CameraFrame) -> None:
        k = self._next
        self._next = (k + 1) % SLOTS
        self.ring.stamps[k] = -1
        self.ring.frames[k] = frame.depth
        self.ring.stamps[k] = frame.counter
        self.conn.send(("frame", k, frame.counter, frame.pc_t, frame.device_t,
                        frame.depth_scale_m))

    def dead(self, reason: str) -> None:
        self.conn.send(("dead", reason))


class RingCamera:
    """The daemon's side: a `DepthCamera` whose frames come from the ring. `start` asks the
    device to stream, `stop` to stop; the ring and the pipe belong to whoever made them."""

    def __init__(self, info: CameraInfo, ring: FrameRing, conn: Connection) -> None:
        self._info, self.ring, self.conn = info, ring, conn
        self.overrun = 0  # frames overwritten before they were read
        self._started = False

    @property
    def info(self) -> CameraInfo:
        return self._info

    def start(self) -> None:
        try:
            self.conn.send(("start",))
        except OSError as exc:
            raise CameraError(f"the simulated camera's process is gone ({exc})") from None
        self._started = True

    def read(self, timeout_s: float) -> CameraFrame:
        if not self._started:
            raise CameraError("the simulated camera is not started")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                ready = self.conn.poll(max(deadline - time.monotonic(), 0.0))
                message = self.conn.recv() if ready else None
            except (EOFError, OSError):
                raise CameraError("the simulated camera's process closed its stream") from None
            if message is None:
                raise CameraTimeout(f"no frame from the simulated camera within {timeout_s:g} s")
            if message[0] == "dead":
                raise CameraError(message[1])
            _, k, counter, pc_t, device_t, scale = message
            if self.ring.stamps[k] != counter:
                self.overrun += 1
                continue
            depth = self.ring.frames[k].copy()
            if self.ring.stamps[k] != counter:  # rewritten while it was copied
                self.overrun += 1
                continue
            return CameraFrame(depth, scale, pc_t, counter, time.monotonic(), device_t)

    def stop(self) -> None:
        if self._started:
            self._started = False
            with contextlib.suppress(OSError):
                self.conn.send(("stop",))
