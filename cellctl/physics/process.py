"""The deposition process: how the setpoint becomes a bead, with the disturbances a real cell
has.

Volume conservation: the cross-section laid at the nozzle is A = G(t) * q(t) / v. Here q is
the actuator's flow response to the setpoint (first-order lag `lag_s`, then `dead_time_s` of
transport down the hose and nozzle), v is the tool speed, and G is the process gain. The
gain's disturbances are:
- drift: pressure or temperature drift, a linear fall over the job;
- clog: a partial blockage for a while;
- viscosity: a step, when a new batch is loaded.

The section keeps its shape and its aspect (width over height, the job's target), so
w = sqrt(A * aspect / f), with f the shape's area factor (2/3 for a parabola). The nozzle's
stand-off caps the height (the thesis measured beads lower than the nozzle setting): above
the cap, the extra area goes into width.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.link.jobs import Bead
from cellctl.link.motion import Trajectory
from cellctl.physics.beads import unit_section

AREA_FACTOR = {"parabolic": 2.0 / 3.0, "cosine": 2.0 / math.pi, "elliptical": math.pi / 4.0}

GainDisturbance = Callable[[float], float]  # time since the job started -> gain multiplier


def drift(fall: float, start_s: float, duration_s: float) -> GainDisturbance:
    """The gain falls linearly by `fall` (0.3: 30 %) from start_s over duration_s, then holds."""
    return lambda t: 1.0 - fall * min(max((t - start_s) / duration_s, 0.0), 1.0)


def clog(drop: float, start_s: float, duration_s: float) -> GainDisturbance:
    """The gain drops by `drop` (0.5: half the flow) from start_s for duration_s."""
    return lambda t: 1.0 - drop if start_s <= t < start_s + duration_s else 1.0


def step(change: float, at_s: float) -> GainDisturbance:
    """A viscosity step: the gain changes by `change` (+0.2: 20 % more flow) at at_s."""
    return lambda t: 1.0 + change if t >= at_s else 1.0


@dataclass
class BeadRecord:
    """What was laid along one bead, in arc length (the truth the benchmark compares with)."""

    s: list[float] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    area: list[float] = field(default_factory=list)
    width: list[float] = field(default_factory=list)
    height: list[float] = field(default_factory=list)
    setpoint: list[float] = field(default_factory=list)
    # the pieces the fake camera's scene painted, (n, 4): s0, s1, width, height; None when no
    # scene painted it (the in-process loop). Width and height above are the process's section
    painted: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in
                ("s", "t", "area", "width", "height", "setpoint")}

    def width_at(self, s: np.ndarray) -> np.ndarray:
        return self._at(s, self.width)

    def footprint_at(self, s: np.ndarray, shape: str = "parabolic"
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Width and crest height of what is really there at arc length s: the union of the
        painted pieces, each a capsule with rounded caps, so a start blob's cap reaches over
        the first mm of the bead (`footprint`). Without painted pieces, the section."""
        if self.painted is None or not len(self.painted):
            return self.width_at(s), self.height_at(s)
        return footprint(self.painted, s, shape)

    def height_at(self, s: np.ndarray) -> np.ndarray:
        return self._at(s, self.height)

    def time_at(self, s: np.ndarray) -> np.ndarray:
        """When the nozzle laid arc length s (the process's clock)."""
        return self._at(s, self.t)

    def _at(self, s: np.ndarray, values: list[float]) -> np.ndarray:
        """Interpolated along s. The fake camera's thread reads while the simulation appends,
        so take the lists to a length both have (appends come s first)."""
        n = min(len(self.s), len(values))
        if not n:
            return np.zeros_like(np.asarray(s, dtype=float))
        return np.interp(s, self.s[:n], values[:n])


def footprint(pieces: np.ndarray, s: np.ndarray, shape: str = "parabolic"
              ) -> tuple[np.ndarray, np.ndarray]:
    """Width and crest height at arc lengths s of the union of capsule pieces (s0, s1, width,
    height): a piece covers its own s0..s1 at its width, and beyond either end its rounded cap
    (a disc of half its width) the chord there. Along the bead's arc length, so exact on a
    straight bead; at a corner a cap reaches a little less far than this says."""
    s = np.atleast_1d(np.asarray(s, dtype=float))
    s0, s1, w, h = (pieces[:, i][None, :] for i in range(4))
    r = 0.5 * w
    d = np.maximum(np.maximum(s0 - s[:, None], s[:, None] - s1), 0.0)  # to the piece
    half = np.sqrt(np.maximum(r * r - d * d, 0.0))
    crest = h * unit_section(shape, d / np.where(r > 0, r, 1.0))
    return 2.0 * half.max(axis=1), crest.max(axis=1)


@dataclass
class ProcessSim:
    """Advance with `step(t, dt, u, v, bead, s)`; the beads' records are the truth."""

    gain: float  # G, mm^3/s per unit of setpoint, before disturbances
    lag_s: float
    dead_time_s: float
    aspect: float  # width / height of the bead's section
    shape: str = "parabolic"
    max_height_mm: float = math.inf  # the nozzle's stand-off cap
    max_area_mm2: float = math.inf  # what a stopping nozzle can pile up at one place
    disturbances: tuple[GainDisturbance, ...] = ()
    beads: dict[int, BeadRecord] = field(default_factory=dict)
    _q_valve: float = 0.0
    _q_nozzle: float = 0.0
    _delay: deque[tuple[float, float]] = field(default_factory=deque)  # (t out at nozzle, q)

    def gain_at(self, t: float) -> float:
        g = self.gain
        for d in self.disturbances:
            g *= d(t)
        return g

    def step(self, t: float, dt: float, u: float, speed: float, bead: int | None,
             s_mm: float, program_t: float | None = None) -> float:
        """One time step: the valve follows u, the flow reaches the nozzle a dead time later;
        returns the area laid now (0 off a bead or at rest). `program_t`: where the job is, for
        its disturbances and the record (t, if not given)."""
        at = t if program_t is None else program_t
        a = 1.0 - math.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
        self._q_valve += a * (max(u, 0.0) - self._q_valve)
        self._delay.append((t + self.dead_time_s, self._q_valve))
        while self._delay and self._delay[0][0] <= t:
            self._q_nozzle = self._delay.popleft()[1]
        q = self._q_nozzle
        if bead is None or speed <= 1e-3:
            return 0.0
        # q / v grows without bound as the tool stops: a real nozzle piles a blob of limited
        # size, and the rest runs off under it (the cap is that blob's section)
        area = min(self.gain_at(at) * q / speed, self.max_area_mm2)
        w, h = self.section(area)
        rec = self.beads.setdefault(bead, BeadRecord())
        if not rec.s or s_mm > rec.s[-1]:
            rec.s.append(s_mm)
            rec.t.append(at)
            rec.area.append(area)
            rec.width.append(w)
            rec.height.append(h)
            rec.setpoint.append(u)
        return area

    def step_along(self, traj: Trajectory, t: float, dt: float, u: float,
                   clock_t: float | None = None) -> float:
        """`step` with the tool where the trajectory has it at program time t. `clock_t`: the
        time the valve and the hose run on, when it runs ahead of the program (the robot
        stood waiting for BEAD_GO); disturbances and the record stay on the program's."""
        b, s_mm = traj.bead_at(t)
        speed = float(traj.speed[traj.sample_index(t)])
        return self.step(clock_t if clock_t is not None else t, dt, u, speed,
                         None if b is None else traj.beads[b].id, s_mm, program_t=t)

    def bead_size(self, bead: Bead) -> tuple[Callable, Callable]:
        """Width and height along a bead as laid so far (for TrajectoryScene's bead_size):
        what the scene paints is what this process laid."""
        def at(values: str) -> Callable:
            def profile(s: np.ndarray) -> np.ndarray:
                rec = self.beads.get(bead.id)
                return getattr(rec, values)(s) if rec else np.zeros_like(s)
            return profile
        return at("width_at"), at("height_at")

    def section(self, area: float) -> tuple[float, float]:
        """Width and height of a section of `area` (the shape's aspect, the height capped)."""
        f = AREA_FACTOR.get(self.shape, 2.0 / 3.0)
        if area <= 0:
            return 0.0, 0.0
        w = math.sqrt(area * self.aspect / f)
        h = w / self.aspect
        if h > self.max_height_mm:
            h = self.max_height_mm
            w = area / (f * h)
        return w, h
