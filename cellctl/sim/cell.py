"""The simulated cell: the daemon's real parts against fake devices that are real peers, in
real time, closed loop.

- A fake IRC5 streams the job over TCP to the robot link.
- The process simulator lays the bead from the setpoint the fake valve holds. The fake valve
  is a real pymodbus server on loopback, written by the Modbus TCP driver.
- The fake camera renders the laid part.
- The capture pipeline measures it and the control loop corrects the flow.
- Every slice goes to the run database.

Scenarios inject what a cell meets: drift, a clog, accelerations and corners, a pitch error,
a dropped robot link, a camera that stalls, a valve that stops answering.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.capture.service import CaptureService
from cellctl.config.schema import Settings
from cellctl.control.flow import FlowController
from cellctl.control.geometry import GeometryCorrection, GeometryParams
from cellctl.control.loop import ControlLoop, PoseSpeed
from cellctl.faults import FaultLog
from cellctl.link.jobs import Job, load_job
from cellctl.link.motion import plan_job
from cellctl.link.protocol import BeadEnd, BeadStart, Message
from cellctl.link.server import RobotLink, pose_state
from cellctl.log import get_logger
from cellctl.sim.closed_loop import controller_params, target_area, usable_for_control
from cellctl.sim.process import ProcessSim, clog, drift
from cellctl.sim.scene import TrajectoryScene
from cellctl.store import RunStore

log = get_logger("cellctl.simulate")

SCENARIOS: dict[str, str] = {
    "nominal": "the job as planned",
    "flow-drift": "the process gain falls 30 % over the job",
    "clog": "half the flow for 2 s, a third of the way in",
    "speed-ramp": "a U with two corners and an arc (config/jobs/corners_and_curve.yaml)",
    "underfill": "the beads from the third on laid 1.5 mm further out (not corrected yet)",
    "robot-disconnect": "the robot link drops mid-job (the robot reconnects)",
    "camera-dropout": "the camera delivers nothing for 1.5 s mid-job",
    "modbus-timeout": "the valve stops answering for 20 requests mid-job",
}


PITCH_MM = 7.0


def cell_job(pitch_error_mm: float = 0.0) -> Job:
    """The simulated cell's job: 2 layers of 5 parallel beads, 50 mm at 25 mm/s, 7 mm apart.

    Apart, not overlapping: the profiler does not yet separate a bead from a neighbour that
    overlaps it (docs/control.md, "Not done"), so a tight row would test that instead."""
    layers = []
    for layer in range(2):
        beads = []
        for k in range(5):
            x = PITCH_MM * k + (pitch_error_mm if k >= 2 else 0.0)
            ys = [0.0, 50.0] if (k + layer) % 2 == 0 else [50.0, 0.0]
            beads.append({"id": 10 * (layer + 1) + k, "points": [[x, ys[0]], [x, ys[1]]]})
        layers.append({"height_mm": 2.0, "beads": beads})
    return Job.model_validate({
        "name": "simulated-cell", "speed_mm_s": 25.0, "width_mm": 6.0, "nominal_flow": 2.0,
        "acceleration_mm_s2": 1000.0, "travel_speed_mm_s": 150.0, "layers": layers})


@dataclass
class CellResult:
    scenario: str
    closed_loop: bool
    slices: int = 0
    gaps: int = 0
    width_rms_error_mm: float = math.nan
    height_rms_error_mm: float = math.nan
    width_max_abs_error_mm: float = math.nan
    faults: dict[str, int] = field(default_factory=dict)
    latency_p99_ms: float = math.nan
    wall_s: float = 0.0
    run_db: str = ""
    run_id: int | None = None
    report: str | None = None

    def summary(self) -> dict[str, Any]:
        def r(v: float) -> float | None:
            return None if v != v else round(v, 4)

        return {"scenario": self.scenario, "closed_loop": self.closed_loop,
                "slices": self.slices, "gaps": self.gaps,
                "width_rms_error_mm": r(self.width_rms_error_mm),
                "height_rms_error_mm": r(self.height_rms_error_mm),
                "width_max_abs_error_mm": r(self.width_max_abs_error_mm),
                "faults": self.faults, "latency_p99_ms": r(self.latency_p99_ms),
                "wall_s": round(self.wall_s, 1), "run_db": self.run_db, "run_id": self.run_id,
                "report": self.report}


async def simulate(settings: Settings, scenario: str, *, closed_loop: bool = True,
                   db_path: str | Path | None = None, progress=None) -> CellResult:
    """Run one scenario through the simulated cell; returns the summary's numbers."""
    from devices.fake_camera import FakeDepthCamera, footprint_margin_mm
    from devices.fake_irc5 import FakeIRC5, FakeRobotConfig
    from devices.fake_valve import FakeValve
    from devices.modbus import ModbusActuator

    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}")
    wall0 = time.monotonic()
    job = (load_job(Path(__file__).resolve().parents[2] / "config/jobs/corners_and_curve.yaml")
           if scenario == "speed-ramp" else cell_job(1.5 if scenario == "underfill" else 0.0))
    traj = plan_job(job)
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    faults = FaultLog()
    clock, buffer = pose_state(settings.robot)

    # the valve: a real Modbus TCP server on loopback, written through the real driver
    act_cfg = settings.actuator.model_copy(update={"driver": "modbus-tcp", "host": "127.0.0.1"})
    valve = FakeValve(act_cfg, port=0)
    await valve.start()
    actuator = ModbusActuator(act_cfg.model_copy(update={"port": valve.port}))
    await actuator.connect()

    gain = target_area(traj.beads[0]) * traj.beads[0].speed_mm_s / traj.beads[0].nominal_flow
    disturbances = ()
    if scenario == "flow-drift":
        disturbances = (drift(0.3, t0, t1 - t0),)
    elif scenario == "clog":
        disturbances = (clog(0.5, t0 + (t1 - t0) / 3, 2.0),)
    b0 = traj.beads[0]
    process = ProcessSim(gain, settings.actuator.lag_s, settings.actuator.dead_time_s,
                         aspect=b0.width_mm / b0.height_mm, disturbances=disturbances,
                         max_area_mm2=2.0 * target_area(b0))

    scene = TrajectoryScene(traj, raster_mm=settings.camera.fake.raster_mm,
                            margin_mm=footprint_margin_mm(settings.camera),
                            bead_size=process.bead_size)
    controller = FlowController(controller_params(settings))
    # layer to layer on; the fill correction off: it does not meet its target yet
    # (benchmarks/fill_control.py, docs/control.md)
    geometry = GeometryCorrection(GeometryParams(fill_gain=0.0))
    store = RunStore(db_path or settings.store.path, cell=settings.cell.name,
                     settings=settings.model_dump(mode="json", by_alias=True),
                     durable=settings.store.durable, note=f"cellctl simulate {scenario}")
    service: CaptureService | None = None
    loop_ctl: ControlLoop | None = None

    def on_event(msg: Message) -> None:
        if service is not None:
            service.on_robot_event(msg)
        if isinstance(msg, BeadStart) and loop_ctl is not None:
            area = (2.0 / 3.0) * msg.target_width * msg.target_height
            loop_ctl.bead_start(area, msg.nominal_flow, _bead_speed(traj, msg.bead_id))
            geometry.start_bead(msg.layer, msg.target_height)
            store.add_bead(msg.bead_id, msg.layer, msg.target_width, msg.target_height,
                           msg.nominal_flow, time.monotonic())
        elif isinstance(msg, BeadEnd) and loop_ctl is not None:
            loop_ctl.bead_end()
        store.add_event(time.monotonic(), msg.NAME)

    link = RobotLink(settings.robot.model_copy(update={"listen_port": 0}), faults,
                     buffer=buffer, clock=clock, on_event=on_event)
    await link.start()
    robot_faults = ("drop",) if scenario == "robot-disconnect" else ()
    robot = FakeIRC5(traj, FakeRobotConfig(host="127.0.0.1", port=link.port,
                                           faults=robot_faults, fault_at=0.45))
    camera = FakeDepthCamera(settings.camera, scene, robot.program_time)

    def sink(record: dict) -> None:
        if record["type"] != "slice":
            return
        record["flow_cmd"] = loop_ctl.controller.last_command if loop_ctl else None
        if record["turn_deg"] < 10.0:
            geometry.on_slice(record)
        if loop_ctl is not None and record["ok"]:
            loop_ctl.seen()
        if closed_loop and usable_for_control(record) and loop_ctl is not None:
            loop_ctl.slice(clock.to_pc(record["laid_robot_t"]), record["speed_laid_mm_s"],
                           record["area_mm2"], settings.profiler.slice_mm)

    service = CaptureService(settings, buffer, camera, faults, sink=sink, store=store)

    pose_speed = PoseSpeed(buffer)

    def speed() -> tuple[float, float] | None:
        return pose_speed() if clock.ready else None

    loop_ctl = ControlLoop(controller, actuator, faults, speed,
                           spacing_mm=settings.capture.spacing_mm,
                           link_up=lambda: link.connected)
    stop = asyncio.Event()
    robot_task = asyncio.create_task(robot.run(), name="fake-robot")
    await service.start()
    tasks = [asyncio.create_task(service.run(stop), name="capture"),
             asyncio.create_task(loop_ctl.run(stop), name="control"),
             asyncio.create_task(_process(process, traj, robot, valve, stop), name="process"),
             asyncio.create_task(_inject(scenario, camera, valve, robot, t0, t1, stop),
                                 name="faults")]
    try:
        while not robot_task.done():
            await asyncio.sleep(0.25)
            if progress is not None:
                progress(min(max((robot.program_time(time.monotonic()) - t0) / (t1 - t0), 0.0), 1.0))
        await asyncio.sleep(0.5)  # the last marks after the job's end
    finally:
        stop.set()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await service.close()
        await actuator.close()
        await valve.close()
        await link.close()
        if not robot_task.done():
            robot_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await robot_task
    for c in controller.corrections:
        store.add_correction(c.t, c.cause, c.gain_estimate, c.detail)
    for f in faults.recent:
        store.add_fault(f.monotonic, f.code, f.severity, f.message, f.detail, f.action, f.repeats)
    store.finish()
    return _score(scenario, closed_loop, traj, process, service, faults, store, wall0)


def _bead_speed(traj, bead_id: int) -> float:
    return next(b.speed_mm_s for b in traj.beads if b.id == bead_id)


async def _process(process: ProcessSim, traj, robot, valve, stop: asyncio.Event) -> None:
    """The deposition, stepped in the trajectory's time from the valve's real setpoint."""
    last = None
    while not stop.is_set():
        tau = robot.program_time(time.monotonic())
        if last is not None and tau > last:
            process.step_along(traj, tau, tau - last, valve.setpoint)
        last = tau
        await asyncio.sleep(0.002)


async def _inject(scenario: str, camera, valve, robot, t0: float, t1: float,
                  stop: asyncio.Event) -> None:
    """The scenario's fault, a little under half way through the job."""
    if scenario not in ("camera-dropout", "modbus-timeout"):
        return
    while not stop.is_set() and robot.program_time(time.monotonic()) < t0 + 0.45 * (t1 - t0):
        await asyncio.sleep(0.05)
    if stop.is_set():
        return
    if scenario == "camera-dropout":
        camera.inject("stall", 1.5)
    else:
        valve.inject("silent", times=20)
    log.info("scenario_fault", scenario=scenario)


def _score(scenario, closed_loop, traj, process, service, faults, store, wall0) -> CellResult:
    errs_w, errs_h = [], []
    for bead in traj.beads:
        rec = process.beads.get(bead.id)
        if rec is None or len(rec.s) < 2:
            continue
        s = np.arange(bead.width_mm, rec.s[-1] - bead.width_mm, 0.5)
        errs_w.append(rec.width_at(s) - bead.width_mm)
        errs_h.append(rec.height_at(s) - bead.height_mm)
    w = np.concatenate(errs_w) if errs_w else np.array([np.nan])
    h = np.concatenate(errs_h) if errs_h else np.array([np.nan])
    slices = [r for r in service.results if r["type"] == "slice"]
    lat = [r["latency_ms"] for r in slices if r.get("latency_ms") is not None]
    return CellResult(
        scenario, closed_loop, slices=len(slices),
        gaps=sum(r["marks"] for r in service.results if r["type"] == "gap"),
        width_rms_error_mm=float(np.sqrt(np.nanmean(w**2))),
        height_rms_error_mm=float(np.sqrt(np.nanmean(h**2))),
        width_max_abs_error_mm=float(np.nanmax(np.abs(w))),
        faults=dict(faults.counts), latency_p99_ms=float(np.percentile(lat, 99)) if lat
        else math.nan, wall_s=time.monotonic() - wall0, run_db=str(store.path),
        run_id=store.run_id)
