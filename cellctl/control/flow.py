"""The flow controller: pure arithmetic, no I/O, a step per tick and an update per slice.

Plant: the bead's cross-section is A = G * q / v. Here q is the actuator's flow response to
the setpoint u (first-order lag `lag_s`, then `dead_time_s` of transport to the nozzle), v is
the tool speed, and G is the process gain. G is what drifts, clogs and changes with
viscosity.

Feedforward. To hold the target area A* the nozzle needs q = A* v / G, looking
`dead_time_s` ahead on the speed by its trend. The command leads the valve's lag, the idea of
Klipper's pressure advance. It is not the bare derivative term u = q + lag dq/dt, whose spike
the clamp and the slew limit would eat. Instead it follows a model: u = q_model +
advance * (q - q_model), where q_model is the modelled valve flow, so the modelled flow reaches
its target `advance` times faster than the valve alone would. Accelerations, corner
slow-downs and corrections then arrive at the nozzle when they are needed, not a lag later.

Feedback without the dead time in the loop. A slice is measured `behind_mm` after the nozzle
laid it: 0.1 to 1.6 s at 100 down to 5 mm/s. A PI on that delayed error would have to be
detuned to the slowest case. Instead, each slice is compared with what the model predicts for
the material laid at that very mark: the flow the model says was coming out of the nozzle when
it passed, divided by the speed then. The ratio measured / predicted estimates G directly.
This is the Smith-predictor structure, done in the bead's own coordinate, the arc length: the
dead time cancels because the prediction is delayed by exactly the same path. The estimate
is an alpha-beta tracker on log G, a PI on the gain's error:
- alpha takes a share of each observation's error at once;
- beta learns the gain's rate of change, so a drift is followed without a steady lag and the
  estimate is carried forward over the dead time to now.
Working in the log makes a 50 % clog and a 50 % surplus symmetric steps. An error beyond
`outlier_log` is used only once the next slice agrees with it, and then only up to
`outlier_log`: a single bad slice does not move the flow, a bad pair cannot move it by more
than x1.5, and a real clog costs one or two slice periods (0.125 s each at 20 mm/s). There is no windup
to guard against: the state is an estimate of the process, computed against the command
actually issued (clamped or not), not an accumulated control error.

Safety is the caller's rule, applied here: every command is clamped to [min, max] and
slew-limited, and `safe()` is what the daemon writes on a fault, a stale measurement or a stop.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ControllerParams:
    u_min: float
    u_max: float
    u_safe: float
    lag_s: float = 0.15  # actuator first-order time constant
    dead_time_s: float = 0.05  # valve to nozzle transport delay
    slew_per_s: float = 50.0  # largest setpoint change per second, in setpoint units
    advance: float = 4.0  # the lagged flow follows its target this many times faster than
    # the valve's own lag (1: no lead; the pressure-advance idea of 3D-printer firmware)
    alpha: float = 0.8  # share of a gain observation's error taken at once
    beta: float = 0.0  # share that goes into the gain's rate of change (0: steps settle
    # without overshoot; a 30 %-per-bead drift is followed within 2 % of area without it)
    max_gain_ratio: float = 4.0  # the estimate stays within [1/r, r] of the nominal
    max_rate_per_s: float = 0.5  # |d log G / dt| the tracker may believe
    max_flow_change: float = 0.05  # a slice laid while the flow moved more is not used
    outlier_log: float = 0.5  # an error beyond this (x1.65) waits for the next slice to agree
    history_s: float = 30.0  # how long commands are kept to predict old marks


@dataclass
class Correction:
    """Why the command moved: one per slice used (the store records them)."""

    t: float
    cause: str  # "slice", "stale", "bounds", ...
    gain_observed: float | None
    gain_estimate: float
    detail: str = ""


@dataclass
class FlowController:
    """Feed `tick(t, speed, accel)` at the control rate and `on_slice(...)` per measured
    slice; `tick` returns the setpoint to write."""

    params: ControllerParams
    target_area_mm2: float = 0.0
    area_scale: float = 1.0  # set by the geometry corrections (geometry.py) each tick
    nominal_gain: float = 1.0  # G from the job: area * speed / flow, mm^3/s per unit
    log_gain: float = 0.0  # the estimate of log(G / nominal_gain) at `_t_obs`
    log_rate: float = 0.0  # its rate of change, 1/s
    _t_obs: float | None = None  # laying time of the last slice used
    _held: float | None = None  # a large error waiting for the next slice to confirm it
    _u: float | None = None
    _q_model: float = 0.0  # the model's lagged flow at the valve (closed at start)
    _history: deque[tuple[float, float]] = field(default_factory=deque)  # (t, q at nozzle)
    _last_t: float | None = None
    corrections: list[Correction] = field(default_factory=list)

    # --- set-up -----------------------------------------------------------------------------

    def start_bead(self, target_area_mm2: float, nominal_flow: float, speed_mm_s: float) -> None:
        """BEAD_START: the job's target and its nominal flow at its nominal speed give the
        model's gain. What was learnt about the process is kept as the gain itself: G is the
        material's and the nozzle's, not the bead's, so a bead whose nominal flow implies
        another G (a print program's guess) starts from the G measured, not from its ratio
        to the guess (speed-ramp's second bead was laid 13 % wide for 25 mm)."""
        self.target_area_mm2 = target_area_mm2
        if nominal_flow > 0 and speed_mm_s > 0:
            nominal = target_area_mm2 * speed_mm_s / nominal_flow
            if self._t_obs is not None:  # measured: the same G against the new nominal
                self.log_gain += math.log(self.nominal_gain / nominal)
            self.nominal_gain = nominal

    @property
    def last_command(self) -> float | None:
        """The setpoint the last tick returned (None before the first)."""
        return self._u

    @property
    def gain(self) -> float:
        """The estimate at the last tick's time (carried forward by its rate)."""
        return self.gain_at(self._last_t)

    def gain_at(self, t: float | None) -> float:
        lg = self.log_gain
        if t is not None and self._t_obs is not None:
            lg += self.log_rate * min(max(t - self._t_obs, 0.0), 2.0)
        limit = math.log(self.params.max_gain_ratio)
        return self.nominal_gain * math.exp(min(max(lg, -limit), limit))

    # --- the tick ---------------------------------------------------------------------------

    def tick(self, t: float, speed_mm_s: float, accel_mm_s2: float = 0.0,
             laying: bool = True) -> float:
        """The setpoint for now. `laying`: the nozzle is on a bead (off: the safe value)."""
        p = self.params
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        self._advance_model(t, dt)  # the valve under the previous command, up to now
        if laying and speed_mm_s > 0:
            q_ff = self.feedforward(max(speed_mm_s + accel_mm_s2 * p.dead_time_s, 0.0))
        else:
            q_ff = 0.0 if laying else p.u_safe
        # model following: drive the lagged flow to q_ff with time constant lag / advance
        # (the setpoint overshoots while the valve catches up, bounded by u_max and the slew)
        wanted = self._q_model + p.advance * (q_ff - self._q_model)
        u = min(max(wanted, p.u_min), p.u_max)
        if self._u is not None and dt > 0:
            step = p.slew_per_s * dt
            u = min(max(u, self._u - step), self._u + step)
        self._u = u
        return u

    def feedforward(self, speed_mm_s: float) -> float:
        """The flow that lays the target section at this tool speed, by the gain learnt."""
        return self.area_scale * self.target_area_mm2 * speed_mm_s / self.gain

    def _advance_model(self, t: float, dt: float) -> None:
        """The model's flow: first-order lag on the command held since the last tick, then
        the transport delay (the history is what reaches the nozzle, when)."""
        p = self.params
        if dt > 0 and self._u is not None:
            a = 1.0 - math.exp(-dt / p.lag_s) if p.lag_s > 0 else 1.0
            self._q_model += a * (self._u - self._q_model)
        self._history.append((t + p.dead_time_s, self._q_model))
        while self._history and self._history[0][0] < t - p.history_s:
            self._history.popleft()

    def flow_at_nozzle(self, t: float) -> float | None:
        """What the model says came out of the nozzle at time t (None: before the history)."""
        h = self._history
        if not h or t < h[0][0]:
            return None
        lo, hi = 0, len(h) - 1
        if t >= h[hi][0]:
            return h[hi][1]
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if h[mid][0] <= t:
                lo = mid
            else:
                hi = mid
        (t0, q0), (t1, q1) = h[lo], h[hi]
        return q0 + (q1 - q0) * (t - t0) / (t1 - t0) if t1 > t0 else q1

    # --- feedback ---------------------------------------------------------------------------

    def on_slice(self, t_laid: float, speed_at_laying_mm_s: float, area_mm2: float,
                 t_now: float, slice_mm: float = 2.5) -> Correction | None:
        """A measured slice: `area_mm2` of material laid at time `t_laid` at that speed.

        A slice averages the material over its length; while the modelled flow changes by
        more than `max_flow_change` across it, the average is not the model's value at the
        mark, and the slice would teach a false error: it is skipped."""
        q = self.flow_at_nozzle(t_laid)
        if q is None or q <= 1e-9 or speed_at_laying_mm_s <= 1e-6 or area_mm2 <= 0:
            return None
        p = self.params
        half = 0.5 * slice_mm / speed_at_laying_mm_s
        ends = [self.flow_at_nozzle(t_laid - half), self.flow_at_nozzle(t_laid + half)]
        if any(e is None or abs(e - q) > p.max_flow_change * q for e in ends):
            return None
        observed = area_mm2 * speed_at_laying_mm_s / q  # the G that explains the slice
        predicted = math.log(self.gain_at(t_laid) / self.nominal_gain)
        error = math.log(observed / self.nominal_gain) - predicted
        dt = 0.0 if self._t_obs is None else t_laid - self._t_obs
        if dt < 0:  # an older mark than one already used (a bead's end, measured late)
            return None
        if abs(error) > p.outlier_log:
            # one slice that far off may be a bad measurement; a clog shows on the next too
            held, self._held = self._held, error
            if held is None or (held > 0) != (error > 0):
                return None
            error = math.copysign(p.outlier_log, error)  # confirmed: still one step at most
        self._held = None
        self.log_gain = predicted + p.alpha * error
        if dt > 0:
            rate = self.log_rate + p.beta * error / max(dt, 0.05)
            self.log_rate = min(max(rate, -p.max_rate_per_s), p.max_rate_per_s)
        self._t_obs = t_laid
        c = Correction(t_now, "slice", observed, self.gain_at(t_now),
                       f"log-gain error {error:+.3f}, rate {self.log_rate:+.3f}/s")
        self.corrections.append(c)
        return c

    def hold(self, u: float) -> float:
        """A setpoint the loop commands over the controller (a retract), within the bounds:
        the valve model follows what the valve really got."""
        self._u = min(max(u, self.params.u_min), self.params.u_max)
        return self._u

    def safe(self, t: float, cause: str) -> float:
        """The safe setpoint (a fault, a stale measurement, a stop), recorded with its cause."""
        self._u = self.params.u_safe
        self.corrections.append(Correction(t, cause, None, self.gain, "safe value"))
        return self.params.u_safe
