"""The camera thread hands the newest frame to the loop and reports a dead stream."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.capture.pump import CameraPump
from cellctl.capture.slot import LatestFrameSlot, SlotClosed
from tests.test_fake_camera import camera


async def test_frames_arrive_and_a_dead_stream_closes_the_slot_with_its_reason() -> None:
    cam = camera("camera.fps=200")
    slot = LatestFrameSlot()
    pump = CameraPump(cam, slot, read_timeout_s=0.5)
    pump.start_reading()
    first = await asyncio.wait_for(slot.get(), 2.0)
    second = await asyncio.wait_for(slot.get(), 2.0)
    assert second.counter > first.counter
    cam.inject("dead")
    with pytest.raises(SlotClosed, match="died"):
        for _ in range(100):
            await asyncio.wait_for(slot.get(), 2.0)
    await asyncio.to_thread(pump.stop)
    assert not pump.alive and pump.error and "died" in pump.error


async def test_a_slow_consumer_gets_the_newest_frame_and_the_rest_are_counted() -> None:
    cam = camera()
    slot = LatestFrameSlot()
    pump = CameraPump(cam, slot, read_timeout_s=0.5)
    pump.start_reading()
    # the loop busy elsewhere: frames pile up in the slot (however long three take here)
    deadline = asyncio.get_running_loop().time() + 30.0
    while slot.offered < 3 and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.05)
    frame = await slot.get()
    await asyncio.to_thread(pump.stop)
    await asyncio.sleep(0.05)  # the hand-overs already scheduled run
    waiting = 1 if slot.take_nowait() is not None else 0
    assert slot.offered == pump.frames >= 3
    assert slot.taken == 1 + waiting and slot.dropped == slot.offered - slot.taken
    assert frame.counter >= 3  # the newest at the time, not the first
