"""Measurements into the flow control, and what it did back into the store.

The daemon's one place that knows how a slice or a robot event moves the controller:
- BEAD_START gives the controller its target section and the model its gain, the geometry
  corrections their layer, the store its bead;
- each slice record gets the setpoint in force (before the store commits it), teaches the
  geometry corrections, keeps the measurement alive (`seen`), and when it is a clean
  cross-section (`usable_for_control`) moves the gain estimate and kicks the control loop,
  so its correction is written at once;
- after the control step that acted on a slice, the slice's latency from frame arrival to the
  end of the actuator write is stamped into the store, and the controller's corrections are
  committed with their causes.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from cellctl.config.schema import Settings
from cellctl.control.geometry import geometry_correction
from cellctl.control.slices import nozzle_ahead, take_slice, target_section_mm2
from cellctl.link.clock import ClockEstimator
from cellctl.link.pose_buffer import PoseBuffer
from cellctl.link.protocol import BeadEnd, BeadStart, JobEnd, JobStart, LayerStart, Message
from cellctl.service.control_loop import ControlLoop
from cellctl.store import RunStore

LATENCY_WINDOW = 2048  # the last slices' latencies kept for the status and the summary


class Feedback:
    """Wire `on_event` into the robot link, `on_record` into the capture service as its sink,
    and `after_step` into the control loop (the daemon does all three)."""

    def __init__(self, settings: Settings, clock: ClockEstimator, buffer: PoseBuffer,
                 store: RunStore | None, *, now: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        self.buffer = buffer
        self.store = store
        self.now = now
        self.closed_loop = settings.control.enabled
        self.geometry = geometry_correction(settings)
        self.loop: ControlLoop | None = None
        self.last_slice: dict[str, Any] | None = None
        self.slices = 0
        self.gap_marks = 0
        self._waiting: list[tuple[int, int, float]] = []  # (bead, index, frame arrival)
        self.latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)  # the last slices', to the write
        # where that time goes, per step that wrote after slices (ms from the frame's
        # arrival): the frame measured, the write's request sent, the write done
        self.latency_stages_ms: deque[tuple[float, float, float]] = deque(maxlen=LATENCY_WINDOW)
        self._processed_t: float | None = None
        self._step_task: asyncio.Task | None = None

    def attach(self, loop: ControlLoop) -> None:
        self.loop = loop
        loop.after_step = self.after_step
        c = self.settings.control
        # corrections from measurements, so feedback too: open loop (control.enabled false)
        # runs the feedforward alone
        if self.closed_loop and (c.layer_to_layer or c.fill_correction):
            loop.area_scale_fn = self.area_scale

    # --- robot events ------------------------------------------------------------------------

    def bead_speed(self, msg: BeadStart) -> float:
        """The speed nominal_flow is meant for: the print program's, else the configured one."""
        return msg.speed if msg.speed > 0 else self.settings.control.nominal_speed_mm_s

    def on_event(self, msg: Message) -> None:
        now = self.now()
        if isinstance(msg, BeadStart):
            if self.loop is not None:
                self.loop.bead_start(target_section_mm2(msg.target_width, msg.target_height),
                                     msg.nominal_flow, self.bead_speed(msg), msg.bead_id)
            self.geometry.start_bead(msg.bead_id, msg.layer, msg.target_width, msg.target_height)
            if self.store is not None:
                self.store.add_bead(msg.bead_id, msg.layer, msg.target_width,
                                    msg.target_height, msg.nominal_flow, now)
        elif isinstance(msg, BeadEnd):
            if self.loop is not None:
                self.loop.bead_end()
            self.geometry.end_bead()
            if self.store is not None:
                self.store.end_bead(msg.bead_id, now)
        elif isinstance(msg, JobStart):
            self.geometry.new_job()
            if self.store is not None:
                self.store.start_job(msg.name, now)
        elif self.store is not None and isinstance(msg, JobEnd):
            self.store.end_job(now)
        elif self.store is not None and isinstance(msg, LayerStart):
            self.store.start_layer(msg.layer, now)
        if self.store is not None and isinstance(msg, BeadStart | BeadEnd | LayerStart
                                                 | JobStart | JobEnd):
            fields = {s.name: getattr(msg, s.name) for s in msg.FIELDS}
            self.store.add_event(now, msg.NAME, fields)

    # --- slices ------------------------------------------------------------------------------

    def on_record(self, record: dict[str, Any]) -> None:
        """The capture service's sink: called before the record is stored."""
        if record["type"] != "slice":
            self.gap_marks += record.get("marks", 0)
            return
        self.slices += 1
        self.last_slice = record
        loop = self.loop
        record["flow_cmd"] = loop.controller.last_command if loop is not None else None  # recording.SINK_KEYS
        use = take_slice(record, self.settings, self.geometry)
        if loop is None:
            return
        if record["ok"]:
            loop.seen()
        if self.closed_loop and use is not None:
            loop.slice(self.clock.to_pc(use.laid_robot_t), use.speed_mm_s, use.area_mm2,
                       use.slice_mm)
            self._waiting.append((record["bead_id"], record["index"], record["t_arrival"]))

    async def after_frame(self) -> asyncio.Task | None:
        """The capture path, after a frame's slices: a slice moved the estimate, so the
        control loop steps now, and its correction goes out before the next frame is taken
        rather than at the next tick. In a task of its own, returned: the capture path waits
        for it only a bounded time (a valve that stops answering holds the step for its write
        timeout), and while one such step is still writing, the next slice waits for the
        tick."""
        if self._waiting:
            self._processed_t = self.now()
        if self._waiting and self.loop is not None and (
                self._step_task is None or self._step_task.done()):
            self._step_task = asyncio.create_task(self.loop.step(), name="control-step")
            return self._step_task
        return None

    async def settle(self) -> None:
        """Wait for a step the capture path started (at shutdown)."""
        if self._step_task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._step_task

    def area_scale(self) -> float:
        """The geometry corrections' factor where the material commanded now will land: a
        dead time and the led lag ahead of the nozzle. A step a slice kicked keeps the fill
        factor last read (up to a tick old, 0.25 mm at 25 mm/s; it is re-read every 0.5 mm):
        reading the neighbour costs more than the rest of the step."""
        loop = self.loop
        assert loop is not None
        p = loop.controller.params
        at = nozzle_ahead(self.buffer, p.dead_time_s + p.lag_s / p.advance)
        return 1.0 if at is None else self.geometry.scale_at(at, refresh=not self._waiting)

    # --- after the control step ----------------------------------------------------------------

    def after_step(self, t_done: float, wrote: bool) -> None:
        """The step that followed a slice wrote its correction (or found none to write):
        stamp those slices with their latency; commit the controller's new corrections."""
        if self._waiting:
            self._stages(t_done, wrote)
            for bead_id, index, arrival in self._waiting:
                latency = (t_done - arrival) * 1e3
                self.latencies_ms.append(latency)
                if self.store is not None:
                    self.store.set_actuator_latency(bead_id, index, round(latency, 3))
            self._waiting.clear()
        if self.geometry.corrections:
            if self.store is not None:
                for cause, factor, detail in self.geometry.corrections:
                    self.store.add_correction(t_done, cause, round(factor, 4), detail)
            self.geometry.corrections.clear()
        loop = self.loop
        if loop is not None and loop.controller.corrections:
            if self.store is not None:
                for c in loop.controller.corrections:
                    self.store.add_correction(c.t, c.cause, c.gain_estimate, c.detail)
            loop.controller.corrections.clear()  # the store has them: a daemon runs for days

    def _stages(self, t_done: float, wrote: bool) -> None:
        arrival = self._waiting[0][2]
        sent = self.loop.write_started_t if self.loop is not None else None
        if not wrote or sent is None or self._processed_t is None or sent < self._processed_t:
            return
        self.latency_stages_ms.append(tuple(round((t - arrival) * 1e3, 3) for t in (
            self._processed_t, sent, t_done)))

    def latency_stages(self) -> dict[str, dict[str, float]]:
        """Percentiles of the frame-to-valve stages: `measured` (the frame's slices profiled
        and handed on), `sent` (the control step's write request out), `written` (its answer
        in), each in ms from the frame's arrival."""
        if not self.latency_stages_ms:
            return {}
        a = np.asarray(self.latency_stages_ms)
        return {name: {f"p{q}": round(float(np.percentile(a[:, i], q)), 2) for q in (50, 90, 99)}
                for i, name in enumerate(("measured", "sent", "written"))}

    def latency_p99_ms(self) -> float | None:
        return float(np.percentile(self.latencies_ms, 99)) if self.latencies_ms else None
