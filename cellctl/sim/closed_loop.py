"""The whole loop in simulation, in one process and faster than real time: the process lays
a bead from the setpoint, the fake camera renders it, the capture pipeline measures it and
the controller corrects the flow.

Time steps of `dt_s`. The robot's poses and events reach the real pose buffer, clock
estimator and pipeline after a network latency. The controller ticks at `control_hz` from
what the daemon would know: the speed fitted from the pose buffer, the slices. The actuator
takes the setpoint at once (its write latency is `benchmarks/actuator_write.py`'s business);
its lag and transport delay are the process's. Frames are rendered from the true tool pose
and the laid part, and offered to the pipeline a few milliseconds after their exposure.

The truth is the process's own record of what was laid along each bead (`BeadRecord`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cellctl.capture.pipeline import CapturePipeline
from cellctl.capture.scheduler import FrameVerdict
from cellctl.config.schema import Settings
from cellctl.control.flow import FlowController
from cellctl.control.geometry import GeometryCorrection
from cellctl.control.slices import controller_params, nozzle_ahead, take_slice
from cellctl.link.jobs import Bead
from cellctl.link.motion import MotionEvent, Trajectory
from cellctl.link.pose_buffer import PoseSample
from cellctl.link.protocol import Message, split_robot_time
from cellctl.link.server import pose_state
from cellctl.physics.process import AREA_FACTOR, ProcessSim
from cellctl.physics.scene import TrajectoryScene
from cellctl.service.control_loop import PoseSpeed
from cellctl.sim.capture_sim import camera_info_for
from devices.camera import CameraFrame
from devices.fake_camera import footprint_margin_mm
from devices.fake_sensor import fake_intrinsics, frame_sensor_for
from devices.mount import CameraMount

LATENCY_S = 0.0005
FRAME_DELAY_S = 0.008


@dataclass
class LoopResult:
    process: ProcessSim
    slices: list[dict] = field(default_factory=list)
    gaps: list[dict] = field(default_factory=list)
    controller: FlowController | None = None
    frames: int = 0
    scene: TrajectoryScene | None = None


def _message(traj: Trajectory, ev: MotionEvent, robot_t: float, number: int) -> Message | None:
    """The event as the daemon gets it (JOB_START is the link's business, not the pipeline's)."""
    if ev.kind == "job_start":
        return None
    t_s, t_us = split_robot_time(robot_t)
    return traj.event_message(ev, t_s, t_us, number)


def target_area(bead: Bead, shape: str = "parabolic") -> float:
    return AREA_FACTOR.get(shape, 2.0 / 3.0) * bead.width_mm * bead.height_mm


def run_closed_loop(traj: Trajectory, settings: Settings, process: ProcessSim, *,
                    feedback: bool = True, geometry: GeometryCorrection | None = None,
                    substrate=None, dt_s: float = 0.002, control_hz: float = 100.0,
                    seed: int = 0) -> LoopResult:
    """`geometry`: layer-to-layer and fill corrections on the target area (None: off);
    `substrate`: z(x, y) of a warped build plate, mm."""
    rng = np.random.default_rng(seed)
    cam = settings.camera
    K = fake_intrinsics(cam)
    info = camera_info_for(settings, K)
    mount = CameraMount(settings.camera)
    sensor = frame_sensor_for(cam)  # camera.fake.sensor: the model or the stereo pair

    scene = TrajectoryScene(traj, raster_mm=cam.fake.raster_mm,
                            margin_mm=footprint_margin_mm(cam), bead_size=process.bead_size,
                            substrate=substrate)
    clock, buffer = pose_state(settings.robot)
    result = LoopResult(process, scene=scene)
    controller = FlowController(controller_params(settings))
    result.controller = controller

    def sink(record: dict) -> None:  # the daemon's Feedback.on_record, without its loop
        (result.slices if record["type"] == "slice" else result.gaps).append(record)
        use = take_slice(record, settings, geometry)
        if feedback and use is not None:
            controller.on_slice(clock.to_pc(use.laid_robot_t), use.speed_mm_s, use.area_mm2,
                                now, use.slice_mm)

    pipeline = CapturePipeline(settings, buffer, info, sink,
                               surfaces=geometry.surface if geometry is not None else None)
    robot_offset = 1000.0
    events = sorted(traj.events, key=lambda e: e.t)
    ev_i = pose_i = 0
    period = 1.0 / cam.fps
    next_frame = float(traj.t[0]) + 0.0031
    waiting: list[CameraFrame] = []
    next_tick = float(traj.t[0])
    u = settings.actuator.safe_value
    speed = PoseSpeed(buffer, now=lambda: now)  # the daemon's view of the tool speed
    bead_now: int | None = None
    now = float(traj.t[0])
    t_end = float(traj.t[-1]) + 0.5
    number = 0
    while now <= t_end:
        # robot -> daemon: poses and events that have arrived by now
        while pose_i < len(traj.t) and traj.t[pose_i] + LATENCY_S <= now:
            r = robot_offset + float(traj.t[pose_i])
            buffer.append(PoseSample(r, float(traj.t[pose_i]) + LATENCY_S,
                                     traj.position[pose_i].astype(np.float32).astype(float),
                                     traj.orientation[pose_i], pose_i))
            clock.update(r, float(traj.t[pose_i]) + LATENCY_S)
            pose_i += 1
        while ev_i < len(events) and events[ev_i].t + LATENCY_S <= now:
            ev = events[ev_i]
            msg = _message(traj, ev, robot_offset + ev.t, number)
            number += 1
            if ev.kind == "bead_start":
                b = ev.bead
                bead_now = traj.beads.index(b)
                controller.start_bead(target_area(b), b.nominal_flow, b.speed_mm_s)
                if geometry is not None:
                    geometry.start_bead(b.id, b.layer, b.width_mm, b.height_mm)
            elif ev.kind == "bead_end":
                bead_now = None
                if geometry is not None:
                    geometry.end_bead()
            if msg is not None:
                pipeline.on_robot_event(msg)
            ev_i += 1
        # the controller's tick, on what the daemon knows
        if now >= next_tick:
            v, acc = speed() or (0.0, 0.0)
            if geometry is not None and buffer.latest() is not None:
                # where the material commanded now will land: a dead time and the led lag
                # ahead of the nozzle
                ahead = controller.params.dead_time_s + (controller.params.lag_s
                                                         / controller.params.advance)
                controller.area_scale = geometry.scale_at(nozzle_ahead(buffer, ahead))
            u = controller.tick(now, v, acc, laying=bead_now is not None)
            next_tick += 1.0 / control_hz
        # the process at the nozzle (true state)
        process.step_along(traj, now, dt_s, u)
        # camera
        if now >= next_frame:
            scene.advance_to(next_frame)
            pos, quat = scene.tool_at(next_frame)
            T = mount.uncorrected(pos, quat)
            depth = sensor.frame(scene.height_map, T, rng)
            result.frames += 1
            waiting.append(CameraFrame(depth, sensor.depth_scale_m, next_frame, result.frames,
                                       next_frame + FRAME_DELAY_S, next_frame))
            next_frame += period
        still = []
        for frame in waiting:
            if frame.arrival_pc_t > now:
                still.append(frame)
                continue
            verdict, _ = pipeline.on_frame(frame, now)
            pipeline.measure_deferred()  # the end slices, as live after its control step
            if verdict is FrameVerdict.WAIT:
                still.append(frame)
        waiting = still
        now += dt_s
    pipeline.finish()
    return result


def top_errors(result: LoopResult, traj: Trajectory, layer: int, s_from: float, s_to: float
               ) -> np.ndarray:
    """Laid top (the surface under the bead plus its height) minus the layer's nominal top,
    every 0.5 mm from s_from to s_to along each bead of `layer`."""
    out = []
    for bead in traj.beads:
        if bead.layer != layer or bead.id not in result.process.beads:
            continue
        rec = result.process.beads[bead.id]
        s = np.arange(s_from, min(s_to, rec.s[-1]), 0.5)
        top = result.scene.base_at(bead.id, s) + rec.height_at(s)
        out.append(top - bead.points[0, 2])
    return np.concatenate(out) if out else np.empty(0)


def width_errors(result: LoopResult, traj: Trajectory, *, settle_mm: float = 0.0,
                 end_mm: float = 0.0) -> np.ndarray:
    """Deposited width minus target along every bead, sampled every 0.5 mm, from settle_mm
    after the start to end_mm before the end."""
    out = []
    for bead in traj.beads:
        rec = result.process.beads.get(bead.id)
        if rec is None or len(rec.s) < 2:
            continue
        s = np.arange(settle_mm, rec.s[-1] - end_mm, 0.5)
        out.append(rec.width_at(s) - bead.width_mm)
    return np.concatenate(out) if out else np.empty(0)


def recovery_time(result: LoopResult, bead: Bead, t_event: float, tol_mm: float,
                  window_s: float = 3.0) -> float:
    """Seconds after t_event until the laid width is back within tol of the target and stays
    there for the rest of `window_s` (inf: not within the window)."""
    rec = result.process.beads[bead.id]
    t = np.asarray(rec.t)
    err = np.abs(np.asarray(rec.width) - bead.width_mm)
    inside = (t >= t_event) & (t <= t_event + window_s)
    bad = np.flatnonzero(inside & (err > tol_mm))
    if not len(bad):
        return 0.0
    last = bad[-1]
    return float(t[last] - t_event) if t[last] < t_event + window_s - 0.05 else math.inf
