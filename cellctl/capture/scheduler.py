"""Which frame measures which slice: marks along the bead, located in free-running frames.

The camera free-runs; the deposited bead stays put. So a mark (every `capture.spacing_mm` of
arc length along the bead, `cellctl.capture.track`) can be measured in any frame that sees it.
For each frame, the pose at its exposure (pose buffer, through the link's clock) and the camera
mount give T_world_camera; each pending mark whose distance behind the nozzle lies in the window
[`behind_min_mm`, `behind_max_mm`] and whose whole slice box projects inside the image becomes
a `Capture` (the first such frame: the freshest measurement, the shortest dead time for the
controller). A mark the nozzle carries past the window unmeasured becomes a `Gap` with its
length and the reason (no frame in the window: dropped frames or a window too short for the
speed; in the window but out of view; the bead ended first). Nothing is skipped silently.

Behind the nozzle means along the path while the bead is laid, so curves and corners are
handled like straight lines. The last `behind_min_mm` of a bead is never that far behind a
nozzle that stops at its end: those marks are measured after BEAD_END, once the nozzle tip is
`end_clearance_mm` from them (it lifts off). A stop adds no arc length, so no duplicate
slices.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from enum import Enum, StrEnum

import numpy as np

from cellctl.capture.track import BeadInfo, BeadTrack, Mark
from cellctl.config.schema import CaptureSection
from cellctl.link.pose_buffer import PoseBuffer, PoseMiss
from cellctl.profiler.frame import SliceGeometry, slice_in_view
from cellctl.profiler.params import ProfilerParams
from devices.camera import CameraFrame, CameraInfo
from devices.mount import CameraMount

END_LINGER_S = 2.0  # after BEAD_END, a bead's last marks may still be measured this long


class GapReason(StrEnum):
    NO_FRAME = "no_frame"  # no frame while the mark was in the window (dropped, too slow)
    OUT_OF_VIEW = "out_of_view"  # in the window, but the slice box was not inside the image
    BEAD_END = "bead_end"  # the bead ended (or the job, or the next bead began) first
    NO_POSE = "no_pose"  # frames came, but without a pose at their exposure
    POSE_GAP = "pose_gap"  # the pose stream stalled across the bead's end, or across a turn
    # of its path: the marks the nozzle went past unseen (track.reckon_end, a pose hole
    # reckoned by the track) have no known place


@dataclass(frozen=True, eq=False)
class Capture:
    """One mark located in one frame: everything the profiler and the store need."""

    mark: Mark
    frame: CameraFrame = field(repr=False)
    geometry: SliceGeometry = field(repr=False)
    T_world_camera: np.ndarray = field(repr=False)
    exposure_robot_t: float
    speed_mm_s: float | None  # tool speed at the exposure
    behind_mm: float  # how far the nozzle was past the mark
    frame_age_s: float  # from the exposure to when the scheduler placed the slice
    to_end_mm: float | None = None  # arc length to the bead's end, once the bead has ended


@dataclass(frozen=True)
class Gap:
    """Consecutive marks of one bead that no frame measured."""

    bead_id: int
    layer: int
    first_index: int
    last_index: int
    s_from_mm: float
    s_to_mm: float
    reason: GapReason

    @property
    def marks(self) -> int:
        return self.last_index - self.first_index + 1


class FrameVerdict(Enum):
    USED = "used"  # looked at (it may have measured no mark)
    WAIT = "wait"  # the pose stream does not cover its exposure yet: offer it again
    NO_POSE = "no_pose"  # no pose for its exposure (clock not ready, a gap, too old)


@dataclass
class SchedulerCounters:
    frames: int = 0
    frames_without_pose: int = 0
    marks: int = 0
    captures: int = 0
    gap_marks: int = 0


@dataclass(eq=False)
class _Open:
    """A bead still collecting measurements."""

    track: BeadTrack
    pending: deque[Mark] = field(default_factory=deque)
    seen_in_window: set[int] = field(default_factory=set)  # mark indices once in the window
    frames_without_pose: int = 0


class CaptureScheduler:
    """Owns the bead tracks; fed robot events and frames by the loop, in arrival order."""

    def __init__(self, capture: CaptureSection, profiler: ProfilerParams, camera: CameraInfo,
                 mount: CameraMount, buffer: PoseBuffer) -> None:
        self.cfg = capture
        self.profiler = profiler
        self.camera = camera
        self.mount = mount
        self.buffer = buffer
        self.counters = SchedulerCounters()
        self._open: list[_Open] = []
        self._gaps: list[Gap] = []
        self._synced_t = -math.inf
        self.last_T_world_camera: np.ndarray | None = None  # of the last frame that had a pose

    # --- robot events ---------------------------------------------------------------------

    def bead_start(self, info: BeadInfo, robot_t: float,
                   position_mm: np.ndarray | None = None) -> None:
        """A bead starts at `robot_t`, where the tool stands (`position_mm`, BEAD_START's)."""
        self.sync_poses()
        for bead in self._open:  # a new bead closes the ones before it
            self._close(bead)
        self._open = [_Open(BeadTrack(info, robot_t, self.cfg.spacing_mm,
                                      start_position_mm=position_mm))]
        self._feed(self._open[-1])

    def bead_end(self, bead_id: int, robot_t: float,
                 position_mm: np.ndarray | None = None) -> None:
        self.sync_poses()
        for bead in self._open:
            if bead.track.info.bead_id == bead_id and not bead.track.ended:
                bead.track.end(robot_t, position_mm)
                self._withdraw_past_end(bead)
                self._collect(bead)

    def _withdraw_past_end(self, bead: _Open) -> None:
        """Marks made from poses stamped after the end, before BEAD_END came, are not the
        bead's (never measured: the window is further behind than the reader runs ahead)."""
        total = bead.track.marks_total()
        keep = deque(m for m in bead.pending if m.index < total)
        self.counters.marks -= len(bead.pending) - len(keep)
        bead.pending = keep

    def job_end(self, robot_t: float) -> None:
        """The job ended: a bead still being laid ends here. The beads stay open to take the
        poses stamped up to their ends that arrive after the event (the robot sends it before
        its last ticks' poses) and to measure their last marks: closed at once, the last
        bead lost its last mark, neither a slice nor a gap (CI: nominal bead 24 mark 20; the
        recording test's bead 2). They close as any bead does: END_LINGER_S after their end,
        at the next bead's start, or at `finish`."""
        self.sync_poses()
        for bead in self._open:
            if not bead.track.ended:
                bead.track.end(robot_t)
                self._collect(bead)

    def finish(self) -> None:
        """Shutdown or the end of a recording: every unmeasured mark is a gap."""
        self.sync_poses()
        for bead in self._open:
            if not bead.track.ended:
                bead.track.end(bead.track.last_pose_t)
            self._close(bead)
        self._open = []

    def open_layers(self) -> set[int]:
        """The layers of the beads still open (being laid, or ended but collecting marks)."""
        return {b.track.info.layer for b in self._open}

    def track_of(self, bead_id: int) -> BeadTrack | None:
        """The track of a bead still open (being laid, or ended but collecting)."""
        return next((b.track for b in self._open if b.track.info.bead_id == bead_id), None)

    def take_gaps(self) -> list[Gap]:
        gaps, self._gaps = self._gaps, []
        return gaps

    # --- poses ----------------------------------------------------------------------------

    def sync_poses(self) -> None:
        """Walk the open beads' tracks up to the newest pose in the buffer."""
        t, pos = self.buffer.samples_after_robot(self._synced_t)
        if not len(t):
            return
        for bead in self._open:
            track = bead.track
            # an ended bead still takes the poses stamped up to its end that arrive after
            # BEAD_END (the robot sends the event before that tick's pose; a real controller's
            # tasks race too): without them its last 0.1-0.3 mm, and so its last mark, go
            if track.ended and float(t[0]) > track.end_robot_t:  # type: ignore[operator]
                continue
            for ti, pi in zip(t, pos, strict=True):
                track.add_pose(float(ti), pi)  # takes none stamped after the end
            self._collect(bead)
        self._synced_t = float(t[-1])

    def _feed(self, bead: _Open) -> None:
        t, pos = self.buffer.samples_after_robot(bead.track.start_robot_t - 1e-9)
        for ti, pi in zip(t, pos, strict=True):
            bead.track.add_pose(float(ti), pi)
        self._collect(bead)

    def _collect(self, bead: _Open) -> None:
        new = bead.track.new_marks()
        self.counters.marks += len(new)
        for mark in new:  # a mark the pose stream missed the place of is a gap at once
            if mark.in_pose_hole:
                self._gap(bead, mark)
            else:
                bead.pending.append(mark)

    # --- frames ---------------------------------------------------------------------------

    def offer(self, frame: CameraFrame, now_pc_t: float) -> tuple[FrameVerdict, list[Capture]]:
        """Place the pending marks this frame sees. WAIT: call again when more poses came
        (until `capture.pose_wait_s` after arrival, then it is NO_POSE)."""
        self.last_T_world_camera = None
        r = self.buffer.robot_time(frame.pc_t)
        if isinstance(r, PoseMiss):
            return self._no_pose()
        span = self.buffer.span
        if span is None or r > span[1]:
            if now_pc_t - frame.arrival_pc_t < self.cfg.pose_wait_s:
                return FrameVerdict.WAIT, []
            return self._no_pose()
        pose = self.buffer.locate_robot(r)
        if isinstance(pose, PoseMiss):
            return self._no_pose()
        self.sync_poses()
        self.counters.frames += 1
        T = self.mount.world_camera(pose.position, pose.orientation)
        self.last_T_world_camera = T
        captures: list[Capture] = []
        for bead in list(self._open):
            captures.extend(self._place(bead, frame, r, pose.position, T, now_pc_t))
        if captures:  # a fit over the pose buffer: only for the frames that measure
            speed = self.buffer.speed_at_robot(r)
            captures = [replace(c, speed_mm_s=speed) for c in captures]
        self.counters.captures += len(captures)
        return FrameVerdict.USED, captures

    def _no_pose(self) -> tuple[FrameVerdict, list[Capture]]:
        self.counters.frames_without_pose += 1
        for bead in self._open:
            bead.frames_without_pose += 1
        return FrameVerdict.NO_POSE, []

    def _behind(self, track: BeadTrack, mark: Mark, r: float, nozzle: np.ndarray) -> float | None:
        """How far the nozzle is past the mark, in the window's terms; None: not yet."""
        if r < mark.robot_t:
            return None
        s = track.s_at(r)
        if s is None:
            return None
        behind = s - mark.s_mm
        if track.ended and r > track.end_robot_t and behind < self.cfg.behind_min_mm:  # type: ignore[operator]
            # the bead's last marks: measurable once the nozzle has lifted or moved clear
            clear = float(np.linalg.norm(nozzle - mark.position_mm))
            if clear >= self.cfg.end_clearance_mm:
                return self.cfg.behind_min_mm
        return behind

    def _place(self, bead: _Open, frame: CameraFrame, r: float, nozzle: np.ndarray,
               T: np.ndarray, now: float) -> list[Capture]:
        track, out, keep = bead.track, [], deque()
        for mark in bead.pending:
            behind = self._behind(track, mark, r, nozzle)
            if behind is None or behind < self.cfg.behind_min_mm:
                keep.append(mark)
                continue
            if behind > self.cfg.behind_max_mm:
                self._gap(bead, mark)
                continue
            bead.seen_in_window.add(mark.index)
            geom = self.geometry(mark, track.info)
            z_max = 2.0 * track.info.target_height_mm + 1.0
            if slice_in_view(geom, self.camera.K, T, (self.camera.height, self.camera.width),
                             z_max):
                to_end = track.length_mm - mark.s_mm if track.ended else None
                out.append(Capture(mark, frame, geom, T, r, None, behind, now - frame.pc_t,
                                   to_end))
            else:
                keep.append(mark)
        bead.pending = keep
        if track.ended and r > track.end_robot_t + END_LINGER_S:  # type: ignore[operator]
            self._close(bead)
            self._open.remove(bead)
        return out

    def geometry(self, mark: Mark, info: BeadInfo) -> SliceGeometry:
        """The slice rectangle at a mark: centred on it, along its direction, on the bead's
        base (the nozzle path less the bead's target height)."""
        d = mark.direction
        origin = mark.position_mm / 1000.0
        origin = np.array([origin[0], origin[1], origin[2] - info.target_height_mm / 1000.0])
        along = np.array([d[0], d[1], 0.0])
        across = np.array([d[1], -d[0], 0.0])
        return SliceGeometry(origin, along, across, self.profiler.slice_mm / 2000.0,
                             self.profiler.span_mm / 1000.0)

    # --- gaps -----------------------------------------------------------------------------

    def _reason(self, bead: _Open, mark: Mark, closing: bool) -> GapReason:
        if mark.in_pose_hole or mark.s_mm > bead.track.length_mm + bead.track.end_tolerance_mm:
            return GapReason.POSE_GAP
        if mark.index in bead.seen_in_window:
            return GapReason.OUT_OF_VIEW
        if closing:
            return GapReason.BEAD_END
        return GapReason.NO_POSE if bead.frames_without_pose else GapReason.NO_FRAME

    def _gap(self, bead: _Open, mark: Mark, closing: bool = False) -> None:
        reason = self._reason(bead, mark, closing)
        self.counters.gap_marks += 1
        last = self._gaps[-1] if self._gaps else None
        if (last is not None and last.bead_id == mark.bead_id and last.reason is reason
                and last.last_index == mark.index - 1):
            self._gaps[-1] = Gap(last.bead_id, last.layer, last.first_index, mark.index,
                                 last.s_from_mm, mark.s_mm, reason)
        else:
            self._gaps.append(Gap(mark.bead_id, mark.layer, mark.index, mark.index, mark.s_mm,
                                  mark.s_mm, reason))

    def _close(self, bead: _Open) -> None:
        bead.track.reckon_end()
        self._collect(bead)
        for mark in bead.pending:
            self._gap(bead, mark, closing=True)
        bead.pending.clear()
