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
import concurrent.futures
import contextlib
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.config.schema import Settings
from cellctl.faults import FaultLog
from cellctl.link.jobs import Job, load_job
from cellctl.link.motion import plan_job
from cellctl.log import get_logger
from cellctl.service.daemon import CellDaemon, StartupError
from cellctl.sim.closed_loop import target_area
from cellctl.sim.peers import PeerThread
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
RECOVERY_S = 1.0  # the clog target: back within 0.2 mm in <= 1 s
CLOG_S = 2.0
# the process's time step: 0.1 mm of travel at 25 mm/s, finer than the 0.5 mm the score
# samples; shorter steps only load the peers' thread, which shares the GIL with the daemon
PROCESS_STEP_S = 0.004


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
    # what the valve really held, from the process's side: seconds of bead laying at the
    # safe value (a fault's action reached the device)
    safe_while_laying_s: float = 0.0
    # the width error outside the first RECOVERY_S after each step of a disturbance (a
    # clog's onset and its clearing): what the loop holds once it has recovered
    width_rms_settled_mm: float = math.nan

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
                "report": self.report,
                "safe_while_laying_s": round(self.safe_while_laying_s, 2),
                "width_rms_settled_mm": r(self.width_rms_settled_mm)}


def scaled_for(settings: Settings, time_scale: float) -> Settings:
    """The daemon's settings for a cell run `time_scale` times faster than real time.

    The robot plays the job that much faster (the fake IRC5's positions follow the scaled
    program clock, its stamps the real one) and the process lays it in program time, so from
    the daemon's side this is a cell whose tool, valve and hose are all that much quicker:
    the valve's lag and transport delay, the slew it may ask of the valve, the shortest stale
    time and the control rate (the model-following lead needs ticks well inside the valve's
    lag: at 2x with 100 Hz it overshoots every bead start) scale with it. The daemon itself
    runs unchanged, on the wall clock."""
    if time_scale == 1.0:
        return settings
    a, c = settings.actuator, settings.control
    return settings.model_copy(update={
        "actuator": a.model_copy(update={"lag_s": a.lag_s / time_scale,
                                         "dead_time_s": a.dead_time_s / time_scale}),
        "control": c.model_copy(update={"slew_per_s": c.slew_per_s * time_scale,
                                        "stale_min_s": c.stale_min_s / time_scale,
                                        "rate_hz": c.rate_hz * time_scale})})


async def simulate(settings: Settings, scenario: str, *, closed_loop: bool = True,
                   db_path: str | Path | None = None, progress=None,
                   time_scale: float = 1.0) -> CellResult:
    """Run one scenario through the simulated cell; returns the summary's numbers.
    `time_scale` > 1 runs it faster than real time (`scaled_for`)."""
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
    if not closed_loop:
        settings = settings.model_copy(update={
            "control": settings.control.model_copy(update={"enabled": False})})
    # the camera renders in a worker process, as a real one does its work in the device: the
    # daemon's process carries only the daemon (devices/render_worker.py)
    cam = settings.camera
    settings = settings.model_copy(update={"camera": cam.model_copy(update={
        "fake": cam.fake.model_copy(update={"render_process": True})})})

    # the valve: a real Modbus TCP server on loopback, written through the real driver; it,
    # the robot and the process run on their own loop (sim/peers.py)
    peers = PeerThread()
    act_cfg = settings.actuator.model_copy(update={"driver": "modbus-tcp", "host": "127.0.0.1"})
    valve = FakeValve(act_cfg, port=0)
    try:
        await peers.call(valve.start())
    except BaseException:
        peers.close()
        raise
    actuator = ModbusActuator(act_cfg.model_copy(update={"port": valve.port}))

    b0 = traj.beads[0]
    gain = target_area(b0) * b0.speed_mm_s / b0.nominal_flow
    disturbances, edges = (), ()
    if scenario == "flow-drift":
        disturbances = (drift(0.3, t0, t1 - t0),)
    elif scenario == "clog":
        t_clog = t0 + (t1 - t0) / 3
        disturbances, edges = (clog(0.5, t_clog, CLOG_S),), (t_clog, t_clog + CLOG_S)
    if not 0.25 <= time_scale <= 4.0:
        raise ValueError(f"time_scale {time_scale:g} is outside 0.25..4 (at more than 4x the "
                         f"camera sees too few frames per mark)")
    process = ProcessSim(gain, settings.actuator.lag_s, settings.actuator.dead_time_s,
                         aspect=b0.width_mm / b0.height_mm, disturbances=disturbances,
                         max_area_mm2=2.0 * target_area(b0))
    scene = TrajectoryScene(traj, raster_mm=settings.camera.fake.raster_mm,
                            margin_mm=footprint_margin_mm(settings.camera),
                            bead_size=process.bead_size)
    store = RunStore(db_path or settings.store.path, cell=settings.cell.name,
                     settings=settings.model_dump(mode="json", by_alias=True),
                     durable=settings.store.durable, note=f"cellctl simulate {scenario}")
    robot: FakeIRC5 | None = None
    camera = FakeDepthCamera(settings.camera, scene,
                             lambda now: robot.program_time(now) if robot else t0)
    speeds = {b.id: b.speed_mm_s * time_scale for b in traj.beads}  # as the daemon sees them
    daemon = CellDaemon(scaled_for(settings, time_scale), camera=camera, actuator=actuator,
                        store=store,
                        faults=FaultLog(), robot_port=0, keep_results=True,
                        bead_speed=lambda msg: speeds[msg.bead_id])
    try:
        await daemon.start()
    except StartupError:
        await peers.call(valve.close())
        peers.close()
        raise
    robot_faults = ("drop",) if scenario == "robot-disconnect" else ()
    fault_at = (_fault_time(traj) - t0) / (t1 - t0)
    robot = FakeIRC5(traj, FakeRobotConfig(host="127.0.0.1", port=daemon.link.port,
                                           faults=robot_faults, fault_at=fault_at,
                                           time_scale=time_scale))
    stop = asyncio.Event()
    peers_stop = threading.Event()
    robot_run = asyncio.wrap_future(peers.submit(robot.run()))
    watch = ValveWatch(settings.actuator.safe_value)
    peer_tasks = [peers.submit(_process(process, traj, robot, valve, peers_stop, watch)),
                  peers.submit(_inject(scenario, camera, valve, robot, traj, peers_stop,
                                       time_scale))]
    daemon_run = asyncio.create_task(daemon.run(stop), name="daemon")
    try:
        while not robot_run.done():
            await asyncio.sleep(0.25)
            if progress is not None:
                progress(min(max((robot.program_time(time.monotonic()) - t0) / (t1 - t0), 0.0), 1.0))
        await asyncio.sleep(0.5)  # the last marks after the job's end
    finally:
        stop.set()
        peers_stop.set()
        with contextlib.suppress(asyncio.CancelledError):
            await daemon_run
        await daemon.shutdown()
        for fut in peer_tasks:
            with contextlib.suppress(asyncio.CancelledError, concurrent.futures.CancelledError):
                await asyncio.wrap_future(fut)
        if not robot_run.done():
            robot_run.cancel()
        with contextlib.suppress(asyncio.CancelledError, concurrent.futures.CancelledError):
            await robot_run
        await peers.call(valve.close())
        peers.close()
    result = _score(scenario, closed_loop, traj, process, daemon, store, wall0)
    result.safe_while_laying_s = watch.safe_while_laying_s
    result.width_rms_settled_mm = _settled_rms(traj, process, edges)
    return result


@dataclass
class ValveWatch:
    """How long the valve held its safe value while the tool was laying a bead."""

    safe_value: float
    safe_while_laying_s: float = 0.0


async def _process(process: ProcessSim, traj, robot, valve, stop: threading.Event,
                   watch: ValveWatch) -> None:
    """The deposition, stepped in the trajectory's time from the valve's real setpoint."""
    last = None
    while not stop.is_set():
        tau = robot.program_time(time.monotonic())
        if last is not None and tau > last:
            u = valve.setpoint
            process.step_along(traj, tau, tau - last, u)
            if abs(u - watch.safe_value) < 1e-9 and traj.bead_at(tau)[0] is not None:
                watch.safe_while_laying_s += tau - last
        last = tau
        await asyncio.sleep(PROCESS_STEP_S)


def _fault_time(traj) -> float:
    """When a scenario's fault strikes, in the job's time: a little under half way through,
    half a second into the bead laid then. A fault must fall on a bead: a camera stall
    across a bead's start would be hidden by it (a new bead is a fresh chance to be seen), a
    link lost during travel costs no flow."""
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    starts = [float(traj.bead_samples(i)[0][0]) for i in range(len(traj.beads))]
    at = t0 + 0.45 * (t1 - t0)
    later = [t for t in starts if t >= at]
    return later[0] + 0.5 if later else at  # a one-bead job: just under half way along it


async def _inject(scenario: str, camera, valve, robot, traj, stop: threading.Event,
                  time_scale: float) -> None:
    """The camera's or the valve's fault, at `_fault_time`."""
    if scenario not in ("camera-dropout", "modbus-timeout"):
        return
    at = _fault_time(traj)
    while not stop.is_set() and robot.program_time(time.monotonic()) < at:
        await asyncio.sleep(0.05)
    if stop.is_set():
        return
    if scenario == "camera-dropout":
        camera.inject("stall", 1.5 / time_scale)  # 1.5 s of the job
    else:
        valve.inject("silent", times=20)
    log.info("scenario_fault", scenario=scenario)


def _settled_rms(traj, process: ProcessSim, edges: tuple[float, ...]) -> float:
    """Width RMS error over the beads laid while a disturbance acted (all beads if none), a
    bead width in from each end, leaving out what was laid within RECOVERY_S after each of
    its edges: what the flow loop holds once it has recovered. The layer above is left out:
    its beads carry the layer-to-layer height correction over the disturbed spot, which the
    process lays as extra width as well as height (docs/control.md)."""
    errs = []
    span = (edges[0], edges[-1] + RECOVERY_S) if edges else None
    for bead in traj.beads:
        rec = process.beads.get(bead.id)
        if rec is None or len(rec.s) < 2:
            continue
        a = rec.arrays()
        n = min(len(a["s"]), len(a["t"]), len(a["width"]))
        s, t, w = a["s"][:n], a["t"][:n], a["width"][:n]
        if span is not None and (t[-1] < span[0] or t[0] > span[1]):
            continue
        keep = (s >= bead.width_mm) & (s <= s[-1] - bead.width_mm)
        for edge in edges:
            keep &= ~((t >= edge) & (t < edge + RECOVERY_S))
        errs.append(w[keep] - bead.width_mm)
    e = np.concatenate(errs) if errs else np.array([])
    return float(np.sqrt(np.mean(e**2))) if e.size else math.nan


def _score(scenario, closed_loop, traj, process, daemon: CellDaemon, store,
           wall0) -> CellResult:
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
    results = daemon.capture.results if daemon.capture is not None else []
    slices = [r for r in results if r["type"] == "slice"]
    p99 = daemon.feedback.latency_p99_ms()
    return CellResult(
        scenario, closed_loop, slices=len(slices),
        gaps=sum(r["marks"] for r in results if r["type"] == "gap"),
        width_rms_error_mm=float(np.sqrt(np.nanmean(w**2))),
        height_rms_error_mm=float(np.sqrt(np.nanmean(h**2))),
        width_max_abs_error_mm=float(np.nanmax(np.abs(w))),
        faults=dict(daemon.faults.counts), latency_p99_ms=math.nan if p99 is None else p99,
        wall_s=time.monotonic() - wall0, run_db=str(store.path),
        run_id=store.run_id)
