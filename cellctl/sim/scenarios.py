"""The simulated cell's scenarios: the job each runs and the process it lays with (its
disturbances). A module of its own, below both the simulated cell (sim/cell.py) and the
process that hosts its peers (sim/cell_process.py), which each take them from here and not
from the other (issue 18: that was a circle)."""

from __future__ import annotations

from pathlib import Path

from cellctl.config.schema import Settings
from cellctl.link.jobs import Job, load_job
from cellctl.link.motion import Trajectory, plan_job
from cellctl.physics.process import ProcessSim, clog, drift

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
CLOG_S = 2.0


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


def scenario_trajectory(scenario: str) -> Trajectory:
    """The job a scenario runs, planned."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}")
    job = (load_job(Path(__file__).resolve().parents[2] / "config/jobs/corners_and_curve.yaml")
           if scenario == "speed-ramp" else cell_job(1.5 if scenario == "underfill" else 0.0))
    return plan_job(job)


def disturbances_for(scenario: str, traj: Trajectory) -> tuple[tuple, tuple[float, ...]]:
    """The process's gain disturbances in a scenario, and the job times at which they step
    (a clog's onset and clearing: the settled score leaves a recovery after each out)."""
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    if scenario == "flow-drift":
        return (drift(0.3, t0, t1 - t0),), ()
    if scenario == "clog":
        t_clog = t0 + (t1 - t0) / 3
        return (clog(0.5, t_clog, CLOG_S),), (t_clog, t_clog + CLOG_S)
    return (), ()


def scenario_process(settings: Settings, scenario: str, traj: Trajectory) -> ProcessSim:
    """The deposition a scenario lays: the job's first bead sets the gain (its target area at
    its speed from its nominal flow), the valve's lag and dead time are the actuator's, and
    the scenario's disturbances act on the gain."""
    from cellctl.sim.closed_loop import target_area

    b0 = traj.beads[0]
    gain = target_area(b0) * b0.speed_mm_s / b0.nominal_flow
    return ProcessSim(gain, settings.actuator.lag_s, settings.actuator.dead_time_s,
                      aspect=b0.width_mm / b0.height_mm,
                      disturbances=disturbances_for(scenario, traj)[0],
                      max_area_mm2=2.0 * target_area(b0))
