"""The simulated cell: the daemon's real parts against fake devices that are real peers, in
real time, closed loop.

- A fake IRC5 streams the job over TCP to the robot link.
- The process simulator lays the bead from the setpoint the fake valve holds. The fake valve
  is a real pymodbus server on loopback, written by the Modbus TCP driver.
- The fake camera renders the laid part.
- The capture pipeline measures it and the control loop corrects the flow.
- Every slice goes to the run database.
- What the process laid goes there too, once the run is over (table `laid`, sim/laid.py).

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

from cellctl.asbuilt.truth import map_vs_truth, truth_layers, write_truth
from cellctl.config.schema import Settings
from cellctl.faults import FaultLog
from cellctl.link.motion import Trajectory, plan_job
from cellctl.log import get_logger
from cellctl.physics.process import BeadRecord
from cellctl.service.daemon import CellDaemon, planned_job
from cellctl.sim.cell_process import CellOutcome, CellPeers
from cellctl.sim.laid import store_laid
from cellctl.sim.scenarios import (
    cell_job,
    disturbances_for,
    scenario_trajectory,
)
from cellctl.store import RunStore

log = get_logger("cellctl.simulate")
RECOVERY_S = 1.0  # the clog target: back within 0.2 mm in <= 1 s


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
    # where the frame-to-valve time goes (Feedback.latency_stages): measured, sent, written
    latency_stages_ms: dict[str, dict[str, float]] = field(default_factory=dict)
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
    # the ends the width scores leave out (issue 14): mean |laid width - target| over each
    # bead's first and last bead width, all beads
    width_start_error_mm: float = math.nan
    width_end_error_mm: float = math.nan
    # the worst bead's largest |laid - target| / target in the scored window (issue 14: 10 %)
    width_worst_relative: float = math.nan
    # measured - laid width of the ok slices within a bead width of an end (issue 14: 0.2 mm)
    end_slice_errors_mm: np.ndarray = field(default_factory=lambda: np.array([]))
    # poses the EGM stream put into the buffer (robot.egm.enabled; None: off)
    egm_poses: int | None = None
    # per layer, the as-built map against the true surface (asbuilt/truth.py)
    map_vs_truth: dict[int, dict[str, float]] = field(default_factory=dict)
    fusion_ms_p50: float = math.nan  # per frame fused into the map
    fusion_ms_p99: float = math.nan
    fusion_skipped: int = 0  # frames a busy fusion worker skipped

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
                "width_rms_settled_mm": r(self.width_rms_settled_mm),
                "width_start_error_mm": r(self.width_start_error_mm),
                "width_end_error_mm": r(self.width_end_error_mm),
                "width_worst_pct": r(100.0 * self.width_worst_relative),
                "end_slices_ok": int(self.end_slice_errors_mm.size),
                "end_slices_over_0_2_mm": int(np.sum(np.abs(self.end_slice_errors_mm) > 0.2)),
                "end_slice_max_abs_mm": (r(float(np.max(np.abs(self.end_slice_errors_mm))))
                                         if self.end_slice_errors_mm.size else None),
                "egm_poses": self.egm_poses,
                "fusion_ms_p50": r(self.fusion_ms_p50), "fusion_ms_p99": r(self.fusion_ms_p99),
                "fusion_skipped": self.fusion_skipped, "latency_stages_ms": self.latency_stages_ms,
                "map_vs_truth": {str(k): {n: r(v) for n, v in d.items()}
                                 for k, d in self.map_vs_truth.items()}}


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


def end_errors(traj: Trajectory, beads: dict[int, BeadRecord]) -> tuple[float, float]:
    """Mean |laid width - target| over the first and over the last bead width of every bead
    laid, every 0.5 mm: what `laid_errors`' window leaves out (NaN: nothing laid)."""
    starts, ends = [], []
    for bead in traj.beads:
        rec = beads.get(bead.id)
        if rec is None or len(rec.s) < 2:
            continue
        length, w = rec.s[-1], bead.width_mm
        s = np.arange(0.0, length + 1e-9, 0.5)
        err = np.abs(rec.width_at(s) - w)
        starts.append(err[s <= w])
        ends.append(err[s >= length - w])
    def mean(parts: list[np.ndarray]) -> float:
        return float(np.mean(np.concatenate(parts))) if parts else math.nan

    return mean(starts), mean(ends)


def _scored(traj: Trajectory, beads: dict[int, BeadRecord]):
    """(bead, its record, the arc lengths scored) for every bead laid: every 0.5 mm from half
    a bead width after its start to half a bead width before its end, the whole bead but its
    end caps, whose rounded blobs no target describes (issue 14)."""
    for bead in traj.beads:
        rec = beads.get(bead.id)
        if rec is None or len(rec.s) < 2:
            continue
        yield bead, rec, np.arange(0.5 * bead.width_mm,
                                   rec.s[-1] - 0.5 * bead.width_mm + 1e-9, 0.5)


def laid_errors(traj: Trajectory, beads: dict[int, BeadRecord]) -> tuple[np.ndarray, np.ndarray]:
    """Laid width and height minus the job's targets over `_scored`'s window (NaN where
    nothing was laid)."""
    errs_w, errs_h = [], []
    for bead, rec, s in _scored(traj, beads):
        errs_w.append(rec.width_at(s) - bead.width_mm)
        errs_h.append(rec.height_at(s) - bead.height_mm)
    w = np.concatenate(errs_w) if errs_w else np.array([np.nan])
    h = np.concatenate(errs_h) if errs_h else np.array([np.nan])
    return w, h


def worst_relative_width(traj: Trajectory, beads: dict[int, BeadRecord]) -> float:
    """The largest |laid width - target| / target over `_scored`'s window, any bead: issue
    14's "every bead within +-10 % from 0.5 w to 0.5 w" (NaN: nothing laid)."""
    worst = [float(np.max(np.abs(rec.width_at(s) - bead.width_mm))) / bead.width_mm
             for bead, rec, s in _scored(traj, beads) if len(s)]
    return max(worst) if worst else math.nan


def end_slice_errors(traj: Trajectory, beads: dict[int, BeadRecord],
                     slices: list[dict[str, Any]]) -> np.ndarray:
    """Measured minus laid width of every slice reported ok within a bead width of either
    end of what was laid: issue 14's "within 0.2 mm of the laid width there, or ok: false".
    Laid: what is there (`BeadRecord.footprint_at`), a start blob's cap included."""
    width = {b.id: b.width_mm for b in traj.beads}
    out = []
    for r in slices:
        rec = beads.get(r["bead_id"])
        if not r["ok"] or rec is None or len(rec.s) < 2 or r["width_mm"] is None:
            continue
        s, w = float(r["s_mm"]), width[r["bead_id"]]
        if s <= w or s >= rec.s[-1] - w:
            out.append(float(r["width_mm"]) - float(rec.footprint_at(np.array([s]))[0][0]))
    return np.array(out)


async def simulate(settings: Settings, scenario: str, *, closed_loop: bool = True,
                   db_path: str | Path | None = None, progress=None,
                   time_scale: float = 1.0, peer_cpus: set[int] | None = None,
                   truth_dir: str | Path | None = None) -> CellResult:
    """Run one scenario through the simulated cell; returns the summary's numbers.
    `time_scale` > 1 runs it faster than real time (`scaled_for`).

    The daemon runs here; the robot, the valve, the process and the camera run in a process
    of their own (sim/cell_process.py), as other machines do in a real cell, on `peer_cpus`
    if given (benchmarks/daemon_latency.py leaves the daemon a core)."""
    wall0 = time.monotonic()
    traj = scenario_trajectory(scenario)
    # the daemon's plan: the job the fake IRC5 runs (control.plan_ahead), unless the
    # configuration names another (control.plan_job: a plan that is off); a bad file raises
    # ConfigError here, before anything starts
    plan = planned_job(settings.control.plan_job) or traj
    # the part as designed (the as-built maps' plan): underfill's robot lays a bead off the
    # pitch the part was designed with
    design = (planned_job(settings.asbuilt.design_job, "asbuilt.design_job")
              or (plan_job(cell_job(0.0)) if scenario == "underfill" else plan))
    if not 0.25 <= time_scale <= 4.0:
        raise ValueError(f"time_scale {time_scale:g} is outside 0.25..4 (at more than 4x the "
                         f"camera sees too few frames per mark)")
    if not closed_loop:
        settings = settings.model_copy(update={
            "control": settings.control.model_copy(update={"enabled": False})})
    # the valve: a real Modbus TCP server on loopback, written through the real driver; the
    # camera renders in a worker process of the cell's, as a real one does in the device
    cam = settings.camera
    settings = settings.model_copy(update={
        "camera": cam.model_copy(update={"fake": cam.fake.model_copy(update={
            "render_process": True})}),
        "actuator": settings.actuator.model_copy(update={"driver": "modbus-tcp",
                                                          "host": "127.0.0.1"})})
    peers = CellPeers(settings, scenario, time_scale=time_scale, cpus=peer_cpus)
    try:
        daemon, store, outcome = await _run_cell(settings, scenario, plan, peers, db_path,
                                                 progress, time_scale, design)
    finally:
        peers.close()
    store_laid(store.path, store.run_id, traj.beads, outcome.beads)  # the truth, stored
    maps = daemon.capture.maps if daemon.capture is not None else {}
    truth = truth_layers(traj, outcome.beads, maps) if maps or truth_dir is not None else {}
    if truth_dir is not None:
        write_truth(truth_dir, truth)
    result = _score(scenario, closed_loop, traj, outcome.beads, daemon, store, wall0)
    result.safe_while_laying_s = outcome.safe_while_laying_s
    result.width_rms_settled_mm = _settled_rms(traj, outcome.beads,
                                               disturbances_for(scenario, traj)[1])
    result.width_start_error_mm, result.width_end_error_mm = end_errors(traj, outcome.beads)
    result.width_worst_relative = worst_relative_width(traj, outcome.beads)
    slices = [r for r in (daemon.capture.results if daemon.capture is not None else [])
              if r["type"] == "slice"]
    result.end_slice_errors_mm = end_slice_errors(traj, outcome.beads, slices)
    result.map_vs_truth = map_vs_truth(maps, truth)
    fused = daemon.capture.fusion if daemon.capture is not None else None
    if fused is not None and fused.ms:
        result.fusion_ms_p50, result.fusion_ms_p99 = (
            float(v) for v in np.percentile(np.asarray(fused.ms), [50, 99]))
        result.fusion_skipped = int(fused.snapshot()["skipped"])
    return result


async def _run_cell(settings: Settings, scenario: str, plan: Trajectory, peers: CellPeers,
                    db_path, progress, time_scale: float, design: Trajectory | None = None
                    ) -> tuple[CellDaemon, RunStore, CellOutcome]:
    """The daemon against the cell's process, from start-up to the cell's outcome; `plan`
    is the job the daemon is told the robot runs."""
    from devices.modbus import ModbusActuator

    await peers.start()
    assert peers.camera is not None and peers.valve_port is not None
    actuator = ModbusActuator(settings.actuator.model_copy(update={"port": peers.valve_port}))
    store = RunStore(db_path or settings.store.path, cell=settings.cell.name,
                     settings=settings.model_dump(mode="json", by_alias=True),
                     durable=settings.store.durable, note=f"cellctl simulate {scenario}")
    daemon = CellDaemon(scaled_for(settings, time_scale), camera=peers.camera,
                        actuator=actuator, store=store, faults=FaultLog(), robot_port=0,
                        keep_results=True,  # each bead's speed: its BEAD_START's
                        plan=plan, design=design)
    await daemon.start()  # a StartupError: the caller closes the cell
    peers.start_robot(daemon.link.port, daemon.egm.port if daemon.egm is not None else None)
    stop = asyncio.Event()
    daemon_run = asyncio.create_task(daemon.run(stop), name="daemon")
    try:
        while not peers.robot_done():
            await asyncio.sleep(0.25)
            if progress is not None:
                progress(peers.progress)
        await asyncio.sleep(0.5)  # the last marks after the job's end
    finally:
        stop.set()
        with contextlib.suppress(asyncio.CancelledError):
            await daemon_run
        await daemon.shutdown()
    return daemon, store, await peers.finish()


def _settled_rms(traj: Trajectory, beads: dict[int, BeadRecord],
                 edges: tuple[float, ...]) -> float:
    """Width RMS error over `_scored`'s window of the beads laid while a disturbance acted (all
    beads if none), leaving out what was laid within RECOVERY_S after each of its edges: what
    the flow loop holds once it has recovered. The layer above is left out: its beads carry
    the layer-to-layer height correction over the disturbed spot, which the process lays as
    extra width as well as height (docs/control.md)."""
    errs = []
    span = (edges[0], edges[-1] + RECOVERY_S) if edges else None
    for bead, rec, s in _scored(traj, beads):
        if span is not None and (rec.t[-1] < span[0] or rec.t[0] > span[1]):
            continue
        t = rec.time_at(s)
        keep = np.ones(len(s), bool)
        for edge in edges:
            keep &= ~((t >= edge) & (t < edge + RECOVERY_S))
        errs.append(rec.width_at(s[keep]) - bead.width_mm)
    e = np.concatenate(errs) if errs else np.array([])
    return float(np.sqrt(np.mean(e**2))) if e.size else math.nan


def _score(scenario: str, closed_loop: bool, traj: Trajectory, beads: dict[int, BeadRecord],
           daemon: CellDaemon, store: RunStore, wall0: float) -> CellResult:
    w, h = laid_errors(traj, beads)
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
        latency_stages_ms=daemon.feedback.latency_stages(),
        wall_s=time.monotonic() - wall0, run_db=str(store.path),
        run_id=store.run_id, egm_poses=daemon.egm.metrics.poses if daemon.egm else None)
