"""A depth camera in another process (devices/frame_ring.py): frames cross whole, a frame
the writer overwrote before it was read is dropped and counted (never handed out torn or as
another frame), and a silent, dead or vanished device says so."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import pytest

from devices.camera import CameraError, CameraFrame, CameraInfo, CameraTimeout
from devices.frame_ring import SLOTS, FrameRing, RingCamera, RingWriter

SHAPE = (48, 64)


@pytest.fixture
def ring():
    r = FrameRing(SHAPE)
    yield r
    r.close()


@pytest.fixture
def pipe():
    a, b = mp.Pipe()
    yield a, b
    a.close()
    b.close()


def _info() -> CameraInfo:
    return CameraInfo("fake D405", "sim", SHAPE[1], SHAPE[0], 90.0,
                      np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), 1e-4)


def _frame(counter: int) -> CameraFrame:
    depth = np.full(SHAPE, counter, np.uint16)
    depth[0, 0] = 0
    return CameraFrame(depth, 1e-4, 100.0 + counter / 90, counter, 0.0, 7.0 + counter)


def _camera(ring: FrameRing, conn) -> RingCamera:
    cam = RingCamera(_info(), ring, conn)
    cam.start()
    return cam


def test_a_frame_crosses_whole_with_its_stamps(ring, pipe) -> None:
    device_end, daemon_end = pipe
    cam = _camera(ring, daemon_end)
    assert device_end.recv() == ("start",)
    writer = RingWriter(FrameRing(SHAPE, name=ring.name), device_end)
    before = time.monotonic()
    writer.put(_frame(5))
    got = cam.read(1.0)
    assert got.counter == 5 and got.pc_t == pytest.approx(100.0 + 5 / 90)
    assert got.device_t == 12.0 and got.depth_scale_m == 1e-4
    assert got.arrival_pc_t >= before
    assert np.array_equal(got.depth, _frame(5).depth)
    writer.put(_frame(6))
    assert cam.read(1.0).counter == 6  # the copy is the reader's: the slot can be reused
    assert got.depth[1, 1] == 5
    writer.ring.close()
    cam.stop()
    assert device_end.recv() == ("stop",)


def test_a_frame_overwritten_before_it_was_read_is_dropped_and_counted(ring, pipe) -> None:
    device_end, daemon_end = pipe
    cam = _camera(ring, daemon_end)
    writer = RingWriter(ring, device_end)
    for counter in range(1, SLOTS + 2):  # one more than the ring holds: slot 0 is lapped
        writer.put(_frame(counter))
    got = cam.read(1.0)
    assert cam.overrun == 1
    assert got.counter == 2 and int(got.depth[1, 1]) == 2  # the next frame, its own pixels


def test_a_slot_being_written_is_not_handed_out(ring, pipe) -> None:
    device_end, daemon_end = pipe
    cam = _camera(ring, daemon_end)
    writer = RingWriter(ring, device_end)
    writer.put(_frame(1))
    ring.stamps[0] = -1  # the writer is in the middle of slot 0 again
    with pytest.raises(CameraTimeout):
        cam.read(0.05)
    assert cam.overrun == 1


def test_silence_is_a_timeout_and_a_dead_stream_an_error(ring, pipe) -> None:
    device_end, daemon_end = pipe
    cam = _camera(ring, daemon_end)
    t0 = time.monotonic()
    with pytest.raises(CameraTimeout, match="within 0.05 s"):
        cam.read(0.05)
    assert time.monotonic() - t0 >= 0.045
    RingWriter(ring, device_end).dead("the simulated camera's stream died (injected fault)")
    with pytest.raises(CameraError, match="injected fault"):
        cam.read(1.0)


def test_a_vanished_device_and_an_unstarted_camera_are_errors(ring, pipe) -> None:
    device_end, daemon_end = pipe
    cam = RingCamera(_info(), ring, daemon_end)
    with pytest.raises(CameraError, match="not started"):
        cam.read(0.1)
    cam.start()
    device_end.close()
    with pytest.raises(CameraError, match="closed its stream"):
        cam.read(1.0)
