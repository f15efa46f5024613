"""The flow controller (cellctl/control/flow.py) against the process model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.control.flow import ControllerParams, FlowController
from cellctl.physics.process import ProcessSim, clog, drift, step

PARAMS = ControllerParams(u_min=0.0, u_max=6.0, u_safe=0.0, lag_s=0.15, dead_time_s=0.05)
AREA = 8.0  # 6 x 2 mm parabolic
GAIN = AREA * 20.0 / 2.0  # nominal flow 2 bar at 20 mm/s


def run(speed_of_t, seconds: float, process: ProcessSim, controller: FlowController,
        dt: float = 0.002, observe: bool = False, delay_s: float = 0.4):
    """Tick at 100 Hz on the true speed; optionally feed back each 0.125 s the area laid
    `delay_s` ago, as the camera would (no camera here)."""
    t, next_tick, next_obs, u = 0.0, 0.0, delay_s, 0.0
    us, areas, times = [], [], []
    while t < seconds:
        v = speed_of_t(t)
        if t >= next_tick:
            u = controller.tick(t, v, 0.0)
            next_tick += 0.01
        area = process.step(t, dt, u, v, 1, t * 20.0)
        us.append(u)
        areas.append(area)
        times.append(t)
        if observe and t >= next_obs:
            i = int(np.searchsorted(times, t - delay_s))
            controller.on_slice(times[i], speed_of_t(times[i]), areas[i], t)
            next_obs += 0.125
        t += dt
    return np.array(times), np.array(us), np.array(areas)


def fresh() -> FlowController:
    c = FlowController(PARAMS)
    c.start_bead(AREA, 2.0, 20.0)
    return c


def test_feedforward_holds_the_section_through_a_speed_change() -> None:
    """Speed steps 20 -> 40 mm/s: the flow follows, so the area stays within a few per cent
    once the valve has caught up (the lead makes that a fraction of its own lag)."""
    speed = lambda t: 20.0 if t < 1.0 else 40.0  # noqa: E731
    t, u, area = run(speed, 2.0, ProcessSim(GAIN, 0.15, 0.05, aspect=3.0), fresh())
    steady = (t > 0.5) & (t < 1.0)
    assert area[steady] == pytest.approx(AREA, rel=0.01)
    after = t > 1.0 + 0.05 + 0.15  # the transport delay, then one valve lag
    assert area[after] == pytest.approx(AREA, rel=0.05)
    assert u[t > 1.5].mean() == pytest.approx(4.0, rel=0.01)  # twice the flow at twice speed


def test_the_command_is_clamped_and_slew_limited() -> None:
    c = FlowController(ControllerParams(0.5, 3.0, 0.5, slew_per_s=20.0))
    c.start_bead(AREA, 2.0, 20.0)
    us = [c.tick(0.01 * k, 20.0 if k < 50 else 80.0) for k in range(200)]
    assert min(us) >= 0.5 and max(us) <= 3.0
    assert np.all(np.abs(np.diff(us)) <= 20.0 * 0.01 + 1e-12)
    assert us[-1] == 3.0  # 80 mm/s would need 8 bar: held at the bound


def test_a_gain_observation_moves_the_estimate_by_alpha_in_the_log() -> None:
    c = fresh()
    for k in range(100):
        c.tick(0.01 * k, 20.0)
    q = c.flow_at_nozzle(0.5)
    assert c.on_slice(0.45, 20.0, AREA * 0.5, 1.0) is None  # half the area: held, unconfirmed
    assert c.gain_at(1.0) == pytest.approx(GAIN)
    c.on_slice(0.5, 20.0, AREA * 0.5, 1.0)  # the next slice agrees: taken
    observed = 0.5 * AREA * 20.0 / q  # the gain that explains half the area
    assert observed == pytest.approx(0.5 * GAIN, rel=0.01)
    # the error, log(1/2) = -0.69, is beyond the outlier bound 0.5: one step of at most that
    assert math.log(c.gain_at(1.0) / GAIN) == pytest.approx(0.8 * -0.5)
    c.on_slice(0.55, 20.0, AREA * 0.5, 1.0)  # within the bound now: alpha of the error
    rest = math.log(observed / GAIN) - 0.8 * -0.5
    assert math.log(c.gain_at(1.0) / GAIN) == pytest.approx(-0.4 + 0.8 * rest, abs=0.01)
    assert c.corrections[-1].cause == "slice"
    assert c.corrections[-1].gain_observed == pytest.approx(observed)
    assert c.on_slice(-10.0, 20.0, AREA, 1.0) is None  # before the command history
    assert c.on_slice(0.6, 0.0, AREA, 1.0) is None  # no speed: nothing to learn


def test_the_gain_learnt_is_the_processs_and_carries_to_a_bead_with_another_nominal() -> None:
    """G belongs to the material and the nozzle. A bead whose nominal flow implies another G
    (the print program's guess: speed-ramp's arc, 99 against the U's 128) starts from the G
    measured; before anything is measured, a bead's nominal is all there is."""
    c = fresh()
    c.start_bead(AREA, 1.0, 20.0)  # nominal G = AREA * 20 / 1.0
    assert c.gain == pytest.approx(AREA * 20.0)
    c.start_bead(AREA, 2.0, 20.0)  # nothing measured yet: the new nominal
    assert c.gain == pytest.approx(AREA * 10.0)
    for k in range(100):
        c.tick(0.01 * k, 20.0)
    c.on_slice(0.5, 20.0, AREA * 0.9, 1.0)  # the process lays 10 % less than the nominal
    learnt = c.gain_at(1.0)
    assert learnt == pytest.approx(AREA * 10.0 * 0.9 ** 0.8, rel=0.01)
    c.start_bead(0.5 * AREA, 0.4, 15.0)  # another bead, another guess (G = 0.5 AREA * 37.5)
    assert c.gain_at(1.0) == pytest.approx(learnt)
    assert c.feedforward(15.0) == pytest.approx(0.5 * AREA * 15.0 / learnt)


def test_closed_loop_removes_a_drift_and_a_step_without_a_camera() -> None:
    speed = lambda t: 20.0  # noqa: E731
    for dist in (drift(0.3, 0.0, 10.0), step(0.3, 3.0)):
        open_ = run(speed, 10.0, ProcessSim(GAIN, 0.15, 0.05, aspect=3.0,
                                            disturbances=(dist,)), fresh())[2]
        closed = run(speed, 10.0, ProcessSim(GAIN, 0.15, 0.05, aspect=3.0,
                                             disturbances=(dist,)), fresh(), observe=True)[2]
        err_open = np.sqrt(np.mean((open_[500:] / AREA - 1) ** 2))
        err_closed = np.sqrt(np.mean((closed[500:] / AREA - 1) ** 2))
        assert err_closed < err_open / 3, (dist, err_open, err_closed)


def test_a_clog_is_corrected_one_measurement_delay_after_it_strikes_and_clears() -> None:
    """Seen 0.4 s late (the slice is measured 8 mm behind at 20 mm/s), a clog cannot be
    corrected sooner; after that, two slice periods (the first confirms, the step is bounded)
    and the valve's (led) lag."""
    t, u, area = run(lambda t: 20.0, 10.0, ProcessSim(GAIN, 0.15, 0.05, aspect=3.0,
                                                      disturbances=(clog(0.5, 4.0, 2.0),)),
                     fresh(), observe=True)
    for start, end in ((4.0, 6.0), (6.0, 10.0)):
        settled = (t > start + 0.4 + 2 * 0.125 + 0.3) & (t < end)
        assert np.all(np.abs(area[settled] / AREA - 1) < 0.05)
    assert u[(t > 4.9) & (t < 6.0)].mean() == pytest.approx(4.0, rel=0.02)  # twice the flow


def test_safe_records_its_cause() -> None:
    c = fresh()
    for k in range(11):
        c.tick(0.01 * k, 20.0)
    assert c.safe(0.1, "stale") == 0.0
    assert c.corrections[-1].cause == "stale"
    assert c.tick(0.11, 20.0) <= 0.0 + PARAMS.slew_per_s * 0.01 + 1e-12  # from safe, slewed


def test_a_slice_laid_while_the_flow_was_changing_is_not_learnt_from() -> None:
    c = fresh()
    for k in range(100):
        c.tick(0.01 * k, 20.0 if k < 50 else 40.0)  # the flow doubles at 0.5 s
    assert c.on_slice(0.56, 30.0, AREA, 1.0) is None  # mid-transition: skipped
    assert c.on_slice(0.3, 20.0, AREA, 1.0) is not None  # steady: used


def test_one_wild_slice_does_not_move_the_flow() -> None:
    c = fresh()
    for k in range(100):
        c.tick(0.01 * k, 20.0)
    assert c.on_slice(0.4, 20.0, AREA * 3.0, 1.0) is None  # a glint: three times the area
    c.on_slice(0.5, 20.0, AREA, 1.0)  # then a normal slice
    assert c.gain_at(1.0) == pytest.approx(GAIN, rel=0.02)
