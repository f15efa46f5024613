"""The whole loop in simulation: process -> fake camera -> pipeline and profiler ->
controller (cellctl/sim/closed_loop.py). The figures are benchmarks/flow_control.py's; this
checks that the loop closes at all, on a short bead."""

from __future__ import annotations

import numpy as np

from cellctl.config import load_settings
from cellctl.evaluation.control import GAIN, bead_job
from cellctl.link.motion import plan_job
from cellctl.physics.process import ProcessSim, step
from cellctl.sim.closed_loop import run_closed_loop, width_errors


def test_feedback_through_the_camera_removes_a_viscosity_step() -> None:
    traj = plan_job(bead_job(length_mm=80.0))
    t0 = next(e.t for e in traj.events if e.kind == "bead_start")
    settings = load_settings(None, ["camera.fps=30", "logging.level=error"])
    rms = {}
    for feedback in (False, True):
        process = ProcessSim(GAIN, 0.15, 0.05, aspect=3.0, disturbances=(step(-0.3, t0 + 1.0),))
        result = run_closed_loop(traj, settings, process, feedback=feedback)
        assert result.gaps == [] and len(result.slices) == 33
        errors = width_errors(result, traj, settle_mm=50.0, end_mm=5.0)  # well after the step
        rms[feedback] = float(np.sqrt(np.mean(errors**2)))
        if feedback:
            assert result.controller.corrections
    assert rms[False] > 0.5  # 30 % less flow: the bead 16 % narrow
    assert rms[True] < 0.1
