"""The job's planned speed, read ahead of the tool: the feedforward's look at the path to come.

The flow reaches the nozzle a dead time after it is commanded, through a valve that lags.
Where the tool's speed changes for longer than that (a ramp, a bead's end) the feedforward's
lead on the measured speed's trend (`v + a dead_time`) follows it. A corner is shorter: in
the speed-ramp job the tool slows from 40 to 31.6 mm/s for about 0.1 s at each 90 degree
corner of a 1 mm zone, and by the time the trend shows it, the dip is half over. The material
is then laid 12.6 % wide through the corner and 8 % narrow after it. Seeing the corner
coming needs the path, and the daemon has it when it is given the job the robot's program
runs (`control.plan_job`): this module plans it with the same motion model as the fake IRC5
(cellctl.link.motion) and, for the tool where it is now, says the speed planned `seconds`
ahead.

Where the tool is on its bead comes from its position: the nearest planned sample, searched
forward from the last (a bead that crosses itself does not jump). The robot may run the job
slower or faster than planned (a speed override): the ratio of the measured to the planned
speed on the bead's straight stretches scales the plan's time and speed. The plan's corners
are this motion model's, not the controller's own (ABB does not publish its path planner):
the lead is as right as the model (benchmarks/simulated_cell.py runs speed-ramp with a plan
whose acceleration is 20 % off too).

Pure arithmetic, no I/O; a query costs a window of a few hundred samples.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from cellctl.link.motion import Trajectory

REACH_MM = 5.0  # a tool further than this from the planned bead is off the plan: no answer
WINDOW_BACK, WINDOW_AHEAD = 25, 400  # samples searched around the last position
STRAIGHT = 0.95  # planned speed at least this share of the bead's: the override ratio is read
END_SHARE = 0.5  # planned below this share of the cruise speed: the end's stop, not a corner
CHANGE = 0.02  # a planned change ahead smaller than this share of the cruise speed: none
RATIO_RANGE = (0.1, 4.0)  # (4: the simulated cell run 4x faster than real time)
OFF_PLAN_QUERIES = 10  # this many answers in a row without the tool on its bead: off the plan


@dataclass(frozen=True)
class BeadPlan:
    """One bead's planned samples: time (s, from its first), xy position (mm), speed (mm/s)."""

    t: np.ndarray
    xy: np.ndarray
    v: np.ndarray

    @functools.cached_property  # (asked every control tick)
    def cruise_mm_s(self) -> float:
        return float(self.v.max()) if self.v.size else 0.0

    @functools.cached_property
    def cruise_index(self) -> int:
        """The first sample at STRAIGHT of the cruise speed: the start's ramp ends there."""
        return int(np.argmax(self.v >= STRAIGHT * self.cruise_mm_s)) if self.v.size else 0


@dataclass
class SpeedPlan:
    beads: dict[int, BeadPlan]
    _last: dict[int, int] = field(default_factory=dict)
    _ratio: dict[int, float] = field(default_factory=dict)
    _misses: dict[int, int] = field(default_factory=dict)  # queries in a row not on the bead

    def off_plan(self, bead_id: int) -> bool:
        """The tool on bead `bead_id` has not been on its planned path (or the plan has no such
        bead) for OFF_PLAN_QUERIES queries in a row: the robot runs another job than the one
        planned, or in another frame (the poses and the plan share the work object)."""
        return self._misses.get(bead_id, 0) >= OFF_PLAN_QUERIES

    @classmethod
    def from_trajectory(cls, traj: Trajectory) -> SpeedPlan:
        beads = {}
        for i, bead in enumerate(traj.beads):
            on = np.flatnonzero(traj.bead == i)
            if on.size >= 2:
                beads[bead.id] = BeadPlan(traj.t[on] - traj.t[on[0]], traj.position[on, :2].copy(),
                                          traj.speed[on].copy())
        return cls(beads)

    def ahead(self, bead_id: int | None, xy_mm: np.ndarray, speed_mm_s: float,
              seconds: float) -> float | None:
        """The speed planned `seconds` ahead of the tool at `xy_mm` on bead `bead_id`,
        scaled by the override the measured `speed_mm_s` shows; None where the plan cannot
        say (an unknown bead, a tool off its path)."""
        if bead_id is None:
            return None
        plan = self.beads.get(bead_id)
        i = None
        if plan is not None:
            xy = np.asarray(xy_mm, dtype=float)[:2]
            last = self._last.get(bead_id, 0)
            i = self._nearest(plan, xy, max(last - WINDOW_BACK, 0),
                              min(last + WINDOW_AHEAD, plan.t.size))
            if i is None:  # not near where it was: laid again from elsewhere (a reconnect)
                i = self._nearest(plan, xy, 0, plan.t.size)
        if plan is None or i is None:
            self._misses[bead_id] = self._misses.get(bead_id, 0) + 1
            return None
        self._misses[bead_id] = 0
        self._last[bead_id] = i
        ratio = self._ratio.get(bead_id, 1.0)
        if plan.v[i] >= STRAIGHT * plan.cruise_mm_s and speed_mm_s > 0:
            ratio = min(max(speed_mm_s / plan.v[i], RATIO_RANGE[0]), RATIO_RANGE[1])
            self._ratio[bead_id] = ratio
        if i < plan.cruise_index:  # the start's ramp: the start gate's (service/control_loop.py)
            return None
        ahead = float(np.interp(plan.t[i] + seconds * ratio, plan.t, plan.v))
        if abs(ahead - plan.v[i]) < CHANGE * plan.cruise_mm_s:
            return None  # no change coming: the measured speed says as much, and the loop's
            # trend term is what the straight runs were tuned on
        if ahead < END_SHARE * plan.cruise_mm_s:
            return None  # the bead's end coming: the loop's stop (docs/control.md) cuts it
        return ratio * ahead

    @staticmethod
    def _nearest(plan: BeadPlan, xy: np.ndarray, lo: int, hi: int) -> int | None:
        """The planned sample in lo..hi nearest xy, if within REACH_MM."""
        d2 = np.sum((plan.xy[lo:hi] - xy) ** 2, axis=1)
        if not d2.size:
            return None
        k = int(np.argmin(d2))
        return lo + k if d2[k] <= REACH_MM * REACH_MM else None
