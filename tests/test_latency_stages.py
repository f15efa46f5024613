"""Where a slice's frame-to-valve time goes (Feedback.latency_stages): measured, the write's
request sent, its answer in; on a clock the test sets."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import pytest

from cellctl.config import load_settings
from cellctl.link.server import pose_state
from cellctl.service.feedback import Feedback


def _feedback(t: list[float]) -> tuple[Feedback, SimpleNamespace]:
    settings = load_settings(None, [])
    clock, buffer = pose_state(settings.robot)
    fb = Feedback(settings, clock, buffer, None, now=lambda: t[0])

    async def step() -> None:
        return None

    loop = SimpleNamespace(step=step, write_started_t=None,
                           controller=SimpleNamespace(corrections=[]))
    fb.loop = loop  # type: ignore[assignment]
    return fb, loop


def test_each_stage_is_timed_from_the_frames_arrival_for_a_step_that_wrote():
    t = [10.004]
    fb, loop = _feedback(t)
    fb._waiting.append((1, 0, 10.000))  # a slice of a frame that arrived at 10.000

    async def frame_done() -> None:
        await fb.after_frame()  # the frame's slices measured at 10.004

    asyncio.run(frame_done())
    loop.write_started_t = 10.005
    fb.after_step(10.007, True)
    assert list(fb.latency_stages_ms) == [(4.0, 5.0, 7.0)]
    assert list(fb.latencies_ms) == [pytest.approx(7.0)]
    assert fb.latency_stages()["written"]["p50"] == 7.0


def test_a_step_that_wrote_nothing_or_an_older_request_is_not_a_stage():
    t = [20.004]
    fb, loop = _feedback(t)
    fb._waiting.append((1, 0, 20.000))
    asyncio.run(fb.after_frame())
    loop.write_started_t = 19.990  # the tick's write before the frame was measured
    fb.after_step(20.006, True)
    fb._waiting.append((1, 1, 20.010))
    t[0] = 20.012
    asyncio.run(fb.after_frame())
    fb.after_step(20.013, False)  # nothing to write
    assert not fb.latency_stages_ms and fb.latency_stages() == {}
    assert len(fb.latencies_ms) == 2  # the latency to the step is still kept
