"""Robot clock to PC clock: an online offset and skew estimate with an honest uncertainty.

The robot stamps each pose with its own clock (RAPID `ClkRead`, seconds since the program
started the clock); the PC stamps its arrival (`time.monotonic`). For every sample

    d = pc_arrival - robot_t = offset(robot_t) + latency,     latency >= 0,

with offset(r) = offset0 + skew * r (two crystals differ by tens of ppm) and a latency that is
one-sided: the network and the scheduling on both ends only ever delay a sample. A mean of d is
biased by the mean latency; its lower envelope is not: the samples that happened to travel
fastest lie on the offset line. (Plus the wire's minimum transit time, which one-way timing
cannot tell from the offset: give it as `latency_floor_s` when it is known.)

Method, the minimum-delay filter of NTP/PTP-like schemes with a skew fit:

1. Envelope. Robot time is cut into bins of `bin_s` (0.25 s); each bin keeps only its sample with
   the smallest d. O(1) per sample, and a latency spike can only lose a bin, never lower one.
2. Fit. A least-squares line through the envelope points of a sliding window (`window_s`),
   dropping points far *above* the line (a bin hit whole by a stall), never below. Least squares
   over ~80 envelope points rather than the convex-hull lower bound (Moon, Skelly & Towsley,
   "Estimation and removal of clock skew from network delay measurements", 1999): each point is
   already the minimum of ~60 samples, so its scatter is tiny, and averaging 80 of them is steadier
   than resting on the two hull vertices that bracket the window's centre, which matters because
   the line is used at the window's newest end. The skew is fitted once the window spans
   `skew_min_span_s`; before that the offset alone, with the last skew known (0 at start).
3. Uncertainty (1 sigma, at a robot time): the fit's prediction standard error, plus the envelope's
   own bias. The minimum of n one-sided latencies sits above the floor by about its own scatter
   (exactly for exponential latency, nearly for uniform), so the residual scatter of the envelope
   points stands for that bias; while the skew is not fitted, a skew prior adds its extrapolation.

Jumps (robot restart, `ClkReset`, `ClkStop`): a sample whose d is off the line by more than
`jump_threshold_s` is held back, not used. When such samples keep coming for `jump_confirm_s` of
robot time, agree with each other (their envelope is flat) and their robot time increases, the
clock has jumped: the window restarts from them, `jumps` counts it, `last_jump` says where, and
`update` returns `ClockEvent.JUMP` so the owner can drop poses of the old time base. A stall that
delivers a burst is not a jump: its samples' d falls as fast as robot time rises.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np


class ClockNotReady(RuntimeError):
    """No sample yet (or none since a reset): robot and PC time cannot be related."""


class ClockEvent(Enum):
    USED = "used"  # the sample went into the estimate
    REJECTED = "rejected"  # robot time did not advance, or off the line (held as a possible jump)
    JUMP = "jump"  # this sample confirmed a jump: the estimate restarted in the new time base


@dataclass(frozen=True, slots=True)
class ClockJump:
    pc_t: float  # arrival of the first sample in the new time base
    robot_t_before: float  # last robot time used in the old time base
    robot_t_after: float  # first robot time of the new time base
    offset_change_s: float  # new offset minus old, at the jump


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """A snapshot of the estimate at the newest robot time seen."""

    offset_s: float  # pc = robot + offset, at the newest sample
    skew_ppm: float  # how much faster the PC clock runs than the robot's
    uncertainty_s: float  # 1 sigma of offset_s
    samples: int  # samples in the window
    envelope_points: int  # bins the fit used
    converged: bool
    jumps: int
    rejected: int


@dataclass(slots=True)
class _Bin:
    index: int
    r: float  # robot time of the bin's lowest sample
    d: float  # its pc - robot
    n: int = 1


class ClockEstimator:
    """Feed `update(robot_t, pc_t)` with every pose; ask `to_pc`, `to_robot`, `estimate()`."""

    def __init__(
        self,
        *,
        window_s: float = 20.0,
        bin_s: float = 0.25,
        skew_min_span_s: float = 2.0,
        skew_prior_ppm: float = 100.0,
        max_skew_ppm: float = 1000.0,
        jump_threshold_s: float = 0.1,
        jump_confirm_s: float = 0.25,
        jump_consistency_s: float = 0.02,
        min_bins: int = 4,
        converged_uncertainty_s: float = 0.5e-3,
        latency_floor_s: float = 0.0,
    ) -> None:
        if not (0 < bin_s < window_s and jump_consistency_s < jump_threshold_s and min_bins >= 1):
            raise ValueError("need 0 < bin_s < window_s, jump_consistency_s < jump_threshold_s "
                             "and min_bins >= 1")
        self.window_s = window_s
        self.bin_s = bin_s
        self.skew_min_span_s = skew_min_span_s
        self.skew_prior = skew_prior_ppm * 1e-6
        self.max_skew = max_skew_ppm * 1e-6
        self.jump_threshold_s = jump_threshold_s
        self.jump_confirm_s = jump_confirm_s
        self.jump_consistency_s = jump_consistency_s
        self.min_bins = min_bins
        self.converged_uncertainty_s = converged_uncertainty_s
        self.latency_floor_s = latency_floor_s
        self.jumps = 0
        self.rejected = 0
        self.last_jump: ClockJump | None = None
        self._skew = 0.0  # kept across restarts: the crystals are the same
        self._pending: list[tuple[float, float]] = []
        self._reset_window()

    # --- feeding --------------------------------------------------------------------------

    def update(self, robot_t: float, pc_t: float) -> ClockEvent:
        """One pose's robot stamp and PC arrival time."""
        robot_t, pc_t = float(robot_t), float(pc_t)
        if not (math.isfinite(robot_t) and math.isfinite(pc_t)):
            self.rejected += 1
            return ClockEvent.REJECTED
        d = pc_t - robot_t
        if self._open is not None:
            e = d - self._line(robot_t)
            if e > self.jump_threshold_s or (e < -self.jump_threshold_s and self.converged):
                return self._hold(robot_t, pc_t)
            if e < -self.jump_threshold_s:
                # Not converged and far below: the first samples were all late. Start afresh.
                self._reset_window()
            elif robot_t <= self._last_r:
                self.rejected += 1
                return ClockEvent.REJECTED
        self._pending.clear()
        self._add(robot_t, d)
        return ClockEvent.USED

    def reset(self) -> None:
        """Forget everything but the skew (e.g. on reconnect to a different controller)."""
        self._pending.clear()
        self._reset_window()

    # --- mapping --------------------------------------------------------------------------

    def to_pc(self, robot_t: float) -> float:
        """The PC time of the instant the robot stamped `robot_t`."""
        self._require()
        return robot_t + self._line(robot_t) - self.latency_floor_s

    def to_robot(self, pc_t: float) -> float:
        """The robot time at PC time `pc_t` (the inverse of `to_pc`)."""
        self._require()
        b = self._b
        return (pc_t - self._a + b * self._rm + self.latency_floor_s) / (1.0 + b)

    def uncertainty_at(self, robot_t: float) -> float:
        """1-sigma uncertainty (s) of `to_pc(robot_t)`; grows away from the window."""
        self._require()
        if self._s is None:
            return self._open_spread()
        dr = robot_t - self._rm
        var = self._s**2 * (1.0 + 1.0 / self._n_fit) + self._var_b * dr * dr
        return math.sqrt(var)

    # --- state ----------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        return self._open is not None

    @property
    def offset_s(self) -> float:
        return self.to_pc(self._last_r) - self._last_r

    @property
    def skew_ppm(self) -> float:
        return self._b * 1e6

    @property
    def uncertainty_s(self) -> float:
        return self.uncertainty_at(self._last_r)

    @property
    def samples(self) -> int:
        return sum(b.n for b in self._bins) + (self._open.n if self._open is not None else 0)

    @property
    def converged(self) -> bool:
        return (self._s is not None and len(self._bins) >= self.min_bins
                and self.uncertainty_s <= self.converged_uncertainty_s)

    def estimate(self) -> ClockEstimate:
        self._require()
        return ClockEstimate(self.offset_s, self.skew_ppm, self.uncertainty_s, self.samples,
                             self._n_fit, self.converged, self.jumps, self.rejected)

    # --- internals ------------------------------------------------------------------------

    def _require(self) -> None:
        if self._open is None:
            raise ClockNotReady("no robot time stamps yet: the clock offset is unknown")

    def _reset_window(self) -> None:
        self._bins: deque[_Bin] = deque()
        self._open: _Bin | None = None
        self._open_sum = 0.0  # sum of d in the open bin, for the spread before the first fit
        self._origin = 0.0
        self._last_r = -math.inf
        self._a = 0.0  # line: d = a + b * (r - rm)
        self._b = self._skew
        self._rm = 0.0
        self._s: float | None = None  # residual scatter of the envelope; None before a fit
        self._var_b = 0.0
        self._n_fit = 0

    def _line(self, robot_t: float) -> float:
        return self._a + self._b * (robot_t - self._rm)

    def _open_spread(self) -> float:
        o = self._open
        assert o is not None
        # mean - min of d is about the latency scale: a generous 1 sigma for the minimum so far
        return max(self._open_sum / o.n - o.d, 1e-3)

    def _hold(self, robot_t: float, pc_t: float) -> ClockEvent:
        """An off-line sample: a latency spike, a stale sample, or the first of a jump."""
        self.rejected += 1
        if self._pending and robot_t <= self._pending[-1][0]:
            self._pending.clear()
        self._pending.append((robot_t, pc_t))
        r0 = self._pending[0][0]
        if robot_t - r0 < self.jump_confirm_s:
            return ClockEvent.REJECTED
        r = np.array([p[0] for p in self._pending])
        d = np.array([p[1] for p in self._pending]) - r - self._b * (r - r0)
        half = r < r0 + 0.5 * (robot_t - r0)
        if abs(d[half].min() - d[~half].min()) > self.jump_consistency_s:
            del self._pending[: int(half.sum())]  # not (yet) a steady new time base: slide on
            return ClockEvent.REJECTED
        return self._jump(pc_t)

    def _jump(self, pc_t: float) -> ClockEvent:
        pending = self._pending
        self._pending = []
        old_r = self._last_r
        old_offset = self._line(old_r) if math.isfinite(old_r) else self._a
        self._reset_window()
        for r, pc in pending:
            self._add(r, pc - r)
        self.rejected -= len(pending)
        self.jumps += 1
        self.last_jump = ClockJump(pending[0][1], old_r, pending[0][0],
                                   self._line(pending[0][0]) - old_offset)
        return ClockEvent.JUMP

    def _add(self, r: float, d: float) -> None:
        if r - self._last_r > self.window_s - self.bin_s:  # silent for a window: keep only the skew
            self._reset_window()
        self._last_r = r
        if self._open is None:
            self._origin = r
            self._open = _Bin(0, r, d)
            self._open_sum = d
            self._a, self._rm = d, r
            return
        index = int((r - self._origin) // self.bin_s)
        o = self._open
        if index == o.index:
            o.n += 1
            self._open_sum += d
            if d < o.d:
                o.r, o.d = r, d
                if not self._bins:  # before the first fit, the running minimum is the estimate
                    self._a, self._rm = d, r
            return
        self._bins.append(o)
        while self._bins and self._bins[0].r < r - self.window_s:
            self._bins.popleft()
        self._open = _Bin(index, r, d)
        self._open_sum = d
        self._fit()

    def _fit(self, reject_sigma: float = 5.0) -> None:
        r = np.fromiter((b.r for b in self._bins), float, len(self._bins))
        d = np.fromiter((b.d for b in self._bins), float, len(self._bins))
        span_ok = r[-1] - r[0] >= self.skew_min_span_s
        keep = np.ones(len(r), bool)
        for _ in range(4):  # one-sided rejection: only points far above the line go
            a, b, rm, sxx, fit_skew = self._line_fit(r, d, keep, span_ok)
            resid = d - a - b * (r - rm)
            med = float(np.median(resid[keep]))
            sigma = 1.4826 * float(np.median(np.abs(resid[keep] - med)))
            new_keep = resid - med <= max(reject_sigma * sigma, 1e-6)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        else:
            a, b, rm, sxx, fit_skew = self._line_fit(r, d, keep, span_ok)
            resid = d - a - b * (r - rm)
        n = int(keep.sum())
        dof = n - (2 if fit_skew else 1)
        s = math.sqrt(float(np.sum(resid[keep] ** 2)) / dof) if dof > 0 else self._open_spread()
        self._a, self._b, self._rm, self._n_fit = a, b, rm, n
        self._s = max(s, 1e-6)
        if fit_skew:
            self._skew = b
            self._var_b = self._s**2 / sxx
        else:
            self._var_b = self.skew_prior**2

    def _line_fit(self, r: np.ndarray, d: np.ndarray, keep: np.ndarray,
                  span_ok: bool) -> tuple[float, float, float, float, bool]:
        """Least squares d = a + b (r - rm) over the kept points; the offset alone if the span is short."""
        fit_skew = span_ok and int(keep.sum()) >= 3
        rk, dk = r[keep], d[keep]
        rm = float(rk.mean())
        x = rk - rm
        sxx = float(np.sum(x * x))
        b = float(np.sum(x * dk) / sxx) if fit_skew else self._skew
        b = min(max(b, -self.max_skew), self.max_skew)
        return float(np.mean(dk - b * x)), b, rm, sxx, fit_skew
