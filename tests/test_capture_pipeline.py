"""The capture pipeline's order of work within a frame (capture/pipeline.py): the slices the
control may learn from first, measured with a shape already known; the end slices and the
free fits that teach a bead its shape after the control step (`measure_deferred`). Through
the whole simulated loop: process, fake camera, pipeline."""

from __future__ import annotations

import asyncio
from collections import defaultdict
from types import SimpleNamespace

import pytest

from cellctl.capture import pipeline as pipeline_module
from cellctl.capture.bead_ends import near_end
from cellctl.capture.scheduler import FrameVerdict
from cellctl.capture.service import CaptureService
from cellctl.capture.slot import LatestFrameSlot
from cellctl.config import load_settings
from cellctl.evaluation.control import FLOW, GAIN, HEIGHT, SPEED, WIDTH
from cellctl.faults import FaultLog
from cellctl.link.jobs import Job
from cellctl.link.motion import plan_job
from cellctl.physics.process import ProcessSim
from cellctl.sim.closed_loop import run_closed_loop

# two beads far apart (no neighbour), laid with a cosine section: the shape the run learns
# differs from the parabola it starts with
JOB = Job.model_validate({
    "name": "two", "speed_mm_s": SPEED, "width_mm": WIDTH, "nominal_flow": FLOW,
    "acceleration_mm_s2": 1000.0,
    "layers": [{"height_mm": HEIGHT, "beads": [
        {"id": 1, "points": [[0, 0], [0, 60]]}, {"id": 2, "points": [[40, 0], [40, 60]]}]}]})


def _end(record: dict) -> bool:
    return near_end(record["s_mm"], record["to_end_mm"], record["target_width_mm"]) is not None


@pytest.fixture(scope="module")
def run() -> tuple[list[dict], list[tuple[bool, bool]]]:
    """One open-loop run at 8 fps (a frame often holds two marks), every profile_frame call
    logged as (freely fitted, inside measure_deferred), every record tagged `after_step`
    when measure_deferred made it."""
    calls: list[tuple[bool, bool]] = []
    deferred = [False]
    profile, record, measure_deferred = (pipeline_module.profile_frame,
                                         pipeline_module.slice_record,
                                         pipeline_module.CapturePipeline.measure_deferred)

    def logged_profile(*args, **kwargs):
        calls.append((kwargs.get("shape") is None, deferred[0]))
        return profile(*args, **kwargs)

    def tagged_record(*args, **kwargs):
        return {**record(*args, **kwargs), "after_step": deferred[0]}

    def logged_deferred(self):
        deferred[0] = True
        try:
            return measure_deferred(self)
        finally:
            deferred[0] = False

    settings = load_settings(None, ["camera.fps=8", "logging.level=error"])
    process = ProcessSim(GAIN, 0.15, 0.05, aspect=3.0, shape="cosine")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline_module, "profile_frame", logged_profile)
        mp.setattr(pipeline_module, "slice_record", tagged_record)
        mp.setattr(pipeline_module.CapturePipeline, "measure_deferred", logged_deferred)
        result = run_closed_loop(plan_job(JOB), settings, process, feedback=False)
    return result.slices, calls


def test_a_frames_end_slices_come_after_the_ones_the_control_can_use(run) -> None:
    slices, _ = run
    by_frame: dict[int, list[bool]] = defaultdict(list)
    for r in slices:
        by_frame[r["frame"]].append(_end(r))
    for frame, ends in by_frame.items():
        assert ends == sorted(ends), (frame, ends)  # never an end slice before another
    assert any(False in e and True in e for e in by_frame.values())  # the case is there
    for r in slices:  # and every end slice, only they, waited for after the control step
        assert r["after_step"] == _end(r), r


def test_every_free_fit_waits_for_after_the_control_step(run) -> None:
    _, calls = run
    free = [inside for is_free, inside in calls if is_free]
    assert free and all(free)  # the start zones' and the learner's, all deferred
    assert any(not inside for is_free, inside in calls if not is_free)


def test_a_beads_first_slices_use_the_last_learnt_shape_the_runs_first_the_parabola(run) -> None:
    slices, _ = run
    usable = {b: [r for r in slices if r["bead_id"] == b and r["ok"] and not _end(r)]
              for b in (1, 2)}
    learnt = usable[1][-1]["shape"]
    assert learnt != pipeline_module.FIRST_SHAPE.name  # the cosine bead taught it something
    assert usable[1][0]["shape"] == pipeline_module.FIRST_SHAPE.name
    assert usable[2][0]["shape"] == learnt  # bead 2 starts from what bead 1 learnt
    # and then learns its own: the same cosine bead, so not the parabola (its kappa may differ
    # from bead 1's in the second decimal, as the two beads' frames differ)
    assert usable[2][-1]["shape"] != pipeline_module.FIRST_SHAPE.name


# --- the live path's order: the step's write first, then what waited (capture/service.py) ---


class _Pipeline:
    """Stands in for CapturePipeline in CaptureService.run: logs what the path asks of it."""

    def __init__(self, order: list[str], stop: asyncio.Event) -> None:
        self.order, self.stop = order, stop
        self.scheduler = SimpleNamespace(last_T_world_camera=None)

    def on_frame(self, frame, now_pc_t: float):
        self.order.append("measured")
        return FrameVerdict.USED, 1

    def measure_deferred(self) -> int:
        self.order.append("deferred")
        self.stop.set()
        return 1


async def _run_one_frame(step_turns: int | None) -> list[str]:
    """One frame through CaptureService.run with a control step that finishes after
    `step_turns` turns of the loop (None: never, a valve that stopped answering)."""
    order: list[str] = []
    stop, never = asyncio.Event(), asyncio.Event()

    async def step() -> None:
        order.append("write sent")
        if step_turns is None:
            await never.wait()
        for _ in range(step_turns or 0):
            await asyncio.sleep(0)
        order.append("write answered")

    async def after_frame() -> asyncio.Task:
        return asyncio.create_task(step())

    settings = load_settings(None, [])
    service = CaptureService(settings, None, None, FaultLog(), after_frame=after_frame)
    service.pipeline = _Pipeline(order, stop)  # type: ignore[assignment]
    service.slot = LatestFrameSlot()
    service.slot._offer(object())
    await service.run(stop)
    for task in asyncio.all_tasks() - {asyncio.current_task()}:
        task.cancel()
    return order


def test_the_frames_other_work_waits_for_the_write_it_caused() -> None:
    assert asyncio.run(_run_one_frame(3)) == ["measured", "write sent", "write answered",
                                              "deferred"]


def test_a_write_that_never_answers_does_not_hold_the_frames_other_work() -> None:
    assert asyncio.run(_run_one_frame(None)) == ["measured", "write sent", "deferred"]
