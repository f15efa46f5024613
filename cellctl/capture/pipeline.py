"""Robot events and camera frames in, measured slices and gaps out: the scheduler and the
profiler joined, with no I/O of its own, so the live daemon and `cellctl replay` run exactly
the same code on the same sequence of inputs and get the same results.

Per bead the cross-section family is learnt from the bead's first slices (ShapeLearner), then
each slice fits only its size, warm-started from the previous slice. What the control step
does not need waits for after it (`measure_deferred`): the learning's free fits, and the
slices within a bead width of an end. The neighbour bead's
position, which fill classification needs (docs/profiler.md: 97 % with it, 60 % without), is
the nearest earlier bead of the same layer, taken from its recorded track.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.capture.bead_ends import (
    beside_reason,
    halves,
    near_end,
    past_end,
    uniform_reason,
)
from cellctl.capture.layer_tops import LayerTops
from cellctl.capture.nearest import NearestPoints
from cellctl.capture.scheduler import Capture, CaptureScheduler, FrameVerdict, Gap
from cellctl.capture.surface import SurfaceMemory
from cellctl.capture.track import BeadInfo
from cellctl.config.schema import Settings
from cellctl.link.pose_buffer import PoseBuffer
from cellctl.link.protocol import BeadEnd, BeadStart, JobEnd, Message
from cellctl.profiler.frame import SliceGeometry, profile_frame
from cellctl.profiler.learner import ShapeLearner
from cellctl.profiler.result import SliceProfile, failed
from cellctl.profiler.shapes import PARABOLIC, BeadShape
from cellctl.profiler.slice import fixed_shape
from devices.camera import CameraFrame, CameraInfo
from devices.mount import CameraMount

Sink = Callable[[dict[str, Any]], None]
NEIGHBOUR_REACH = 2.0  # a neighbour further than this many target widths is not one
# a bead's first slices are measured with the shape the last bead learnt, and the run's first
# bead's with the parabola: the section most beads are modelled with (and the learner's q = 1)
FIRST_SHAPE = PARABOLIC


@dataclass
class _BeadState:
    info: BeadInfo
    learner: ShapeLearner = field(default_factory=lambda: ShapeLearner(window=40))
    shape: BeadShape | None = None
    previous: SliceProfile | None = None


def slice_record(cap: Capture, prof: SliceProfile, info: BeadInfo, now_pc_t: float,
                 hint: float | None, geometry: SliceGeometry | None = None) -> dict[str, Any]:
    """One measured slice as the store and the JSON-lines outputs hold it."""
    m = cap.mark
    p = prof.to_dict()
    return {
        "type": "slice", "bead_id": m.bead_id, "layer": m.layer, "index": m.index,
        "s_mm": round(m.s_mm, 4), "x_mm": round(float(m.position_mm[0]), 4),
        "y_mm": round(float(m.position_mm[1]), 4), "z_mm": round(float(m.position_mm[2]), 4),
        "t": round(cap.frame.pc_t, 6), "frame": cap.frame.counter,
        "speed_mm_s": None if cap.speed_mm_s is None else round(cap.speed_mm_s, 3),
        "behind_mm": round(cap.behind_mm, 3), "frame_age_ms": round(cap.frame_age_s * 1e3, 3),
        "turn_deg": round(m.turn_deg, 2), "laid_robot_t": m.robot_t,
        "to_end_mm": None if cap.to_end_mm is None else round(cap.to_end_mm, 3),
        "speed_laid_mm_s": round(m.speed_mm_s, 3),
        "target_width_mm": info.target_width_mm, "target_height_mm": info.target_height_mm,
        "neighbour_hint_mm": None if hint is None else round(hint, 3),
        "ok": prof.ok, "reason": prof.reason, "width_mm": p["width_mm"],
        "height_mm": p["height_mm"], "area_mm2": p["area_mm2"], "centre_mm": p["centre_mm"],
        "fill": p["fill"], "fill_ratio": p["fill_ratio"], "shape": p["shape"],
        "n_points": prof.n_points,
        "top_z_mm": (None if p.get("top_z_mm") is None else round(
            1000.0 * float((geometry or cap.geometry).origin[2]) + p["top_z_mm"], 4)),
        "latency_ms": round((now_pc_t - cap.frame.arrival_pc_t) * 1e3, 3),
        "t_arrival": round(cap.frame.arrival_pc_t, 6),  # the frame reached the PC
    }


def gap_record(gap: Gap) -> dict[str, Any]:
    return {"type": "gap", "bead_id": gap.bead_id, "layer": gap.layer,
            "first_index": gap.first_index, "last_index": gap.last_index,
            "s_from_mm": round(gap.s_from_mm, 4), "s_to_mm": round(gap.s_to_mm, 4),
            "marks": gap.marks, "reason": gap.reason.value}


class CapturePipeline:
    """Feed `on_robot_event` and `on_frame` in arrival order; records go to `sink`."""

    def __init__(self, settings: Settings, buffer: PoseBuffer, camera: CameraInfo,
                 sink: Sink, *, surfaces: SurfaceMemory | None = None) -> None:
        self.settings = settings
        self.camera = camera
        self.sink = sink
        self.scheduler = CaptureScheduler(settings.capture, settings.profiler, camera,
                                          CameraMount(settings.camera), buffer)
        self._beads: dict[int, _BeadState] = {}
        self._layer_paths: dict[int, NearestPoints] = {}  # earlier beads' xy path vertices
        self._current: int | None = None
        self.tops = LayerTops()  # measured crest z per layer, by position
        # the previous bead's surface: a slice's "before", and the fill correction's neighbour
        self.surfaces = surfaces if surfaces is not None else SurfaceMemory()
        self._base_step: float | None = None
        self._deferred: list[Callable[[], None]] = []  # for after the control step
        self._last_shape: BeadShape = FIRST_SHAPE  # the last shape a bead learnt
        self.slices = 0
        self.failed_slices = 0

    # --- robot events ---------------------------------------------------------------------

    def on_robot_event(self, msg: Message) -> None:
        self.measure_deferred()
        if isinstance(msg, BeadStart):
            self._remember_current()
            info = BeadInfo(msg.bead_id, msg.layer, msg.target_width, msg.target_height,
                            msg.nominal_flow)
            self._beads[msg.bead_id] = _BeadState(info, shape=fixed_shape(self.settings.profiler))
            self._current = msg.bead_id
            self.scheduler.bead_start(info, msg.robot_time, np.array(msg.position_mm))
        elif isinstance(msg, BeadEnd):
            self.scheduler.bead_end(msg.bead_id, msg.robot_time, np.array(msg.position_mm))
        elif isinstance(msg, JobEnd):
            self.scheduler.job_end(msg.robot_time)
        self._emit_gaps()

    def finish(self) -> None:
        self.measure_deferred()
        self._remember_current()
        self.scheduler.finish()
        self._emit_gaps()

    def _remember_current(self) -> None:
        if self._current is None:
            return
        track = self.scheduler.track_of(self._current)
        path = track.vertices(min_spacing_mm=0.5) if track is not None else None
        info = self._beads[self._current].info
        if path is not None and len(path) >= 2:
            xy = path[:, :2]
            self._layer_paths.setdefault(info.layer, NearestPoints()).extend(
                xy, np.zeros(len(xy)))
        self.surfaces.close(self._current, cap_mm=info.target_width_mm,
                            length_mm=track.length_mm if track is not None else None)
        self._current = None

    # --- frames ---------------------------------------------------------------------------

    def on_frame(self, frame: CameraFrame, now_pc_t: float) -> tuple[FrameVerdict, int]:
        """Offer a frame; returns the verdict and how many slices it located. The slices the
        control can learn from are measured now; those within a bead width of an end (never
        control's, and three profiles each: bead_ends.py) wait for `measure_deferred`, so a
        frame that holds both does not hold the correction up by the end's ~6 ms."""
        self.measure_deferred()
        verdict, captures = self.scheduler.offer(frame, now_pc_t)
        for cap in captures:  # each converts only its crop of the raw frame
            if self._end_of(cap) is None:
                self._measure(cap, frame, now_pc_t)
            else:
                self._deferred.append(lambda c=cap: self._measure(c, frame, now_pc_t))
        self._emit_gaps()
        return verdict, len(captures)

    def measure_deferred(self) -> int:
        """Do what the last frame left for after the control step: its end slices, and the
        free fits that teach a bead its shape while its first slices are measured with the
        last bead's (each with the frame's own time, so a replay gets the same). The live
        path calls this after the step; every other input calls it first, so the records
        come out in the same order however the caller interleaves. Returns how many."""
        todo, self._deferred = self._deferred, []
        for work in todo:
            work()
        return len(todo)

    def _learn(self, state: _BeadState, free_fit: SliceProfile) -> None:
        """One freely fitted slice into the bead's learner; its shape once it has enough."""
        if state.shape is not None:
            return
        state.learner.observe(free_fit)
        state.shape = state.learner.shape()
        if state.shape is not None:
            self._last_shape = state.shape

    def _end_of(self, cap: Capture) -> str | None:
        state = self._beads.get(cap.mark.bead_id)
        width = state.info.target_width_mm if state is not None else 0.0
        return near_end(cap.mark.s_mm, cap.to_end_mm, width)

    def _measure(self, cap: Capture, frame: CameraFrame, now_pc_t: float) -> None:
        state = self._beads.get(cap.mark.bead_id)
        if state is None:  # a bead whose BEAD_START this pipeline never saw
            state = self._beads.setdefault(cap.mark.bead_id, _BeadState(BeadInfo(
                cap.mark.bead_id, cap.mark.layer, 0.0, 0.0)))
        hint = self._neighbour_hint(cap, state.info)
        geometry, substrate = self._on_layer_below(cap)
        end = self._end_of(cap)
        length = None if cap.to_end_mm is None else cap.mark.s_mm + cap.to_end_mm
        cap_reason = past_end(geometry, cap.mark.s_mm, length, end) if end else None

        def measure(g: SliceGeometry, previous: SliceProfile | None,
                    shape: BeadShape | None = state.shape) -> SliceProfile:
            return profile_frame(frame.depth, self.camera.K, cap.T_world_camera,
                                 self.settings.profiler, geometry=g, shape=shape,
                                 previous=previous, neighbour_hint_mm=hint,
                                 substrate_z_mm=substrate, depth_scale_m=frame.depth_scale_m)

        learning = state.shape is None and self.settings.profiler.method == "fit" and not end
        if cap_reason is not None:  # bead_ends.py: the cap, not a section
            prof = failed(cap_reason, method=self.settings.profiler.method)
        elif learning:
            # the free fits that learn this bead's shape cost 5-15 ms a slice: measure with
            # the last bead's shape now (a size fit, as every later slice; before any bead
            # has learnt one, the parabola), learn after the control step
            previous = state.previous
            prof = measure(geometry, previous, self._last_shape)
            self._deferred.append(lambda: self._learn(state, measure(geometry, previous)))
        else:
            prof = measure(geometry, None if end else state.previous)
            if end and prof.ok:  # one section along the slice, or none; this bead's only
                why = (beside_reason(end, prof, hint)
                       or uniform_reason(end, *(measure(h, None) for h in halves(geometry))))
                if why is not None:
                    prof = failed(why, method=prof.method, n_points=prof.n_points, y_mm=prof.y_mm)
        if not end:  # an end slice (measured after the frame's others) leaves the warm start
            state.previous = prof if prof.ok else None
        self.slices += 1
        self.failed_slices += 0 if prof.ok else 1
        record = slice_record(cap, prof, state.info, now_pc_t, hint, geometry)
        record["base_step_mm"] = None if self._base_step is None else round(self._base_step, 3)
        if record["top_z_mm"] is not None:
            self.tops.add(cap.mark.layer, record["x_mm"], record["y_mm"], record["top_z_mm"])
        record["own_area_mm2"] = None
        if prof.ok and prof.section is not None:
            own = self.surfaces.own_area(cap.mark.layer, geometry, prof.section,
                                         (float(prof.left_edge_mm), float(prof.right_edge_mm)))
            record["own_area_mm2"] = None if own is None else round(own, 4)
            self.surfaces.add(cap.mark.bead_id, cap.mark.layer, geometry, prof.section,
                              s_mm=cap.mark.s_mm)
        self.sink(record)

    def _on_layer_below(self, cap: Capture) -> tuple[SliceGeometry, float | None]:
        """A bead on an earlier layer stands on that layer's top, which cannot be seen beside
        a wall: the slice's base is the top measured there (else the nominal one) and the
        profiler's substrate is held at it, so the area is this bead's, not the wall's."""
        self._base_step = None
        if cap.mark.layer == 0:
            return cap.geometry, None
        top = self.tops.value(cap.mark.layer - 1, float(cap.mark.position_mm[0]),
                              float(cap.mark.position_mm[1]))
        g = cap.geometry
        self._base_step = self._step_below(cap, top)
        if top is None:
            return g, 0.0
        return g.standing_on(top), 0.0

    def _step_below(self, cap: Capture, top: float | None) -> float | None:
        """How much the layer below's top changes within a slice's length of the mark: a
        step there (the edge of a low spot) makes this slice's area uncertain."""
        if top is None:
            return None
        d = cap.mark.direction[:2] * self.settings.profiler.slice_mm
        p = cap.mark.position_mm[:2]
        near = [self.tops.value(cap.mark.layer - 1, float(q[0]), float(q[1])) for q in (p - d, p + d)]
        return max((abs(v - top) for v in near if v is not None), default=0.0)

    def _neighbour_hint(self, cap: Capture, info: BeadInfo) -> float | None:
        """Across-track offset (bead frame x, mm) of the nearest earlier bead of this layer."""
        paths = self._layer_paths.get(cap.mark.layer)
        if not paths or not info.target_width_mm:
            return None
        here = cap.mark.position_mm[:2]
        found = paths.nearest(float(here[0]), float(here[1]))
        if found is None or found[0] > NEIGHBOUR_REACH * info.target_width_mm:
            return None
        best = (found[0], found[2])
        offset = float((best[1] - here) @ cap.geometry.across[:2])
        # beside this bead, not under or on it (a crossing, or the same bead's own start)
        return offset if abs(offset) >= 0.5 * info.target_width_mm else None

    def _emit_gaps(self) -> None:
        for gap in self.scheduler.take_gaps():
            self.sink(gap_record(gap))
