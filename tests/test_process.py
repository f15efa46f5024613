"""The deposition process model (cellctl/physics/process.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.physics.process import ProcessSim, clog, drift, step


def test_steady_state_area_is_gain_times_flow_over_speed_with_the_target_aspect() -> None:
    p = ProcessSim(gain=80.0, lag_s=0.1, dead_time_s=0.05, aspect=3.0)
    for k in range(2000):
        area = p.step(k * 0.001, 0.001, 2.0, 20.0, 1, k * 0.02)
    assert area == pytest.approx(80.0 * 2.0 / 20.0, rel=1e-6)
    w, h = p.section(area)
    assert w / h == pytest.approx(3.0) and (2 / 3) * w * h == pytest.approx(area)


def test_lag_and_transport_delay() -> None:
    p = ProcessSim(gain=1.0, lag_s=0.1, dead_time_s=0.05, aspect=3.0)
    areas = [p.step(k * 0.001, 0.001, 1.0, 1.0, 1, k * 0.001) for k in range(400)]
    assert max(areas[:49]) == 0.0  # nothing at the nozzle within the dead time
    # one lag after the dead time: 1 - 1/e of the step (to the step's discretisation)
    assert areas[150] == pytest.approx(1 - math.exp(-1.0), abs=0.01)


def test_height_cap_puts_the_extra_area_into_width() -> None:
    p = ProcessSim(gain=1.0, lag_s=0.0, dead_time_s=0.0, aspect=3.0, max_height_mm=1.5)
    w, h = p.section(8.0)  # uncapped: 6 x 2
    assert h == 1.5 and (2 / 3) * w * h == pytest.approx(8.0)


def test_disturbances() -> None:
    assert drift(0.3, 1.0, 10.0)(6.0) == pytest.approx(0.85)
    assert drift(0.3, 1.0, 10.0)(20.0) == pytest.approx(0.7)
    assert clog(0.5, 2.0, 1.0)(2.5) == 0.5 and clog(0.5, 2.0, 1.0)(3.5) == 1.0
    assert step(0.2, 1.0)(0.5) == 1.0 and step(0.2, 1.0)(1.5) == pytest.approx(1.2)
    p = ProcessSim(gain=2.0, lag_s=0.0, dead_time_s=0.0, aspect=3.0,
                   disturbances=(clog(0.5, 0.0, 1.0), step(0.5, 0.0)))
    assert p.gain_at(0.5) == pytest.approx(2.0 * 0.5 * 1.5)


def test_the_record_is_the_truth_along_the_bead() -> None:
    p = ProcessSim(gain=80.0, lag_s=0.0, dead_time_s=0.0, aspect=3.0)
    for k in range(100):
        p.step(k * 0.01, 0.01, 2.0, 20.0, 7, k * 0.2)
    p.step(1.0, 0.01, 2.0, 0.0, 7, 20.0)  # at rest: nothing laid, nothing recorded
    rec = p.beads[7]
    assert len(rec.s) == 100 and rec.s[-1] == pytest.approx(19.8)
    assert rec.width_at([10.0])[0] == pytest.approx(6.0)


def test_a_bead_beside_a_neighbour_grows_until_it_has_added_its_own_area() -> None:
    """Volume conservation in the scene: where a neighbour already stands, the bead's
    section grows so the material added above what was there is its own area."""
    import numpy as np

    from cellctl.physics.scene import ACROSS_MM, overlap_scale

    x = ACROSS_MM
    assert overlap_scale(np.zeros_like(x), x, 6.0, 2.0) == 1.0  # nothing in the way
    neighbour = 2.0 * np.clip(1 - ((x + 3.0) / 3.0) ** 2, 0, None)  # 3 mm to one side
    k = overlap_scale(neighbour, x, 6.0, 2.0)
    assert 1.0 < k < 4.0
    r = math.sqrt(k)
    sec = 2.0 * r * np.clip(1 - (2 * x / (6.0 * r)) ** 2, 0, None)
    added = np.maximum(sec - neighbour, 0).sum() * (x[1] - x[0])
    assert added == pytest.approx((2 / 3) * 6.0 * 2.0, rel=0.01)
    assert overlap_scale(np.full_like(x, -1.0), x, 6.0, 2.0) == 1.0  # the layer below: lower


def test_the_flow_drift_scenario_lays_beads_far_off_target_open_loop() -> None:
    """The check that the flow-drift scenario's closed-loop bound means something
    (tests/scenarios/flow-drift.yaml): its disturbance, laid at the nominal flow with no
    feedback, puts the beads >= 0.35 mm RMS off (a broken feedback would then fail there).
    The process alone, in the job's time: no real-time cell needed for an open loop."""
    from cellctl.config import load_settings
    from cellctl.sim.cell import laid_errors
    from cellctl.sim.scenarios import scenario_process, scenario_trajectory

    settings = load_settings(None, [])
    traj = scenario_trajectory("flow-drift")
    process = scenario_process(settings, "flow-drift", traj)
    _open_loop(process, traj)
    w, _ = laid_errors(traj, process.beads)
    assert len(process.beads) == 10
    drifted = float(np.sqrt(np.nanmean(w**2)))
    assert drifted >= 0.35
    # and with no disturbance the same open loop lays far closer: it is the drift
    calm = scenario_process(settings, "nominal", traj)
    _open_loop(calm, traj)
    w, _ = laid_errors(traj, calm.beads)
    assert float(np.sqrt(np.nanmean(w**2))) < drifted / 2


def _open_loop(process, traj, dt: float = 0.004, wait_s: float = 0.2) -> None:
    """Each bead at its nominal flow, the robot waiting `wait_s` on its first point while the
    flow comes up (as for BEAD_GO): the valve and the hose on the job's clock, the tool on
    the program's."""
    starts = sorted(float(traj.bead_samples(i)[0][0]) for i in range(len(traj.beads)))
    clock, program, waited = float(traj.t[0]), float(traj.t[0]), 0.0
    while program < float(traj.t[-1]):
        if starts and program >= starts[0] and waited < wait_s:
            program, waited = starts[0], waited + dt  # standing on the start, the flow on
            b = traj.bead_at(program + 1e-6)[0]
        else:
            if starts and waited >= wait_s and program >= starts[0]:
                starts.pop(0)
                waited = 0.0
            program += dt
            b = traj.bead_at(program)[0]
        clock += dt
        process.step_along(traj, program, dt, 0.0 if b is None else traj.beads[b].nominal_flow,
                           clock_t=clock)


def test_the_ends_are_scored_beside_the_windowed_width() -> None:
    """width_start_error_mm / width_end_error_mm: mean |laid - target| over each bead's first
    and last bead width, the part laid_errors' window leaves out (issue 14)."""
    from cellctl.physics.process import BeadRecord
    from cellctl.sim.cell import end_errors, laid_errors
    from cellctl.sim.scenarios import scenario_trajectory

    traj = scenario_trajectory("nominal")
    beads = {}
    for bead in traj.beads:
        s = np.round(np.arange(0.0, 50.0 + 1e-9, 0.1), 6)
        width = np.where(s < 3.0, 3.0, np.where(s > 47.0, 6.5, 6.0))  # narrow start, wide end
        beads[bead.id] = BeadRecord(s=list(s), t=list(s), area=list(width), width=list(width),
                                    height=[2.0] * len(s), setpoint=[1.0] * len(s))
    start, end = end_errors(traj, beads)
    # 0.5 mm samples over [0, 6] and [44, 50]: 6 of 13 off by 3.0 (start) and 0.5 (end)
    assert start == pytest.approx(3.0 * 6 / 13) and end == pytest.approx(0.5 * 6 / 13)
    w, _ = laid_errors(traj, beads)
    assert np.nanmax(np.abs(w)) < 1e-9  # the window, half a bead width in, sees none of it
    beads[traj.beads[0].id].width[35] = 7.0  # at s = 3.5 mm: inside the window
    assert np.nanmax(np.abs(laid_errors(traj, beads)[0])) > 0.5


def test_the_worst_bead_and_the_end_slices_are_scored_against_what_was_laid() -> None:
    """Issue 14's numbers as the summary reports them: the worst |laid - target| / target in
    the scored window, and the ok end slices' measured - laid width."""
    from cellctl.physics.process import BeadRecord
    from cellctl.sim.cell import end_slice_errors, worst_relative_width
    from cellctl.sim.scenarios import scenario_trajectory

    traj = scenario_trajectory("nominal")
    s = np.round(np.arange(0.0, 50.0 + 1e-9, 0.5), 6)
    width = np.full_like(s, 6.0)
    width[s < 3.0] = 9.0  # the start cap: outside the window, not scored
    width[s == 20.0] = 6.9  # +15 % mid-bead
    beads = {b.id: BeadRecord(s=list(s), t=list(s), area=list(width), width=list(width),
                              height=[2.0] * len(s), setpoint=[1.0] * len(s))
             for b in traj.beads[:1]}
    assert worst_relative_width(traj, beads) == pytest.approx(0.15)
    bead = traj.beads[0].id
    slices = [{"bead_id": bead, "s_mm": 5.0, "ok": True, "width_mm": 6.25},  # an end: +0.25
              {"bead_id": bead, "s_mm": 47.5, "ok": True, "width_mm": 5.9},  # an end: -0.1
              {"bead_id": bead, "s_mm": 2.5, "ok": False, "width_mm": 12.0},  # ok: false
              {"bead_id": bead, "s_mm": 25.0, "ok": True, "width_mm": 7.0}]  # mid-bead
    np.testing.assert_allclose(end_slice_errors(traj, beads, slices), [0.25, -0.1])
