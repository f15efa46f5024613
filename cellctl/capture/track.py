"""The path a bead was laid along, as the nozzle actually went, and its slice marks.

A bead does not move once deposited, so its slices live in world space: one at every
`spacing_mm` of arc length from the bead's start. The arc length is the nozzle's travel in the
pose stream since BEAD_START, not the planned path and not time x nominal speed (the thesis
assumed 25 mm/s and 10 Hz): accelerations, corner slow-downs and stops move the marks with the
tool, and a stop adds none.

A hole in the pose stream (a stall of the controller or the PC) across a corner cuts it: the
chord is shorter than the path, so the bead would come out short and its last marks never be
made, neither a slice nor a gap. Across a hole the arc length is the nozzle's speed either side
times the hole's time (the slower of the two: a robot slows into a stop and out of it), where
that is longer than the chord; the marks inside such a hole have no known place.

Poses are taken as path vertices only once the nozzle has moved `min_step_mm` from the last
vertex: position noise at standstill would otherwise add length (0.003 mm of noise on 250 Hz
samples at 5 mm/s is a 1 % error in arc length) and so marks. A mark's position and robot time
are interpolated on the vertex polyline; its direction is the chord over +-`tangent_mm` of path,
final once the nozzle is that far past it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

POSE_GAP_S = 0.02  # five ticks of a 250 Hz pose stream: a longer silence is a hole in it
SPEED_SPAN_S = 0.02  # the nozzle's speed before a hole: over this much of the path before it


@dataclass(frozen=True, eq=False)
class Mark:
    """One slice position on a bead, in world millimetres."""

    bead_id: int
    layer: int
    index: int  # 0, 1, 2, ... along the bead
    s_mm: float  # arc length from the bead's start
    position_mm: np.ndarray = field(repr=False)  # (3,) the nozzle path there
    direction: np.ndarray = field(repr=False)  # (3,) unit travel direction (horizontal)
    robot_t: float  # when the nozzle passed it
    speed_mm_s: float  # tool speed then (from the vertex spacing)
    turn_deg: float = 0.0  # how much the path turns within `corner_reach_mm` either side: a
    # slice at a corner cuts the bead's corner blob, not a cross-section (flagged, not hidden)
    in_pose_hole: bool = False  # on a stretch the pose stream missed where the path turned:
    # where the nozzle was there is unknown (a `pose_gap`, never measured at a guessed place)


@dataclass(frozen=True)
class _Hole:
    """A silence of the pose stream before vertex `vertex + 1`."""

    vertex: int  # the last vertex before it
    speed_before: float | None  # mm/s at the last pose before it
    from_mm: np.ndarray  # where the last pose before it was
    seconds: float  # from that pose to the first after it


@dataclass(frozen=True)
class BeadInfo:
    """What BEAD_START said about the bead."""

    bead_id: int
    layer: int
    target_width_mm: float
    target_height_mm: float
    nominal_flow: float = 0.0


class BeadTrack:
    """Arc length along one bead from the poses received since its BEAD_START."""

    def __init__(self, info: BeadInfo, start_robot_t: float, spacing_mm: float, *,
                 start_position_mm: np.ndarray | None = None,
                 min_step_mm: float = 0.05, tangent_mm: float = 1.0,
                 end_tolerance_mm: float = 0.25, corner_reach_mm: float | None = None) -> None:
        """`start_position_mm`: where BEAD_START says the tool stood (protocol 2). The path
        starts there, so pose ticks late across the start (a busy controller or PC) neither
        shorten the bead nor shift its marks; without it the path starts at the first pose."""
        if not spacing_mm > 0:
            raise ValueError(f"spacing_mm must be > 0, got {spacing_mm}")
        self.info = info
        self.start_robot_t = start_robot_t
        self.end_robot_t: float | None = None
        self.spacing_mm = spacing_mm
        self.min_step_mm = min_step_mm
        self.tangent_mm = tangent_mm
        self.end_tolerance_mm = end_tolerance_mm
        # a corner this close changes what the slice sees: half the bead and half the slice
        self.corner_reach_mm = (corner_reach_mm if corner_reach_mm is not None
                                else 0.5 * (info.target_width_mm + spacing_mm))
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._s: list[float] = []
        self._next_index = 0  # the next mark to emit
        self._tip: tuple[float, np.ndarray] | None = None  # latest pose, maybe not a vertex
        self._end_short_mm = 0.0  # how far the nozzle may have gone past the last pose
        self._hole: _Hole | None = None  # a hole not reckoned yet (the speed after unknown)
        self._holes: list[tuple[float, float]] = []  # (s0, s1): arc length of no known place
        if start_position_mm is not None:
            self._place(start_robot_t, start_position_mm)

    # --- feeding --------------------------------------------------------------------------

    def add_pose(self, robot_t: float, position_mm: np.ndarray) -> None:
        """A pose of the nozzle at robot time `robot_t` (in order; earlier ones are ignored)."""
        if robot_t < self.start_robot_t or (self.end_robot_t is not None
                                             and robot_t > self.end_robot_t):
            return
        if self._t and robot_t <= self._tip[0]:  # type: ignore[index]
            return
        p = np.asarray(position_mm, dtype=np.float64)
        before = self._tip
        self._tip = (robot_t, p)
        if not self._t:
            self._append(robot_t, p, 0.0)
            return
        step = float(np.linalg.norm(p - self._p[-1]))
        if step < self.min_step_mm:
            return
        if self._hole is not None:  # this step's speed is the one after the pending hole
            self._reckon_hole(step / (robot_t - self._t[-1]))
        if before is not None and robot_t - before[0] > POSE_GAP_S:
            self._hole = _Hole(len(self._t) - 1, self._speed_at(before[0]), before[1],
                               robot_t - before[0])
        self._append(robot_t, p, self._s[-1] + step)

    def _speed_at(self, t: float) -> float | None:
        """The nozzle's speed at the pose at `t` (the newest): over the last `SPEED_SPAN_S` of
        vertices; 0 when it has made no vertex for that long (it stood); None: too few."""
        if t - self._t[-1] > SPEED_SPAN_S:
            return 0.0
        j = min(bisect.bisect_left(self._t, self._t[-1] - SPEED_SPAN_S), len(self._t) - 2)
        if j < 0:
            return None
        return (self._s[-1] - self._s[j]) / (self._t[-1] - self._t[j])

    def _reckon_hole(self, speed_after: float | None) -> None:
        """Settle the pending hole: if the nozzle, at the slower of its speeds either side for
        the hole's time, went further than the chord across it, the path turned unseen there.
        The arc length from the hole on grows by the difference, up to the chord's 41 % (one
        turn of up to 90 degrees: also the bound when the robot stopped inside the hole, which
        two speeds cannot see), and the hole is a stretch of no known place. A difference
        within the speeds' noise (0.1 mm and 3 % of the chord) is a straight hole: its chord
        is the path."""
        hole, self._hole = self._hole, None
        if hole is None or hole.speed_before is None or speed_after is None:
            return
        i = hole.vertex
        chord = float(np.linalg.norm(self._p[i + 1] - hole.from_mm))
        travel = min(hole.speed_before, speed_after) * hole.seconds
        excess = min(travel, math.sqrt(2.0) * chord) - chord
        if excess <= 0.1 + 0.03 * chord:
            return
        for k in range(i + 1, len(self._s)):
            self._s[k] += excess
        self._holes.append((self._s[i], self._s[i + 1]))

    def _place(self, robot_t: float, position_mm: np.ndarray) -> None:
        """A vertex the robot reported with an event (where the tool stood): taken whatever
        its distance from the last, and newer poses only after it."""
        p = np.asarray(position_mm, dtype=np.float64)
        while self._t and self._t[-1] >= robot_t:  # poses stamped at or after the event (the
            self._t.pop(), self._p.pop(), self._s.pop()  # reader ran ahead): the event rules
        if self._hole is not None and self._hole.vertex >= len(self._t) - 1:
            self._hole = None  # the vertex after the hole was withdrawn: no hole left
        if self._t:  # nor one whose far side was
            self._holes = [h for h in self._holes if h[1] <= self._s[-1]]
        if self._t:
            step = float(np.linalg.norm(p - self._p[-1]))
            dt = robot_t - self._t[-1]
            if self._hole is not None:
                self._reckon_hole(step / dt if dt > 0 else None)
            self._append(robot_t, p, self._s[-1] + step)
        else:
            self._append(robot_t, p, 0.0)
        self._tip = (robot_t, p)

    def _append(self, t: float, p: np.ndarray, s: float) -> None:
        self._t.append(t)
        self._p.append(p)
        self._s.append(s)

    @property
    def last_pose_t(self) -> float:
        """Robot time of the newest pose taken (the start, before any)."""
        return self._tip[0] if self._tip is not None else self.start_robot_t

    def end(self, robot_t: float, position_mm: np.ndarray | None = None) -> None:
        """BEAD_END at `robot_t`: the last pose counts as a vertex, nothing after it; then, if
        the event says where the tool stood (protocol 2), that point, so a pose stall across
        the end loses no length (the path takes the chord from the last pose to it)."""
        self.end_robot_t = robot_t
        if position_mm is not None and self._t:
            # marks already made from poses past the end (the reader ran ahead of the
            # event) are not the bead's: the scheduler withdraws those past marks_total()
            self._place(robot_t, position_mm)
        elif self._tip is not None and self._t and self._tip[0] > self._t[-1]:
            t, p = self._tip
            step = float(np.linalg.norm(p - self._p[-1]))
            if self._hole is not None:
                self._reckon_hole(step / (t - self._t[-1]))
            self._append(t, p, self._s[-1] + step)
        if self._hole is not None:  # nothing came after the hole to say the speed there
            self._reckon_hole(None)

    def reckon_end(self, pose_gap_s: float = POSE_GAP_S) -> float:
        """Called once the ended bead's poses are all in (it closes): the mm the nozzle may
        have gone past its last pose before the end (0: none missing).

        A robot whose pose ticks stall across a bead's end (a busy controller or PC: 0.45 s
        was seen under a CPU hog) sends its next pose stamped past the end, which the path
        must not take; the path then stops short, and the marks beyond were never made,
        neither a slice nor a gap. At its last speed for the time between its last pose and
        the end, the nozzle went at most this far: the marks up to there are made (placed at
        the path's end), for the scheduler to count as unplaced (a `pose_gap`)."""
        end = self.end_robot_t
        if end is None or len(self._t) < 2 or end - self._t[-1] <= pose_gap_s:
            return 0.0
        dt = self._t[-1] - self._t[-2]
        speed = (self._s[-1] - self._s[-2]) / dt if dt > 0 else 0.0
        self._end_short_mm = max(speed * (end - self._t[-1]), 0.0)
        return self._end_short_mm

    # --- reading --------------------------------------------------------------------------

    @property
    def ended(self) -> bool:
        return self.end_robot_t is not None

    @property
    def length_mm(self) -> float:
        """Arc length laid so far (to the last vertex)."""
        return self._s[-1] if self._s else 0.0

    def s_at(self, robot_t: float) -> float | None:
        """The nozzle's arc length at robot time `robot_t`; None before the first pose. After the
        last vertex it is the last vertex's (a stop, a lift after the end)."""
        if not self._t or robot_t < self._t[0]:
            return None
        i = bisect.bisect_right(self._t, robot_t) - 1
        if i >= len(self._t) - 1:
            return self._s[-1]
        t0, t1 = self._t[i], self._t[i + 1]
        return self._s[i] + (robot_t - t0) / (t1 - t0) * (self._s[i + 1] - self._s[i])

    def vertices(self, min_spacing_mm: float = 0.0) -> np.ndarray:
        """The path so far (N, 3) mm, thinned to vertices at least `min_spacing_mm` apart in
        arc length (the last one kept)."""
        if not self._p:
            return np.empty((0, 3))
        s = np.asarray(self._s)
        if min_spacing_mm <= 0:
            keep = np.arange(len(s))
        else:
            keep = np.unique(np.searchsorted(s, np.arange(0.0, s[-1], min_spacing_mm)))
            keep = np.append(keep[keep < len(s) - 1], len(s) - 1)
        return np.asarray(self._p)[keep]

    def point_at(self, s_mm: float) -> tuple[np.ndarray, float, int]:
        """Position, robot time and segment index at arc length `s_mm` (within the path)."""
        s = self._s
        i = min(max(bisect.bisect_right(s, s_mm) - 1, 0), len(s) - 2)
        ds = s[i + 1] - s[i]  # 0 where an event placed a vertex on the last pose (the tool
        u = (s_mm - s[i]) / ds if ds > 0 else 1.0  # stood there): take the later vertex
        p = self._p[i] + u * (self._p[i + 1] - self._p[i])
        return p, self._t[i] + u * (self._t[i + 1] - self._t[i]), i

    def _direction(self, s_mm: float) -> np.ndarray:
        a = self.point_at(max(s_mm - self.tangent_mm, 0.0))[0]
        b = self.point_at(min(s_mm + self.tangent_mm, self.length_mm))[0]
        d = b - a
        d[2] = 0.0
        n = float(np.hypot(d[0], d[1]))
        return d / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])

    def _turn(self, s_mm: float) -> float:
        """Degrees between the chords from s - reach to s and from s to s + reach."""
        reach, end = self.corner_reach_mm, self.length_mm
        a = self.point_at(max(s_mm - reach, 0.0))[0]
        m = self.point_at(min(s_mm, end))[0]
        b = self.point_at(min(s_mm + reach, end))[0]
        d0, d1 = (m - a)[:2], (b - m)[:2]
        n0, n1 = float(np.hypot(*d0)), float(np.hypot(*d1))
        if n0 < 0.25 * reach or n1 < 0.25 * reach:  # at an end: one side only
            return 0.0
        cos = float(np.clip(d0 @ d1 / (n0 * n1), -1.0, 1.0))
        return math.degrees(math.acos(cos))

    def new_marks(self) -> list[Mark]:
        """Marks whose direction is now final (the nozzle `tangent_mm` past them, or the bead
        ended); each mark is returned once."""
        out: list[Mark] = []
        if len(self._s) < 2:
            return out
        # An ended bead's last mark may lie a hair past the sampled length: samples cut the
        # corners of the path (at most 0.04 mm a corner at 250 Hz and 30 mm/s), so the bead's
        # true length can be a multiple of the spacing while the sampled one falls short.
        final_to = (self._ended_length_mm if self.ended
                    else self.length_mm - max(self.tangent_mm, self.corner_reach_mm))
        if self._hole is not None:  # the arc length past a hole not yet reckoned may grow
            final_to = min(final_to, self._s[self._hole.vertex])
        while True:
            s_mark = self._next_index * self.spacing_mm
            if s_mark > final_to + 1e-9:
                return out
            p, t, i = self.point_at(min(s_mark, self.length_mm))
            dt = self._t[i + 1] - self._t[i]
            speed = (self._s[i + 1] - self._s[i]) / dt if dt > 0 else 0.0
            out.append(Mark(self.info.bead_id, self.info.layer, self._next_index, s_mark, p,
                            self._direction(s_mark), t, speed, self._turn(s_mark),
                            self.in_pose_hole(s_mark)))
            self._next_index += 1

    def in_pose_hole(self, s_mm: float) -> bool:
        """Whether arc length `s_mm` lies where a pose hole hid a turn of the path."""
        return any(s0 < s_mm < s1 for s0, s1 in self._holes)

    def marks_total(self) -> int:
        """How many marks the bead has, once ended (0, spacing, ... up to its length)."""
        if not self._s:
            return 0
        return int(math.floor(self._ended_length_mm / self.spacing_mm)) + 1

    @property
    def _ended_length_mm(self) -> float:
        """How far an ended bead's marks go: its sampled length, the sampling's short-fall
        (`end_tolerance_mm`) and a pose stall's (`reckon_end`)."""
        return self.length_mm + self.end_tolerance_mm + self._end_short_mm
