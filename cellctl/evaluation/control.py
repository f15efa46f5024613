"""The flow controller in the closed-loop simulation (cellctl/sim/closed_loop.py): the
process lays the bead, the fake camera renders it, the real capture pipeline and profiler
measure it, the controller corrects the flow.

Scenarios (issue 5), on a 200 mm straight bead of 6 x 2 mm at 20 mm/s (10 s) with the default
capture window (the first slice of new material is measured 8 mm, 0.4 s, behind the nozzle):
- drift: the process gain falls 30 % linearly over the bead;
- clog: the gain halves for 2 s in the middle of the bead.
Each is run open loop (feedforward only) and closed loop; the truth is the laid width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.config import load_settings
from cellctl.link.jobs import Job
from cellctl.link.motion import plan_job
from cellctl.physics.process import ProcessSim, clog, drift
from cellctl.sim.closed_loop import recovery_time, run_closed_loop, width_errors

SPEED, WIDTH, HEIGHT, FLOW = 20.0, 6.0, 2.0, 2.0
GAIN = (2.0 / 3.0) * WIDTH * HEIGHT * SPEED / FLOW  # the job's nominal flow is right at t = 0
CLOG_AT_S, CLOG_FOR_S = 4.0, 2.0
SETTLE_MM = 20.0


def bead_job(length_mm: float = 200.0) -> Job:
    return Job.model_validate({
        "name": "control", "speed_mm_s": SPEED, "width_mm": WIDTH, "nominal_flow": FLOW,
        "acceleration_mm_s2": 1000.0,
        "layers": [{"height_mm": HEIGHT, "beads": [{"id": 1, "points": [[0, 0], [0, length_mm]]}]}]})


@dataclass(frozen=True)
class ScenarioResult:
    scenario: str
    closed_loop: bool
    rms_mm: float
    max_abs_mm: float
    recovery_onset_s: float | None = None
    recovery_clear_s: float | None = None
    slices: int = 0
    measured_minus_true_mm: float = 0.0


def run_scenario(scenario: str, closed_loop: bool, *, fps: float = 60.0) -> ScenarioResult:
    traj = plan_job(bead_job())
    t0 = next(e.t for e in traj.events if e.kind == "bead_start")
    t1 = next(e.t for e in traj.events if e.kind == "bead_end")
    disturbance = (drift(0.3, t0, t1 - t0) if scenario == "drift"
                   else clog(0.5, t0 + CLOG_AT_S, CLOG_FOR_S))
    process = ProcessSim(GAIN, 0.15, 0.05, aspect=WIDTH / HEIGHT, disturbances=(disturbance,))
    settings = load_settings(None, [f"camera.fps={fps}", "logging.level=error"])
    result = run_closed_loop(traj, settings, process, feedback=closed_loop)
    errors = width_errors(result, traj, settle_mm=SETTLE_MM, end_mm=10.0)
    measured = [s for s in result.slices if s["ok"] and s["s_mm"] > SETTLE_MM]
    rec = process.beads[1]
    bias = float(np.mean([s["width_mm"] - rec.width_at(np.array([s["s_mm"]]))[0]
                          for s in measured])) if measured else float("nan")
    onset = clear = None
    if scenario == "clog":
        bead = traj.beads[0]
        onset = recovery_time(result, bead, t0 + CLOG_AT_S, 0.2, window_s=CLOG_FOR_S - 0.05)
        clear = recovery_time(result, bead, t0 + CLOG_AT_S + CLOG_FOR_S, 0.2, window_s=2.0)
    return ScenarioResult(scenario, closed_loop, float(np.sqrt(np.mean(errors**2))),
                          float(np.abs(errors).max()), onset, clear, len(result.slices), bias)


# --- layer to layer: a warped build plate, three layers (Borish et al.'s -100 % / +50 %) ---

WALL_MM = 120.0
DIP = (30.0, 50.0, -2.0)  # y from, y to, plate height: -100 % of a 2 mm layer
BUMP = (70.0, 90.0, 1.0)  # +50 %


def wall_job(layers: int = 3) -> Job:
    """One bead per layer, back and forth along y: a thin wall."""
    beads = [{"id": i + 1, "points": [[0, 0], [0, WALL_MM]] if i % 2 == 0 else
              [[0, WALL_MM], [0, 0]]} for i in range(layers)]
    return Job.model_validate({
        "name": "wall", "speed_mm_s": SPEED, "width_mm": WIDTH, "nominal_flow": FLOW,
        "acceleration_mm_s2": 1000.0,
        "layers": [{"height_mm": HEIGHT, "beads": [b]} for b in beads]})


def warped_plate(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    z = np.zeros_like(x)
    for lo, hi, dz in (DIP, BUMP):
        z = np.where((y > lo) & (y < hi), dz, z)
    return z.astype(np.float32)


@dataclass(frozen=True)
class LayerResult:
    layer: int  # 1-based
    region: str  # "dip", "bump", "flat"
    mean_mm: float
    rms_mm: float
    max_abs_mm: float


def run_layers(correct: bool, *, fps: float = 30.0) -> list[LayerResult]:
    """Top error per layer over the plate's dip, its bump and a flat stretch, with or without
    the layer-to-layer correction (the flow loop runs in both). Regions are the defects less
    4 mm at each edge (the slices are 2.5 mm apart: an edge is a step no slice resolves)."""
    from cellctl.control.geometry import GeometryCorrection
    from cellctl.sim.closed_loop import top_errors

    traj = plan_job(wall_job())
    process = ProcessSim(GAIN, 0.15, 0.05, aspect=WIDTH / HEIGHT)
    settings = load_settings(None, [f"camera.fps={fps}", "logging.level=error"])
    result = run_closed_loop(traj, settings, process, substrate=warped_plate,
                             geometry=GeometryCorrection() if correct else None)
    out = []
    regions = {"dip": (DIP[0] + 4, DIP[1] - 4), "bump": (BUMP[0] + 4, BUMP[1] - 4),
               "flat": (12.0, 25.0)}
    for layer in range(3):
        for name, (y0, y1) in regions.items():
            s0, s1 = (y0, y1) if layer % 2 == 0 else (WALL_MM - y1, WALL_MM - y0)
            e = top_errors(result, traj, layer, s0, s1)
            out.append(LayerResult(layer + 1, name, float(e.mean()),
                                   float(np.sqrt(np.mean(e**2))), float(np.abs(e).max())))
    return out


# --- fill beside the neighbour: parallel beads with a pitch error ----------------------------

PITCH = 5.0
ROW_MM = 40.0


def row_job(xs: list[float]) -> Job:
    """Parallel beads along y at the given x, all laid the same way."""
    return Job.model_validate({
        "name": "row", "speed_mm_s": SPEED, "width_mm": WIDTH, "nominal_flow": FLOW,
        "acceleration_mm_s2": 1000.0, "travel_speed_mm_s": 200.0,
        "layers": [{"height_mm": HEIGHT, "beads": [
            {"id": i + 1, "points": [[x, 0.0], [x, ROW_MM]]} for i, x in enumerate(xs)]}]})


@dataclass(frozen=True)
class PairResult:
    pair: tuple[int, int]  # bead ids (earlier, later)
    pitch_mm: float
    groove_mm: float  # median groove height between them over the middle of the row


def grooves(scene, xs: list[float], ids: list[int]) -> list[PairResult]:
    """The laid surface's groove between each pair of neighbours, from the final height map."""
    hm = scene.height_map
    out = []
    for k in range(1, len(xs)):
        lo, hi = sorted((xs[k - 1], xs[k]))
        x = np.linspace(lo, hi, 200)
        g = [float(np.nanmin(hm.z_at(x, np.full_like(x, y))))
             for y in np.linspace(0.3 * ROW_MM, 0.7 * ROW_MM, 9)]
        out.append(PairResult((ids[k - 1], ids[k]), hi - lo, float(np.median(g))))
    return out


def run_fill(case: str, correct: bool, *, fps: float = 30.0, own_area: bool = False,
             standoff_mm: float = math.inf):
    """'under': the third bead is laid 1.5 mm too far out (a gap); 'over': 2 mm too close.
    `correct`: with the fill correction (control.fill_correction). `standoff_mm`: the nozzle
    caps the bead's height there (more material then makes it wider, not taller)."""
    from cellctl.control.geometry import geometry_correction

    shift = 1.5 if case == "under" else -2.0
    xs = [0.0, PITCH, 2 * PITCH + shift, 3 * PITCH + shift, 4 * PITCH + shift,
          5 * PITCH + shift]
    traj = plan_job(row_job(xs))
    process = ProcessSim(GAIN, 0.15, 0.05, aspect=WIDTH / HEIGHT, max_height_mm=standoff_mm)
    settings = load_settings(None, [f"camera.fps={fps}", "logging.level=error",
                                    f"control.own_area={str(own_area).lower()}",
                                    f"control.fill_correction={str(correct).lower()}"])
    geometry = geometry_correction(settings)
    result = run_closed_loop(traj, settings, process, geometry=geometry)
    return grooves(result.scene, xs, [b.id for b in traj.beads]), result
