"""The latest-frame slot: newest wins, drops are counted, nothing queues, close wakes."""

from __future__ import annotations

import asyncio
import threading

import pytest

from cellctl.capture import LatestFrameSlot, SlotClosed


async def test_a_newer_item_replaces_an_untaken_one_and_is_counted_as_dropped() -> None:
    slot: LatestFrameSlot[int] = LatestFrameSlot()
    for i in range(5):
        slot.offer_threadsafe(i)
    await asyncio.sleep(0)  # let the loop run the hand-overs
    assert await slot.get() == 4
    assert (slot.offered, slot.taken, slot.dropped) == (5, 1, 4)
    assert slot.take_nowait() is None


async def test_a_fast_camera_thread_never_builds_a_queue() -> None:
    slot: LatestFrameSlot[int] = LatestFrameSlot()
    n = 3000

    def camera() -> None:
        for i in range(n):
            slot.offer_threadsafe(i)
        slot.close_threadsafe("camera stopped")

    producer = threading.Thread(target=camera)
    producer.start()
    got: list[int] = []
    with pytest.raises(SlotClosed, match="camera stopped"):
        while True:
            got.append(await slot.get())
            await asyncio.sleep(0.001)  # a slow consumer
    producer.join(1.0)  # the closing call may still be returning: don't leave it running
    assert got == sorted(got) and len(set(got)) == len(got)  # in order, never twice
    assert slot.offered == n and slot.taken == len(got) and slot.dropped == n - len(got)
    assert got[-1] == n - 1  # the last frame is not lost when the consumer catches up


async def test_close_wakes_a_waiting_consumer() -> None:
    slot: LatestFrameSlot[bytes] = LatestFrameSlot()
    waiter = asyncio.create_task(slot.get())
    await asyncio.sleep(0.01)
    assert not waiter.done()
    closer = threading.Thread(target=slot.close_threadsafe, args=("USB link lost",))
    closer.start()
    with pytest.raises(SlotClosed, match="USB link lost"):
        await asyncio.wait_for(waiter, 1.0)
    closer.join(1.0)  # it may still be returning from call_soon_threadsafe


async def test_an_item_offered_before_close_is_still_delivered() -> None:
    slot: LatestFrameSlot[str] = LatestFrameSlot()
    slot.offer_threadsafe("last frame")
    slot.close_threadsafe("stopped")
    await asyncio.sleep(0)
    assert await slot.get() == "last frame"
    with pytest.raises(SlotClosed):
        await slot.get()
