"""The control loop in the daemon: the controller ticked at a fixed rate, its setpoint written
to the actuator, and the rules that put the actuator in its safe state.

The safe value is written, with a fault that says why:
- a measurement goes stale: no usable slice for `stale_slices` marks' worth of travel while a
  bead is laid (the camera died, the profiler fails on every slice). Flow without eyes is the
  open loop this product exists to end; feedforward alone can be chosen by configuration
  later, but it is never fallen back to silently;
- the robot link is lost;
- the actuator fails a write (then a `go_safe` is tried at once; control resumes with the
  first write it takes again);
- the loop stops (SIGTERM, the end of a job).
Between beads the controller itself commands the safe value (`laying=False`).

A write goes out when the setpoint moved by at least one device step, or every
`refresh_s`, so a device watchdog keeps seeing traffic. Every write is bounded twice: by the
controller's clamp and slew limit, and by the driver's own clamp.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass

from cellctl.aio import wait_set
from cellctl.control.flow import FlowController
from cellctl.faults import FaultLog
from cellctl.link.pose_buffer import PoseBuffer
from cellctl.log import get_logger
from devices.actuator import ActuatorError, FlowActuator

log = get_logger("cellctl.control")

SpeedSource = Callable[[], tuple[float, float] | None]  # -> (speed mm/s, accel mm/s^2)
# (bead id, measured speed mm/s) -> the speed planned ahead for the feedforward, or None
PlannedSpeed = Callable[[int | None, float], float | None]


class PoseSpeed:
    """The tool's speed and acceleration from the pose buffer's newest samples, for the
    feedforward: a `SpeedSource`. The acceleration is the change since the previous call."""

    def __init__(self, buffer: PoseBuffer, now: Callable[[], float] = time.monotonic) -> None:
        self.buffer = buffer
        self.now = now
        self._v = 0.0
        self._t: float | None = None

    def __call__(self) -> tuple[float, float] | None:
        span = self.buffer.span  # the newest sample's time, without building the sample
        v = None if span is None else self.buffer.speed_at_robot(span[1])
        if v is None:
            return None
        now = self.now()
        a = 0.0 if self._t is None else (v - self._v) / max(now - self._t, 1e-3)
        self._v, self._t = v, now
        return v, a


@dataclass(frozen=True)
class StartGate:
    """How a bead's start is led (docs/control.md, the start). The robot waits after
    BEAD_START for BEAD_GO; meanwhile the flow is commanded for the bead's speed, as if the
    tool were under way, and BEAD_GO goes once the valve model says `ready` of that flow
    reaches the nozzle `go_lead_s` from now (the robot's reaction: a link cycle, its poll),
    or `max_wait_s` after BEAD_START at the latest. The dead time and the valve's lag are
    then spent with the tool at the start point, not along the bead's first millimetres."""

    ready: float = 0.9
    max_wait_s: float = 0.5
    go_lead_s: float = 0.01
    hold_s: float = 0.3  # after BEAD_GO the flow stays at the bead's speed until the tool
    # reaches 90 % of it, or this long: the poses show the tool's speed a dead time late


@dataclass
class _Start:
    bead_id: int
    speed_mm_s: float
    t0: float
    go_t: float | None = None


@dataclass
class LoopCounters:
    ticks: int = 0
    writes: int = 0
    write_errors: int = 0
    safe_writes: int = 0
    slices_used: int = 0
    go_ready: int = 0  # BEAD_GO sent: the flow was up
    go_late: int = 0  # BEAD_GO sent at max_wait_s, the flow not up (a slew limit, a weak valve)
    go_safe: int = 0  # BEAD_GO sent at once: the loop holds the safe value


class ControlLoop:
    def __init__(self, controller: FlowController, actuator: FlowActuator, faults: FaultLog,
                 speed: SpeedSource, *, rate_hz: float = 100.0, spacing_mm: float = 2.5,
                 stale_slices: int = 8, min_stale_s: float = 1.0, refresh_s: float = 0.2,
                 write_timeout_s: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 link_up: Callable[[], bool] | None = None,
                 area_scale: Callable[[], float] | None = None,
                 after_step: Callable[[float, bool], None] | None = None,
                 go: Callable[[int], None] | None = None,
                 start_gate: StartGate = StartGate(),
                 retract: tuple[float, float] = (0.0, 0.0),
                 planned: PlannedSpeed | None = None) -> None:
        self.controller = controller
        self.actuator = actuator
        self.faults = faults
        self.speed = speed
        self.period = 1.0 / rate_hz
        self.spacing_mm = spacing_mm
        self.stale_slices = stale_slices
        self.min_stale_s = min_stale_s
        self.refresh_s = refresh_s
        self.write_timeout_s = write_timeout_s
        self.clock = clock
        self.link_up_fn = link_up  # polled each tick: the robot link's state
        self.area_scale_fn = area_scale  # polled each tick: the geometry corrections' factor
        # after each step: (time the step ended, whether it wrote). The daemon stamps the
        # slices the step acted on with their latency to the actuator, and feeds the watchdog.
        self.after_step = after_step
        # BEAD_GO to the robot, waiting at a bead's start (None: nobody waits; the link
        # answers at once)
        self.go = go
        self.start_gate = start_gate
        self._start: _Start | None = None
        self._bead_speed = 0.0  # the programmed speed of the bead being laid (0: unknown)
        self._bead_id: int | None = None
        # the job's planned speed ahead of the tool (speed_plan.py; None: the speed's trend)
        self.planned = planned
        # (level, seconds) after each BEAD_END before the safe value: a suck-back
        self.retract_level, self.retract_s = retract
        self._retract_until: float | None = None
        self._stepping = asyncio.Lock()  # a step now (after a slice) and the tick never overlap
        self.counters = LoopCounters()
        self.laying = False
        self.link_up = True
        self.safe_reason: str | None = None  # set: the loop holds the safe value
        self._last_slice_t: float | None = None
        self._bead_start_t: float | None = None
        self._written: float | None = None
        self._written_t = 0.0
        self.write_started_t: float | None = None  # the last write's request (latency stages)

    # --- inputs -----------------------------------------------------------------------------

    def bead_start(self, target_area_mm2: float, nominal_flow: float, speed_mm_s: float,
                   bead_id: int | None = None) -> None:
        """BEAD_START; with `bead_id` and a `go`, the robot waits for BEAD_GO (StartGate)."""
        self.controller.start_bead(target_area_mm2, nominal_flow, speed_mm_s)
        self.laying = True
        self._bead_start_t = self.clock()
        self._bead_speed = speed_mm_s
        self._bead_id = bead_id
        self._start = (_Start(bead_id, speed_mm_s, self._bead_start_t)
                       if self.go is not None and bead_id is not None and speed_mm_s > 0
                       else None)
        self._last_slice_t = None
        if self.safe_reason == "stale":  # a new bead gets its chance to be seen
            self.safe_reason = None

    def bead_end(self) -> None:
        self.laying = False
        self._start = None
        if self.retract_s > 0:
            self._retract_until = self.clock() + self.retract_s

    def seen(self) -> None:
        """A bead was measured (whether or not the slice can teach the controller): the
        measurement is alive."""
        self._last_slice_t = self.clock()
        if self.safe_reason == "stale":
            self.safe_reason = None
            log.info("control_resumed", reason="slices again")

    def slice(self, t_laid: float, speed_mm_s: float, area_mm2: float,
              slice_mm: float = 2.5) -> None:
        """A slice the controller may learn from (it also counts as `seen`)."""
        self.seen()
        if self.controller.on_slice(t_laid, speed_mm_s, area_mm2, self.clock(),
                                    slice_mm) is not None:
            self.counters.slices_used += 1

    def link_lost(self) -> None:
        self.link_up = False
        self._go_safe_soon("link", "CONTROL_LINK_LOST", "the robot link is down")

    def link_back(self) -> None:
        self.link_up = True
        if self.safe_reason == "link":
            self.safe_reason = None

    # --- the loop -----------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        """Tick until `stop`, then write the safe value."""
        next_t = self.clock()
        try:
            while not stop.is_set():
                await self.step()
                next_t += self.period
                delay = next_t - self.clock()
                if delay < -self.period:  # fell behind (a stall): do not catch up in a burst
                    next_t = self.clock()
                    delay = 0.0
                await wait_set(stop, delay)
        finally:
            await self.go_safe("stop")

    async def step(self) -> None:
        """One tick: check the safety rules, run the controller, write if needed. Also
        called at once by whoever just fed a slice (the daemon's capture path), so a
        correction goes out within the frame that measured it."""
        async with self._stepping:
            wrote = await self._step()
            if self.after_step is not None:
                self.after_step(self.clock(), wrote)

    async def _step(self) -> bool:
        now = self.clock()
        self.counters.ticks += 1
        if self.link_up_fn is not None:
            up = self.link_up_fn()
            if not up and self.link_up and self.laying:
                self.link_lost()
            elif up and not self.link_up:
                self.link_back()
        sample = self.speed()  # once a tick: a fit over the pose buffer
        self._check_stale(now, sample)
        if self.safe_reason is not None:
            u = self.actuator.info.safe_value
            self._release_start(now)  # no flow is coming: the robot need not wait
        else:
            v, a = sample if sample is not None else (0.0, 0.0)
            if self.area_scale_fn is not None:
                self.controller.area_scale = self.area_scale_fn()
            starting, dead = self._starting(now, v), self.controller.params.dead_time_s
            ahead = (self.planned(self._bead_id, v)
                     if self.planned is not None and self.laying and not starting else None)
            if starting:  # the tool stands (or starts): command the bead's flow already
                v, a = max(v, self._start.speed_mm_s), 0.0  # type: ignore[union-attr]
            elif ahead is not None:  # the plan says what comes: its speed, already ahead
                v, a = ahead, 0.0
            elif self._bead_speed > 0 and a > 0 and dead > 0:  # the lead on the speed's trend
                # never goes past the programmed speed: the tool does not (an override only
                # slows it); at the end of a start's ramp the trend's lag read 3x the flow
                a = min(a, max(self._bead_speed - v, 0.0) / dead)
            u = self.controller.tick(now, v, a,
                                     laying=self.laying and (sample is not None or starting))
            if starting:
                self._gate(now)
            elif self._retracting(now):
                u = self.controller.hold(self.retract_level)
        if (self._written is None or abs(u - self._written) >= self.actuator.info.resolution
                or now - self._written_t >= self.refresh_s):
            return await self._write(u, now)
        return False

    def _retracting(self, now: float) -> bool:
        """Within retract_s after a BEAD_END, no bead started since: the suck-back level."""
        if self._retract_until is None or self.laying or now >= self._retract_until:
            self._retract_until = None
            return False
        return True

    # --- a bead's start (StartGate) ---------------------------------------------------------

    def _starting(self, now: float, v: float) -> bool:
        """In a bead's start phase: the robot waits for BEAD_GO, or has just been sent it and
        is not up to speed in the poses yet."""
        st = self._start
        if st is None or not self.laying:
            return False
        if st.go_t is not None and (v >= 0.9 * st.speed_mm_s
                                    or now - st.go_t >= self.start_gate.hold_s):
            self._start = None  # under way: the poses lead the flow from here
            return False
        return True

    def _gate(self, now: float) -> None:
        """BEAD_GO once the modelled flow at the nozzle is up, or at the latest max_wait_s."""
        st, gate = self._start, self.start_gate
        if st is None or st.go_t is not None:
            return
        q = self.controller.flow_at_nozzle(now + gate.go_lead_s)
        if q is not None and q >= gate.ready * self.controller.feedforward(st.speed_mm_s):
            self.counters.go_ready += 1
            self._send_go(st, now)
        elif now - st.t0 >= gate.max_wait_s:
            self.counters.go_late += 1
            self.faults.raise_fault("CONTROL_START_LATE", f"bead {st.bead_id}: the flow was not "
                                    f"up at the nozzle {gate.max_wait_s:g} s after BEAD_START",
                                    "BEAD_GO sent; the bead's start may be laid thin")
            self._send_go(st, now)

    def _release_start(self, now: float) -> None:
        st = self._start
        if st is not None and st.go_t is None:
            self.counters.go_safe += 1
            self._send_go(st, now)

    def _send_go(self, st: _Start, now: float) -> None:
        st.go_t = now
        # the staleness clock runs from when the tool goes: a slice before it was the last
        # bead's (its last marks, measured after its end), not this one's (nominal: one
        # CONTROL_STALE in a benchmark run, the clock started by such a slice in the wait)
        self._bead_start_t, self._last_slice_t = now, None
        if self.go is not None:
            self.go(st.bead_id)

    def _check_stale(self, now: float, sample: tuple[float, float] | None) -> None:
        if not self.laying or self.safe_reason is not None:
            return
        v = sample[0] if sample else 0.0
        since = self._last_slice_t if self._last_slice_t is not None else self._bead_start_t
        if since is None or v <= 1e-3:
            return
        limit = max(self.stale_slices * self.spacing_mm / v, self.min_stale_s)
        if now - since > limit:
            self._go_safe_soon("stale", "CONTROL_STALE",
                               f"no usable slice for {now - since:.2f} s at {v:.1f} mm/s "
                               f"(allowed {limit:.2f} s: {self.stale_slices} marks)")

    def _go_safe_soon(self, reason: str, code: str, detail: str) -> None:
        """Hold the safe value from the next tick on (recorded as a correction, with a fault)."""
        if self.safe_reason is None:
            self.safe_reason = reason
            self.controller.safe(self.clock(), reason)
            self.faults.raise_fault(code, detail, f"flow set to the safe value "
                                    f"{self.actuator.info.safe_value:g} {self.actuator.info.unit}")

    async def _write(self, u: float, now: float) -> bool:
        """True when the actuator took the value."""
        self.write_started_t = self.clock()
        try:
            # a timeout scope, not wait_for: wait_for (3.11) runs the write in a task of its
            # own, so the request left a loop turn later, after whatever else was ready
            async with asyncio.timeout(self.write_timeout_s):
                got = await self.actuator.write(u)
            self._written, self._written_t = got, now
            self.counters.writes += 1
            if self.safe_reason == "actuator":  # it answers again: control resumes
                self.safe_reason = None
                log.info("control_resumed", reason="the actuator answers again")
            return True
        except (ActuatorError, TimeoutError) as exc:
            self.counters.write_errors += 1
            self.faults.raise_fault("ACTUATOR_FAILED", f"{self.actuator.info.address}: "
                                    f"{self._failure(exc)}", "trying the safe value")
            if self.safe_reason is None:
                self.safe_reason = "actuator"
            await self._go_safe("actuator")
            return False

    def _failure(self, exc: Exception) -> str:
        """What went wrong, in words: a driver's error says it; the loop's own timeout (a
        device that takes the request and never answers, within the driver's retries) has
        no message of its own."""
        if isinstance(exc, TimeoutError) and not str(exc):
            return (f"no answer within control's write timeout of {self.write_timeout_s:g} s "
                    f"(the device or the link is not answering)")
        return str(exc)

    async def go_safe(self, cause: str) -> None:
        """Write the safe value now (best effort: a failure is logged, not raised). After a
        step in flight, never before it: the last value the device gets is the safe one."""
        async with self._stepping:
            await self._go_safe(cause)

    async def _go_safe(self, cause: str) -> None:
        self.controller.safe(self.clock(), cause)
        try:
            async with asyncio.timeout(self.write_timeout_s):
                await self.actuator.go_safe()
            self._written, self._written_t = self.actuator.info.safe_value, self.clock()
            self.counters.safe_writes += 1
        except (ActuatorError, TimeoutError) as exc:
            log.error("safe_value_not_written", actuator=self.actuator.info.address,
                      error=self._failure(exc), hint="the device's own watchdog must drop it")
