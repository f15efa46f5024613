"""The capture path of the cell as a discrete-event simulation: the robot's pose stream, its
events and a free-running camera, in arrival order, through the real pose buffer, clock
estimator and capture scheduler, faster than real time and reproducible.

Time: the simulation's true time is the trajectory's time (the PC clock, in seconds). The robot
stamps with its own clock (offset, drifting); its frames arrive after a latency with jitter;
the camera exposes at a fixed rate and reports an exposure time with an error; a frame arrives
some milliseconds after its exposure and may be lost. Because the truth is known, every slice
can be checked: where the scheduler's slice really lies on the bead (its rectangle mapped
through the true camera pose instead of the estimated one) against the mark's true position,
the point at that arc length along the bead's path (the job's polyline with its corners
blended, as the tool follows it: `Trajectory.bead_path`).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.capture.scheduler import Capture, CaptureScheduler, FrameVerdict, Gap
from cellctl.capture.track import BeadInfo
from cellctl.config.schema import Settings
from cellctl.faults import FaultLog
from cellctl.link.clock import ClockEstimator
from cellctl.link.egm import EgmReceiver
from cellctl.link.egm_messages import encode_robot
from cellctl.link.motion import Trajectory
from cellctl.link.pose_buffer import PoseBuffer, PoseSample
from cellctl.link.server import pose_state
from devices.camera import CameraFrame, CameraInfo
from devices.mount import CameraMount

Render = Callable[[float, np.ndarray], np.ndarray]  # (true time, T_world_camera) -> uint16 depth


@dataclass(frozen=True)
class SimTiming:
    """How the robot and the camera talk to the PC (defaults: a healthy cell on a switch)."""

    latency_ms: float = 0.3  # robot frame stamped -> read by the daemon, least
    latency_jitter_ms: float = 0.5  # plus up to this much (exponential, mean a third of it)
    clock_offset_s: float = 1234.5  # robot clock at true time 0
    skew_ppm: float = 30.0
    exposure_jitter_ms: float = 0.1  # RMS error of the frame's reported exposure time
    frame_delay_ms: float = 8.0  # exposure -> frame handed to the daemon
    drop_frames: float = 0.0  # fraction of frames lost
    camera_phase_s: float = 0.0037  # first exposure after the trajectory starts
    seed: int = 0
    # the socket link's POSE stream: every trajectory sample (None), or a RAPID loop's rate;
    # each stamped up to stamp_late_ms after the position was read (uniform: ClkRead runs
    # later in the same loop than CRobT)
    socket_rate_hz: float | None = None
    stamp_late_ms: float = 0.0
    # "egm": the poses come from EGM position streaming (link/egm.py, real datagrams through
    # the real receiver) at egm_rate_hz, stamped by the controller; the socket's poses only
    # train the link's clock
    pose_source: str = "socket"
    egm_rate_hz: float = 250.0


@dataclass(frozen=True, eq=False)
class SlicePlacement:
    """One capture checked against the truth."""

    capture: Capture
    true_mark_mm: np.ndarray  # (3,) the mark on the bead's polyline
    placed_mm: np.ndarray  # (3,) where the slice centre really lies
    along_error_mm: float  # placed - true, along the true direction
    across_error_mm: float

    @property
    def error_mm(self) -> float:
        return math.hypot(self.along_error_mm, self.across_error_mm)


@dataclass
class SimResult:
    placements: list[SlicePlacement] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    marks_expected: int = 0  # marks the beads' true lengths hold
    frames: int = 0
    frames_dropped: int = 0
    scheduler: CaptureScheduler | None = None

    @property
    def marks_accounted(self) -> int:
        return len(self.placements) + sum(g.marks for g in self.gaps)


def polyline_point(points: np.ndarray, s_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit direction at arc length s along a polyline (clamped to its ends)."""
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    i = int(np.clip(np.searchsorted(cum, s_mm, side="right") - 1, 0, len(seg) - 1))
    u = (s_mm - cum[i]) / lengths[i]
    return points[i] + u * seg[i], seg[i] / lengths[i]


def camera_info_for(settings: Settings, K: np.ndarray) -> CameraInfo:
    cam = settings.camera
    return CameraInfo(f"sim {cam.model.upper()}", "sim", cam.width, cam.height, cam.fps, K,
                      cam.depth_units_m)


def simulate_capture(traj: Trajectory, settings: Settings, K: np.ndarray,
                     timing: SimTiming = SimTiming(), render: Render | None = None) -> SimResult:
    """Run the trajectory's pose stream, events and a camera through the capture scheduler."""
    rng = np.random.default_rng(timing.seed)
    info = camera_info_for(settings, K)
    mount = CameraMount(settings.camera)
    clock, buffer = pose_state(settings.robot)
    scheduler = CaptureScheduler(settings.capture, settings.profiler, info, mount, buffer)
    result = SimResult(scheduler=scheduler)
    robot = lambda t: timing.clock_offset_s + t * (1.0 + timing.skew_ppm * 1e-6)  # noqa: E731
    t0 = float(traj.t[0])

    def late() -> float:
        extra = rng.exponential(timing.latency_jitter_ms / 3.0) if timing.latency_jitter_ms else 0
        return 1e-3 * (timing.latency_ms + min(extra, timing.latency_jitter_ms))

    queue: list[tuple[float, int, str, object]] = []
    n = 0
    t_last = float(traj.t[-1])
    socket_times = (traj.t if timing.socket_rate_hz is None
                    else np.arange(t0, t_last, 1.0 / timing.socket_rate_hz))
    for i, t in enumerate(socket_times):
        queue.append((float(t) + late(), n, "pose", (i, float(t))))
        n += 1
    egm = None
    sim_now = [t0]  # the PC clock the receiver reads a datagram on
    if timing.pose_source == "egm":
        egm = _egm_receiver(settings, buffer, clock, lambda: sim_now[0])
        for i, t in enumerate(np.arange(t0, t_last, 1.0 / timing.egm_rate_hz)):
            queue.append((float(t) + late(), n, "egm", (i, float(t))))
            n += 1
    for ev in traj.events:
        # an event goes out between the poses around its time: after the one at or before it
        queue.append((ev.t - t0 + t0 + late() + 1e-6, n, "event", ev))
        n += 1
    period = 1.0 / settings.camera.fps
    blank = np.zeros((settings.camera.height, settings.camera.width), np.uint16)
    k = 0
    while (t_exp := t0 + timing.camera_phase_s + k * period) <= float(traj.t[-1]):
        if rng.random() >= timing.drop_frames:
            queue.append((t_exp + 1e-3 * timing.frame_delay_ms, n, "frame", (k, t_exp)))
            n += 1
        else:
            result.frames_dropped += 1
        k += 1
    heapq.heapify(queue)
    waiting: list[CameraFrame] = []
    positions = traj.position.astype(np.float32).astype(np.float64)  # the wire's float32
    while queue:
        now, _, kind, item = heapq.heappop(queue)
        sim_now[0] = now
        if kind == "pose":
            i, t = item  # type: ignore[misc]
            r = robot(t + 1e-3 * timing.stamp_late_ms * rng.random()
                      if timing.stamp_late_ms > 0 else t)  # (no draw: the seeds' streams stay)
            if egm is None or not egm.live():
                position = (positions[i] if timing.socket_rate_hz is None else
                            traj.position_at(t).astype(np.float32).astype(np.float64))
                buffer.append(PoseSample(r, now, position, traj.orientation[0], i))
            clock.update(r, now)
        elif kind == "egm":
            i, t = item  # type: ignore[misc]
            stamp = EGM_EPOCH_S + t * (1.0 + timing.skew_ppm * 1e-6)  # the controller's clock
            assert egm is not None
            egm.datagram_received(encode_robot(i, int(stamp * 1000.0), tuple(traj.position_at(t)),
                                               tuple(traj.orientation[0]), stamp), EGM_PEER)
        elif kind == "event":
            ev = item
            if ev.kind == "bead_start":  # type: ignore[union-attr]
                b = ev.bead  # type: ignore[union-attr]
                scheduler.bead_start(BeadInfo(b.id, b.layer, b.width_mm, b.height_mm,
                                              b.nominal_flow), robot(ev.t),  # type: ignore[union-attr]
                                     traj.position_at(ev.t))  # type: ignore[union-attr]
            elif ev.kind == "bead_end":  # type: ignore[union-attr]
                scheduler.bead_end(ev.bead.id, robot(ev.t),  # type: ignore[union-attr]
                                   traj.position_at(ev.t))  # type: ignore[union-attr]
            elif ev.kind == "job_end":  # type: ignore[union-attr]
                scheduler.finish()
        else:
            index, t_exp = item  # type: ignore[misc]
            result.frames += 1
            depth = blank
            if render is not None:
                depth = render(t_exp, _true_camera(traj, mount, t_exp))
            stamp = t_exp + 1e-3 * timing.exposure_jitter_ms * rng.standard_normal()
            waiting.append(CameraFrame(depth, info.depth_scale_m, stamp, index, now, None))
        still = []
        for frame in waiting:
            verdict, captures = scheduler.offer(frame, now)
            if verdict is FrameVerdict.WAIT:
                still.append(frame)
            for cap in captures:
                result.placements.append(_check(cap, traj, mount, frame_truth=cap.frame.counter,
                                                t0=t0, timing=timing, settings=settings))
        waiting = still
    scheduler.finish()
    result.gaps = scheduler.take_gaps()
    spacing = settings.capture.spacing_mm
    result.marks_expected = sum(
        int(math.floor(_length(traj.bead_path(i)) / spacing + 1e-9)) + 1
        for i in range(len(traj.beads)))
    return result


EGM_EPOCH_S = 1.7e9  # the controller's EGM clock, not the RAPID link task's ClkRead
EGM_PEER = ("127.0.0.1", 6510)


def _egm_receiver(settings: Settings, buffer: PoseBuffer, clock: ClockEstimator,
                  now: Callable[[], float]) -> EgmReceiver:
    """The daemon's EGM receiver on the simulation's clock (its datagrams are handed to it)."""
    return EgmReceiver(settings.robot.egm, FaultLog(), buffer, clock, now=now)


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _true_camera(traj: Trajectory, mount: CameraMount, t: float) -> np.ndarray:
    return mount.world_camera(traj.position_at(t), traj.orientation[0])


def _check(cap: Capture, traj: Trajectory, mount: CameraMount, *, frame_truth: int, t0: float,
           timing: SimTiming, settings: Settings) -> SlicePlacement:
    t_exp = t0 + timing.camera_phase_s + frame_truth / settings.camera.fps
    T_true = _true_camera(traj, mount, t_exp)
    index = next(i for i, b in enumerate(traj.beads) if b.id == cap.mark.bead_id)
    bead = traj.beads[index]
    true_mark, direction = polyline_point(traj.bead_path(index), cap.mark.s_mm)
    # the slice centre at the bead's top, seen through the estimated pose, lies in truth here:
    centre = cap.geometry.origin.copy()
    centre[2] += bead.height_mm / 1000.0
    placed = (T_true @ np.linalg.inv(cap.T_world_camera) @ np.append(centre, 1.0))[:3] * 1000.0
    d = placed - true_mark
    across = np.array([direction[1], -direction[0], 0.0])
    return SlicePlacement(cap, true_mark, placed, float(d @ direction), float(d @ across))
