"""Tool trajectories for a job: what the fake robot streams and the simulator replays.

The tool follows each bead's polyline exactly, stopping at bead ends, and moves between beads by
travel moves (lift, across, lower). Speed along a move is a chain of trapezoids: +-a ramps and
cruise at the commanded speed, slowed at corners to a corner speed.

Corner speed: the rule of ABB zones. At a fly-by point with zone z the robot leaves the path at
distance z before the point and rejoins it z after (a parabolic corner path, RAPID reference,
`zonedata`), and "the zone size cannot be larger than half the distance to the closest position
... the robot automatically reduces it". We take the circle tangent at those same two points:
for a turn of angle phi its radius is r = z / tan(phi / 2), with z = min(zone, L_in/2, L_out/2),
and the tool may take it at v = sqrt(a * r) (lateral acceleration a). Chosen over plain junction
deviation (Grbl/Marlin) for two reasons: its parameter is the robot's own (RAPID zN), and the
half-segment cap makes a curve given as many short segments come out right: with z = L/2 on
segments of length L turning by phi = L / rho each, r = (L/2) / tan(L / (2 rho)) -> rho, so the
speed is sqrt(a * rho) whatever the segmentation, the bound Klipper's junction code adds to
junction deviation ("the approximated circle must contact the moves no further than mid-move").
A turn of 0 is not limited; zone 0 is RAPID's `fine`: a stop at every corner.

Lookahead (as Klipper's): the corner limits of a whole polyline, then a backward pass (every
vertex slow enough to brake for the next: v_i^2 <= v_{i+1}^2 + 2 a L_i) and a forward pass (fast
enough only as far as it can accelerate), so many tiny segments never stall the tool.
The path is blended as the robot blends it: each fly-by corner is replaced by that same circle
(an arc from z before the corner to z after it, in steps of at most 2 degrees), so the tool never
turns on the spot at speed, a thing no robot does, and the samples of the path, like a real
robot's, have no kinks to cut (a 250 Hz sample straddling a sharp corner at 30 mm/s loses
0.04 mm of arc length, which a scheduler that walks the samples would carry into every mark
after it). The corner rule on the arc's own vertices gives back the same sqrt(a * r).
Orientation is constant, tool down: q = (0, 0, 1, 0) (w, x, y, z), 180 degrees about y, the
usual RAPID tool-down `orient`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cellctl.link.jobs import Bead, Job
from cellctl.link.protocol import BeadEnd, BeadStart, JobEnd, JobStart, LayerStart, Message

TOOL_DOWN = np.array([0.0, 0.0, 1.0, 0.0])


@dataclass(frozen=True, eq=False)
class Move:
    """One stop-to-stop motion along a polyline."""

    points: np.ndarray  # (N, 3) mm
    speed_mm_s: float
    zone_mm: float
    bead: int = -1  # index into the job's beads; -1 for travel


def corner_speed(u_in: np.ndarray, u_out: np.ndarray, zone_mm: float, l_in: float, l_out: float,
                 accel: float) -> float:
    """The speed a corner allows (ABB zone rule, see the module docstring); inf when straight."""
    phi = math.acos(min(1.0, max(-1.0, float(np.dot(u_in, u_out)))))
    if phi < 1e-9:
        return math.inf
    z = min(zone_mm, 0.5 * l_in, 0.5 * l_out)
    if z <= 0.0 or phi > math.pi - 1e-9:
        return 0.0
    return math.sqrt(accel * z / math.tan(0.5 * phi))


@dataclass(frozen=True, eq=False)
class MoveProfile:
    """Speed along one move: per segment, ramp from v0 to the peak, cruise, ramp to v1."""

    move: Move
    accel: float
    lengths: np.ndarray  # (N-1,) segment lengths, mm
    corner_limit: np.ndarray  # (N,) the corner rule alone; 0 at both ends
    vertex_speed: np.ndarray  # (N,) after lookahead
    peak: np.ndarray  # (N-1,)
    t_acc: np.ndarray
    t_cruise: np.ndarray
    t_dec: np.ndarray
    seg_t0: np.ndarray  # (N-1,) start time of each segment in the move

    @property
    def duration_s(self) -> float:
        return float(self.seg_t0[-1] + self.t_acc[-1] + self.t_cruise[-1] + self.t_dec[-1])

    @property
    def length_mm(self) -> float:
        return float(self.lengths.sum())

    def sample(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 3) and speeds (M,) at times `tau` since the move's start."""
        tau = np.asarray(tau, dtype=float)
        k = np.clip(np.searchsorted(self.seg_t0, tau, side="right") - 1, 0, len(self.lengths) - 1)
        ta, tc, td, vp = self.t_acc[k], self.t_cruise[k], self.t_dec[k], self.peak[k]
        v0 = self.vertex_speed[k]
        a = self.accel
        t = np.clip(tau - self.seg_t0[k], 0.0, ta + tc + td)
        da = v0 * ta + 0.5 * a * ta**2
        td_ = np.clip(t - ta - tc, 0.0, None)
        s = np.where(t < ta, v0 * t + 0.5 * a * t**2,
                     np.where(t < ta + tc, da + vp * (t - ta), da + vp * tc + vp * td_ - 0.5 * a * td_**2))
        v = np.where(t < ta, v0 + a * t, np.where(t < ta + tc, vp, vp - a * td_))
        s = np.clip(s, 0.0, self.lengths[k])
        pts = self.move.points
        direction = (pts[k + 1] - pts[k]) / self.lengths[k, None]
        return pts[k] + direction * s[:, None], np.maximum(v, 0.0)


def plan_move(move: Move, accel: float) -> MoveProfile:
    """Corner limits, lookahead, and the trapezoids between the vertex speeds."""
    pts = np.asarray(move.points, dtype=float)
    seg = np.diff(pts, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    if len(pts) < 2 or np.any(lengths <= 0.0):
        raise ValueError("a move needs at least 2 points, consecutive points distinct")
    unit = seg / lengths[:, None]
    n = len(pts)
    limit = np.zeros(n)
    for i in range(1, n - 1):
        limit[i] = corner_speed(unit[i - 1], unit[i], move.zone_mm, lengths[i - 1], lengths[i], accel)
    v = np.minimum(limit, move.speed_mm_s)
    for i in range(n - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * accel * lengths[i]))
    for i in range(n - 1):
        v[i + 1] = min(v[i + 1], math.sqrt(v[i] ** 2 + 2.0 * accel * lengths[i]))
    v0, v1 = v[:-1], v[1:]
    peak = np.minimum(move.speed_mm_s, np.sqrt(accel * lengths + 0.5 * (v0**2 + v1**2)))
    peak = np.maximum(peak, np.maximum(v0, v1))
    t_acc = (peak - v0) / accel
    t_dec = (peak - v1) / accel
    cruise = np.clip(lengths - (2 * peak**2 - v0**2 - v1**2) / (2 * accel), 0.0, None)
    t_cruise = cruise / peak
    seg_t0 = np.concatenate([[0.0], np.cumsum(t_acc + t_cruise + t_dec)[:-1]])
    return MoveProfile(move, accel, lengths, limit, v, peak, t_acc, t_cruise, t_dec, seg_t0)


EventKind = Literal["job_start", "layer_start", "bead_start", "bead_end", "job_end"]


@dataclass(frozen=True)
class MotionEvent:
    """What the robot reports as it goes (JOB_START, LAYER_START, BEAD_START, BEAD_END, JOB_END)."""

    t: float  # robot time, s
    kind: EventKind
    layer: int | None = None  # index into the job's layers
    bead: Bead | None = None  # for bead_start / bead_end


@dataclass(frozen=True, eq=False)
class Trajectory:
    """The tool sampled at `rate_hz` (plus the final instant, so it ends at rest on the end point)."""

    t: np.ndarray  # (M,) robot time, s
    position: np.ndarray  # (M, 3) mm
    orientation: np.ndarray  # (M, 4) (w, x, y, z), constant tool down
    speed: np.ndarray  # (M,) mm/s along the path
    bead: np.ndarray  # (M,) index into `beads`, -1 while travelling
    beads: tuple[Bead, ...]
    events: tuple[MotionEvent, ...]
    profiles: tuple[MoveProfile, ...]
    rate_hz: float

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def path_length_mm(self) -> float:
        """Planned length of every move, travel included."""
        return float(sum(p.length_mm for p in self.profiles))

    def event_message(self, ev: MotionEvent, t_s: int, t_us: int, number: int,
                      job_name: str = "fake-job", time_scale: float = 1.0) -> Message:
        """The link message the print program sends for `ev`, stamped (t_s, t_us): a bead's
        start and end carry where the tool stands then, as CRobT reads it in the motion task,
        and its start the speed programmed (times `time_scale`, a job run faster)."""
        if ev.kind == "job_start":
            return JobStart(t_s, t_us, number, job_name)
        if ev.kind == "job_end":
            return JobEnd(t_s, t_us, number)
        if ev.kind == "layer_start":
            return LayerStart(t_s, t_us, number, int(ev.layer or 0))
        bead = ev.bead
        assert bead is not None, ev
        x, y, z = map(float, self.position_at(ev.t))
        if ev.kind == "bead_start":
            return BeadStart(t_s, t_us, number, bead.id, bead.width_mm, bead.height_mm,
                             bead.layer, bead.nominal_flow, bead.speed_mm_s * time_scale, x, y, z)
        return BeadEnd(t_s, t_us, number, bead.id, x, y, z)

    def position_at(self, t: float) -> np.ndarray:
        """The tool at time t: the samples interpolated (they follow the blended path, so this
        is exact but within one sample of a corner), held at the ends."""
        tt = self.t
        i = int(np.clip(np.searchsorted(tt, t, side="right"), 1, len(tt) - 1))
        u = float(np.clip((t - tt[i - 1]) / (tt[i] - tt[i - 1]), 0.0, 1.0))
        return self.position[i - 1] + u * (self.position[i] - self.position[i - 1])

    @functools.cached_property
    def _bead_samples(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        out = {}
        for i in range(len(self.beads)):
            on = np.flatnonzero(self.bead == i)
            steps = np.linalg.norm(np.diff(self.position[on], axis=0), axis=1)
            out[i] = (self.t[on], np.concatenate([[0.0], np.cumsum(steps)]))
        return out

    def bead_samples(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The sample times on bead `index` and the tool's arc length along it at each."""
        return self._bead_samples[index]

    def sample_index(self, t: float) -> int:
        """The last sample at or before time t (the first / last outside the trajectory)."""
        return int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1))

    def bead_at(self, t: float) -> tuple[int | None, float]:
        """Which bead the tool is laying at time t (None: travelling) and how far along it."""
        b = int(self.bead[self.sample_index(t)])
        if b < 0:
            return None, 0.0
        times, s = self._bead_samples[b]
        return b, float(np.interp(t, times, s))

    def bead_path(self, index: int) -> np.ndarray:
        """The path the tool really takes along bead `index` (its corners blended), (N, 3) mm:
        where the bead is laid."""
        return next(p.move.points for p in self.profiles if p.move.bead == index)


def points_along(path: np.ndarray, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of a polyline (N, D) at arc lengths `s_mm` (clamped to its ends) and the unit
    direction of the segment each lies on; repeated vertices (no length) are skipped."""
    path = np.asarray(path, dtype=float)
    seg = np.diff(path, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    keep = lengths > 1e-9
    seg, lengths = seg[keep], lengths[keep]
    s_mm = np.asarray(s_mm, dtype=float)
    if not len(seg):
        return np.repeat(path[:1], len(s_mm), axis=0), np.zeros((len(s_mm), path.shape[1]))
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    knots = np.vstack([path[:1], path[1:][keep]])
    points = np.column_stack([np.interp(s_mm, cum, knots[:, d]) for d in range(path.shape[1])])
    i = np.clip(np.searchsorted(cum, s_mm, side="right") - 1, 0, len(seg) - 1)
    return points, seg[i] / lengths[i, None]


def path_length(path: np.ndarray) -> float:
    """A polyline's length, mm."""
    return float(np.linalg.norm(np.diff(np.asarray(path, dtype=float), axis=0), axis=1).sum())


def _dedupe(points: list[np.ndarray]) -> np.ndarray:
    out = [points[0]]
    for p in points[1:]:
        if np.linalg.norm(p - out[-1]) > 1e-9:
            out.append(p)
    return np.array(out)


BLEND_STEP_DEG = 2.0


def blend_corners(points: np.ndarray, zone_mm: float) -> np.ndarray:
    """The polyline with each interior corner replaced by its zone's circle (see the module
    docstring); the end points stay. Zone 0 (`fine`) leaves the corners sharp: the tool stops
    there."""
    pts = np.asarray(points, dtype=float)
    if zone_mm <= 0.0 or len(pts) < 3:
        return pts
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        a, b, c = pts[i - 1], pts[i], pts[i + 1]
        l_in, l_out = float(np.linalg.norm(b - a)), float(np.linalg.norm(c - b))
        u_in, u_out = (b - a) / l_in, (c - b) / l_out
        phi = math.acos(min(1.0, max(-1.0, float(u_in @ u_out))))
        z = min(zone_mm, 0.5 * l_in, 0.5 * l_out)
        if phi < 1e-9 or phi > math.pi - 1e-9 or z <= 0.0:
            out.append(b)
            continue
        r = z / math.tan(0.5 * phi)
        start, end = b - z * u_in, b + z * u_out
        bis = (u_out - u_in) / float(np.linalg.norm(u_out - u_in))  # towards the centre
        centre = b + bis * (r / math.cos(0.5 * phi))
        n = max(2, math.ceil(math.degrees(phi) / BLEND_STEP_DEG))
        e0, e1 = start - centre, end - centre
        for k in range(n + 1):  # slerp between the two radii: points on the circle
            f = k / n
            p = (math.sin((1 - f) * phi) * e0 + math.sin(f * phi) * e1) / math.sin(phi)
            out.append(centre + p)
    out.append(pts[-1])
    return _dedupe(out)


def moves_for_job(job: Job) -> list[Move]:
    """Approach from above the first bead, the beads in order with travel between, retreat up."""
    beads = job.beads()
    lift = np.array([0.0, 0.0, job.travel_lift_mm])
    moves: list[Move] = []

    def travel(points: list[np.ndarray]) -> None:
        path = _dedupe(points)
        if len(path) >= 2:
            moves.append(Move(blend_corners(path, job.travel_zone_mm), job.travel_speed_mm_s,
                              job.travel_zone_mm))

    travel([beads[0].points[0] + lift, beads[0].points[0]])
    for i, bead in enumerate(beads):
        if i:
            end, start = beads[i - 1].points[-1], bead.points[0]
            z = max(end[2], start[2]) + job.travel_lift_mm
            travel([end, np.array([end[0], end[1], z]), np.array([start[0], start[1], z]), start])
        moves.append(Move(blend_corners(bead.points, job.zone_mm), bead.speed_mm_s, job.zone_mm,
                          i))
    travel([beads[-1].points[-1], beads[-1].points[-1] + lift])
    return moves


def plan_job(job: Job, *, rate_hz: float = 250.0, t0_s: float = 0.0) -> Trajectory:
    """The whole job as a sampled trajectory in robot time starting at `t0_s`."""
    beads = tuple(job.beads())
    profiles = tuple(plan_move(m, job.acceleration_mm_s2) for m in moves_for_job(job))
    starts = np.concatenate([[0.0], np.cumsum([p.duration_s for p in profiles])])
    total = float(starts[-1])
    tau = np.arange(int(math.floor(total * rate_hz + 1e-9)) + 1) / rate_hz
    if total - tau[-1] > 1e-9:
        tau = np.append(tau, total)
    which = np.clip(np.searchsorted(starts, tau, side="right") - 1, 0, len(profiles) - 1)
    position = np.empty((len(tau), 3))
    speed = np.empty(len(tau))
    bead = np.full(len(tau), -1)
    events = [MotionEvent(t0_s, "job_start")]
    layer = None
    for m, profile in enumerate(profiles):
        mask = which == m
        position[mask], speed[mask] = profile.sample(tau[mask] - starts[m])
        index = profile.move.bead
        if index >= 0:
            bead[mask] = index
            b = beads[index]
            if b.layer != layer:
                layer = b.layer
                events.append(MotionEvent(t0_s + float(starts[m]), "layer_start", layer))
            events.append(MotionEvent(t0_s + float(starts[m]), "bead_start", layer, b))
            events.append(MotionEvent(t0_s + float(starts[m + 1]), "bead_end", layer, b))
    events.append(MotionEvent(t0_s + total, "job_end"))
    orientation = np.tile(TOOL_DOWN, (len(tau), 1))
    return Trajectory(t0_s + tau, position, orientation, speed, bead, beads, tuple(events), profiles,
                      rate_hz)
