"""Marks located in free-running frames, gaps recorded (cellctl.capture.scheduler), through the
discrete-event capture simulation with the real pose buffer and clock estimator."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.capture.scheduler import CaptureScheduler, FrameVerdict, GapReason
from cellctl.capture.track import BeadInfo
from cellctl.config import load_settings
from cellctl.link.clock import ClockEstimator
from cellctl.link.jobs import Job
from cellctl.link.motion import plan_job
from cellctl.link.pose_buffer import PoseBuffer, PoseSample
from cellctl.physics.depth_render import d405_intrinsics
from cellctl.sim.capture_sim import SimTiming, camera_info_for, simulate_capture
from devices.camera import CameraFrame
from devices.mount import CameraMount

K = d405_intrinsics()


def job(speed: float, points=((0, 0), (60, 0), (60, 30), (0, 30)), zone: float = 1.0) -> Job:
    return Job.model_validate({
        "name": "t", "speed_mm_s": speed, "acceleration_mm_s2": 1000.0, "zone_mm": zone,
        "layers": [{"height_mm": 2.0, "beads": [
            {"id": 1, "points": [list(p) for p in points]},
            {"id": 2, "points": [[0, 45], [50, 45]]}]}]})


def run(speed: float, fps: float = 90.0, *sets: str, timing: SimTiming | None = None):
    settings = load_settings(None, [f"camera.fps={fps}", *sets])
    return simulate_capture(plan_job(job(speed)), settings, K, timing or SimTiming()), settings


@pytest.mark.parametrize("speed, fps", [(10.0, 30.0), (60.0, 90.0), (100.0, 30.0)])
def test_every_mark_is_measured_once_inside_the_window(speed: float, fps: float) -> None:
    result, settings = run(speed, fps)
    cap = settings.capture
    assert result.gaps == []
    assert len(result.placements) == result.marks_expected
    keys = [(p.capture.mark.bead_id, p.capture.mark.index) for p in result.placements]
    assert len(set(keys)) == len(keys)  # no duplicate slice
    per_frame = speed / fps
    for p in result.placements:
        c = p.capture
        assert cap.behind_min_mm <= c.behind_mm <= cap.behind_max_mm
        if c.mark.s_mm < 150.0 - cap.behind_min_mm:  # not one of the bead's last marks
            # the first frame that could: at most one frame's travel past the window's start
            assert c.behind_mm <= cap.behind_min_mm + per_frame + 0.05
        assert p.error_mm < 0.1


def test_dropped_frames_become_gaps_with_their_length() -> None:
    result, _ = run(100.0, 30.0, "capture.behind_max_mm=12",
                    timing=SimTiming(drop_frames=0.5, seed=3))
    assert result.frames_dropped > 0
    assert result.gaps, "half the frames lost at 100 mm/s with a 4 mm window must leave gaps"
    assert result.marks_accounted == result.marks_expected  # nothing skipped silently
    for gap in result.gaps:
        assert gap.reason is GapReason.NO_FRAME
        assert gap.s_to_mm - gap.s_from_mm == pytest.approx(2.5 * (gap.marks - 1))
    measured = {(p.capture.mark.bead_id, p.capture.mark.index) for p in result.placements}
    missed = {(g.bead_id, i) for g in result.gaps for i in range(g.first_index, g.last_index + 1)}
    assert not measured & missed


def test_a_camera_that_looks_elsewhere_records_every_mark_as_out_of_view() -> None:
    result, _ = run(40.0, 90.0, "camera.mount.translation_mm=[400.0, 0.0, -120.0]")
    assert result.placements == []
    assert {g.reason for g in result.gaps} == {GapReason.OUT_OF_VIEW}
    assert result.marks_accounted == result.marks_expected


def test_slow_ramps_and_corners_stay_within_a_tenth_of_a_millimetre() -> None:
    result, _ = run(5.0, 30.0)
    errors = np.array([p.error_mm for p in result.placements])
    assert len(errors) == result.marks_expected
    assert np.sqrt(np.mean(errors**2)) < 0.02 and errors.max() < 0.05


def _scheduler():
    settings = load_settings(None, [])
    clock = ClockEstimator()
    buffer = PoseBuffer(capacity=4096, clock=clock)
    sched = CaptureScheduler(settings.capture, settings.profiler, camera_info_for(settings, K),
                             CameraMount(settings.camera), buffer)
    return sched, buffer, clock


def _pose(buffer, clock, i: int, y: float, x: float = 0.0) -> None:
    t = i / 250.0
    buffer.append(PoseSample(t, t, np.array([x, y, 2.0]), np.array([0.0, 0.0, 1.0, 0.0]), i))
    clock.update(t, t)


def test_a_frame_waits_for_the_poses_that_cover_its_exposure_then_is_dropped() -> None:
    sched, buffer, clock = _scheduler()
    for i in range(500):  # 2 s standing still, the clock learns
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 2.0)
    blank = np.zeros((480, 848), np.uint16)
    ahead = CameraFrame(blank, 1e-4, pc_t=2.1, counter=1, arrival_pc_t=2.1)
    assert sched.offer(ahead, now_pc_t=2.11)[0] is FrameVerdict.WAIT
    assert sched.offer(ahead, now_pc_t=2.1 + 0.051)[0] is FrameVerdict.NO_POSE
    inside = CameraFrame(blank, 1e-4, pc_t=1.5, counter=2, arrival_pc_t=1.51)
    assert sched.offer(inside, now_pc_t=1.52)[0] is FrameVerdict.USED
    assert sched.counters.frames_without_pose == 1


def test_marks_left_at_the_end_of_the_job_are_gaps() -> None:
    sched, buffer, clock = _scheduler()
    for i in range(500):
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 500 / 250.0)
    for i in range(500, 751):  # 1 s at 20 mm/s, no frame at all
        _pose(buffer, clock, i, 20.0 * (i - 500) / 250.0)
    sched.bead_end(1, 750 / 250.0)
    sched.finish()
    gaps = sched.take_gaps()
    assert [(g.first_index, g.last_index, g.reason) for g in gaps] == [(0, 8, GapReason.BEAD_END)]
    assert sched.counters.marks == 9 == sched.counters.gap_marks


def test_poses_stamped_before_the_bead_end_but_arriving_after_it_still_count() -> None:
    """The robot sends BEAD_END before the pose of the same tick, and a loaded link delivers
    the last poses late: the bead's last 0.3 mm, and so its mark at 20 mm, must not be lost
    (it was, now and then, in the simulated cell: a mark neither a slice nor a gap)."""
    sched, buffer, clock = _scheduler()
    for i in range(500):
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 500 / 250.0)
    for i in range(500, 747):  # 20 mm/s: y = 19.68 mm at the last pose before BEAD_END
        _pose(buffer, clock, i, 20.0 * (i - 500) / 250.0)
    sched.bead_end(1, 750 / 250.0)
    for i in range(747, 751):  # stamped up to the end, arriving after it: y = 20.0 mm
        _pose(buffer, clock, i, 20.0 * (i - 500) / 250.0)
    _pose(buffer, clock, 751, 25.0)  # after the end: not the bead's
    sched.finish()
    gaps = sched.take_gaps()
    assert [(g.first_index, g.last_index) for g in gaps] == [(0, 8)]
    assert sched.counters.marks == 9


def test_a_pose_stall_across_the_bead_end_is_a_gap_not_a_lost_mark() -> None:
    """The robot's pose ticks stall for the bead's last 0.2 s (a busy controller or PC), and
    the next pose is stamped past the end: the path stops at 16 mm of 20, and the marks the
    nozzle went past unseen are counted as a `pose_gap`, not lost (neither slice nor gap)."""
    sched, buffer, clock = _scheduler()
    for i in range(500):
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 500 / 250.0)
    for i in range(500, 701):  # 20 mm/s to y = 16 mm, then nothing until after the end
        _pose(buffer, clock, i, 20.0 * (i - 500) / 250.0)
    sched.bead_end(1, 750 / 250.0)
    _pose(buffer, clock, 760, 21.0)  # after the end: not the bead's
    sched.finish()
    gaps = sched.take_gaps()
    assert [(g.first_index, g.last_index, g.reason) for g in gaps] == [
        (0, 6, GapReason.BEAD_END), (7, 8, GapReason.POSE_GAP)]  # 17.5 and 20 mm: unseen
    assert sched.counters.marks == 9 == sched.counters.gap_marks


def test_the_marks_inside_a_pose_hole_across_a_corner_are_a_pose_gap_and_none_is_lost() -> None:
    """20 mm/s along y to 10 mm, a right-angle turn, along x to 10 mm; the pose ticks stall
    for 0.3 s around the corner. The marks the nozzle passed unseen there are a `pose_gap`;
    the bead keeps its 20 mm and all 9 of its marks."""
    sched, buffer, clock = _scheduler()
    for i in range(500):
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 2.0, np.array([0.0, 0.0, 2.0]))
    for i in range(501, 751):
        if 570 < i < 645:  # 2.28-2.58 s: 5.6 to 11.6 mm of path unseen
            continue
        u = 20.0 * (i - 500) / 250.0
        _pose(buffer, clock, i, min(u, 10.0), max(u - 10.0, 0.0))
    sched.bead_end(1, 3.0, np.array([10.0, 10.0, 2.0]))
    sched.finish()
    gaps = sched.take_gaps()
    assert sched.counters.marks == 9 == sched.counters.gap_marks
    assert (3, 4, GapReason.POSE_GAP) in [(g.first_index, g.last_index, g.reason) for g in gaps]


def test_bead_events_that_say_where_the_tool_stood_cover_pose_stalls_at_both_ends() -> None:
    """Protocol 2: BEAD_START and BEAD_END carry the tool's position. Pose ticks stalled for
    the first 60 ms and the last 200 ms of a 20 mm bead, and the reader ran ahead past the
    end before BEAD_END came: every mark of the 20 mm is made once, none past the end."""
    sched, buffer, clock = _scheduler()
    for i in range(500):
        _pose(buffer, clock, i, 0.0)
    sched.bead_start(BeadInfo(1, 0, 6.0, 2.0), 500 / 250.0, np.array([0.0, 0.0, 2.0]))
    for i in range(515, 701):  # 20 mm/s from y = 0 at 2.0 s; nothing until 2.06 s, nor after 16 mm
        _pose(buffer, clock, i, 20.0 * (i - 500) / 250.0)
    for i in range(760, 900):  # the tool went on past the end (20 mm at 3.0 s), then stopped
        _pose(buffer, clock, i, 20.0 * (min(i, 875) - 500) / 250.0)  # to 30 mm
    sched.sync_poses()  # a frame offered before BEAD_END was handled
    sched.bead_end(1, 750 / 250.0, np.array([0.0, 20.0, 2.0]))
    sched.finish()
    gaps = sched.take_gaps()
    assert [(g.first_index, g.last_index, g.reason) for g in gaps] == [
        (0, 8, GapReason.BEAD_END)]  # no frames in this test: 0..20 mm, all unmeasured
    assert sched.counters.marks == 9 == sched.counters.gap_marks
