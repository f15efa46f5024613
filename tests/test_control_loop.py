"""The control loop's safety rules against the in-process simulated valve."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.config import load_settings
from cellctl.control.flow import ControllerParams, FlowController
from cellctl.faults import FaultLog
from cellctl.service.control_loop import ControlLoop
from devices.fake_actuator import FakeActuator


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def make(speed=(20.0, 0.0)):
    cfg = load_settings(None, []).actuator
    valve = FakeActuator(cfg)
    faults = FaultLog()
    clock = Clock()
    controller = FlowController(ControllerParams(cfg.min, cfg.max, cfg.safe_value))
    loop = ControlLoop(controller, valve, faults, lambda: speed, clock=clock, refresh_s=0.2)
    return loop, valve, faults, clock


async def run_for(loop: ControlLoop, clock: Clock, seconds: float, slices_every: float | None = None):
    t_end = clock.t + seconds
    next_slice = clock.t + (slices_every or 0.0)
    while clock.t < t_end:
        await loop.step()
        if slices_every is not None and clock.t >= next_slice:
            loop.slice(clock.t - 0.4, 20.0, 8.0)
            next_slice += slices_every
        clock.t += 0.01


async def test_flow_follows_the_bead_and_is_safe_between_beads() -> None:
    loop, valve, faults, clock = make()
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.5, slices_every=0.125)
    assert valve.setpoint == pytest.approx(2.0, abs=0.01)
    loop.bead_end()
    await run_for(loop, clock, 0.3)
    assert valve.setpoint == 0.0 and not faults.counts


async def test_no_slices_while_laying_is_stale_and_goes_safe_until_slices_come_back() -> None:
    loop, valve, faults, clock = make()
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.9)  # 8 marks at 20 mm/s = 1.0 s: not yet
    assert valve.setpoint > 1.0 and not faults.counts
    await run_for(loop, clock, 0.3)
    assert faults.counts == {"CONTROL_STALE": 1}
    assert valve.setpoint == 0.0 and loop.safe_reason == "stale"
    assert loop.controller.corrections[-1].cause == "stale"
    loop.slice(clock.t - 0.4, 20.0, 8.0)
    await run_for(loop, clock, 0.3, slices_every=0.125)
    assert loop.safe_reason is None and valve.setpoint == pytest.approx(2.0, abs=0.05)


async def test_a_lost_robot_link_goes_safe() -> None:
    loop, valve, faults, clock = make()
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.3, slices_every=0.125)
    loop.link_lost()
    await run_for(loop, clock, 0.05)
    assert valve.setpoint == 0.0 and "CONTROL_LINK_LOST" in faults.counts
    loop.link_back()
    await run_for(loop, clock, 0.3, slices_every=0.125)
    assert valve.setpoint > 1.0


async def test_a_failed_write_raises_a_fault_and_tries_the_safe_value() -> None:
    loop, valve, faults, clock = make()
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.2, slices_every=0.125)
    valve.fail_next = "Modbus timeout (test)"
    await run_for(loop, clock, 0.05)
    assert faults.counts.get("ACTUATOR_FAILED") == 1
    assert valve.setpoint == 0.0 and loop.counters.safe_writes >= 1


class HangingValve(FakeActuator):
    """Takes the setpoint request and never answers (the safe value still gets through)."""

    hang = False

    async def write(self, value: float) -> float:
        if self.hang:
            await asyncio.sleep(60.0)
        return await super().write(value)


async def test_a_write_that_is_never_answered_is_a_fault_that_says_so() -> None:
    cfg = load_settings(None, []).actuator
    valve, faults, clock = HangingValve(cfg), FaultLog(), Clock()
    seen = []
    faults.subscribe(seen.append)
    loop = ControlLoop(FlowController(ControllerParams(cfg.min, cfg.max, cfg.safe_value)), valve,
                       faults, lambda: (20.0, 0.0), clock=clock, refresh_s=0.2,
                       write_timeout_s=0.05)
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.1, slices_every=0.05)
    valve.hang = True
    await asyncio.wait_for(loop.step(), 1.0)  # bounded by the write timeout, not the device
    assert faults.counts.get("ACTUATOR_FAILED") == 1
    assert "no answer within control's write timeout of 0.05 s" in seen[-1].detail
    assert valve.setpoint == 0.0 and loop.safe_reason == "actuator"


async def test_stopping_writes_the_safe_value_last() -> None:
    loop, valve, faults, clock = make()
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    loop.clock = __import__("time").monotonic  # real time for run()
    loop._bead_start_t = loop.clock()
    stop = asyncio.Event()
    task = asyncio.create_task(loop.run(stop))
    while loop.counters.ticks < 5:  # on the real clock: however long five ticks take here
        await asyncio.sleep(0.01)
    assert valve.setpoint > 0.5
    stop.set()
    await task
    assert valve.setpoint == 0.0 and loop.counters.ticks >= 5


async def test_every_write_is_bounded_by_the_driver_too() -> None:
    cfg = load_settings(None, []).actuator
    valve = FakeActuator(cfg)
    await valve.connect()
    assert await valve.write(1e9) == cfg.max
    assert await valve.write(-5.0) == cfg.min
    assert await valve.write(float("nan")) == cfg.safe_value


# --- a bead's start: the robot waits for BEAD_GO while the flow comes up (StartGate) --------


def make_gated(speed: list, **gate):
    """A loop whose robot waits after BEAD_START: `speed[0]` is what the poses say now."""
    from cellctl.service.control_loop import StartGate

    cfg = load_settings(None, []).actuator
    valve, faults, clock, sent = FakeActuator(cfg), FaultLog(), Clock(), []
    controller = FlowController(ControllerParams(cfg.min, cfg.max, cfg.safe_value,
                                                 lag_s=0.15, dead_time_s=0.05))
    loop = ControlLoop(controller, valve, faults,
                       lambda: (speed[0], speed[1] if len(speed) > 1 else 0.0), clock=clock,
                       go=lambda bead: sent.append((bead, clock.t)),
                       start_gate=StartGate(**gate))
    return loop, valve, faults, clock, sent


async def test_the_flow_comes_up_with_the_tool_standing_and_go_goes_once_it_reaches_the_nozzle():
    speed = [0.0]  # the robot stands on the bead's first point
    loop, valve, faults, clock, sent = make_gated(speed)
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0, bead_id=7)
    loop.seen()  # the last bead's last mark, measured while this one waits: not this bead's
    q_bead = loop.controller.feedforward(20.0)  # 2.0: the flow the bead is laid with
    await run_for(loop, clock, 0.04)
    assert valve.setpoint > q_bead and not sent  # led (the lag) with the tool still at rest
    while not sent and clock.t < 1.0:
        await run_for(loop, clock, 0.01)
    (bead, t_go), = sent
    assert bead == 7 and 0.1 < t_go < 0.3  # the dead time and the valve's lag, spent standing
    assert loop.controller.flow_at_nozzle(t_go + 0.01) >= 0.9 * q_bead
    assert loop.counters.go_ready == 1 and not faults.counts
    await run_for(loop, clock, 0.1)  # BEAD_GO is out, the poses do not show motion yet: the
    assert valve.setpoint == pytest.approx(q_bead, rel=0.05)  # bead's flow is held
    speed[0] = 20.0  # under way, and no slice: the staleness clock (1.0 s here) runs from
    await run_for(loop, clock, t_go + 0.95 - clock.t)  # BEAD_GO, not from BEAD_START
    assert clock.t > 1.0 and "CONTROL_STALE" not in faults.counts
    await run_for(loop, clock, 0.1)
    assert "CONTROL_STALE" in faults.counts and len(sent) == 1


async def test_go_goes_at_the_latest_max_wait_s_with_a_fault_when_the_flow_cannot_come_up():
    speed = [0.0]
    loop, valve, faults, clock, sent = make_gated(speed, max_wait_s=0.3)
    await valve.connect()
    loop.controller.params = ControllerParams(0.0, 1.0, 0.0, lag_s=0.15,
                                              dead_time_s=0.05)  # at most half the bead's flow
    loop.bead_start(8.0, 2.0, 20.0, bead_id=3)
    await run_for(loop, clock, 0.5)
    assert [b for b, _ in sent] == [3] and sent[0][1] == pytest.approx(0.3, abs=0.011)
    assert loop.counters.go_late == 1 and "CONTROL_START_LATE" in faults.counts


async def test_a_loop_holding_the_safe_value_lets_the_robot_go_at_once():
    speed = [0.0]
    loop, valve, faults, clock, sent = make_gated(speed)
    await valve.connect()
    loop.link_lost()  # the safe value is held: no flow is coming
    loop.bead_start(8.0, 2.0, 20.0, bead_id=4)
    await run_for(loop, clock, 0.02)
    assert [b for b, _ in sent] == [4] and loop.counters.go_safe == 1
    assert valve.setpoint == 0.0


async def test_a_retract_holds_its_level_after_the_bead_end_then_the_safe_value():
    cfg = load_settings(None, ["actuator.min=-1.0"]).actuator  # a device that can suck back
    valve, faults, clock = FakeActuator(cfg), FaultLog(), Clock()
    controller = FlowController(ControllerParams(cfg.min, cfg.max, cfg.safe_value))
    loop = ControlLoop(controller, valve, faults, lambda: (20.0, 0.0), clock=clock,
                       retract=(-0.5, 0.2))
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.5, slices_every=0.125)
    loop.bead_end()
    await run_for(loop, clock, 0.1)
    assert valve.setpoint == -0.5
    await run_for(loop, clock, 0.5)  # then back to the safe value (the model following
    assert valve.setpoint == pytest.approx(cfg.safe_value, abs=0.01)  # pulls the valve there)
    loop.bead_end()  # a retract is cut short by the next bead, and never outlasts a fault
    loop.bead_start(8.0, 2.0, 20.0)
    await run_for(loop, clock, 0.05)
    assert valve.setpoint > 0.0
    loop.bead_end()
    loop.link_lost()
    await run_for(loop, clock, 0.05)
    assert valve.setpoint == 0.0


async def test_the_lead_on_the_speeds_trend_never_goes_past_the_programmed_speed():
    """At the end of a start's ramp the pose fit still reads a large acceleration: v + a *
    dead_time read 3x the bead's speed, and the flow followed it (a bump 3 mm into every
    bead). The tool never goes faster than programmed, so neither does the lead."""
    speed = [0.0, 0.0]
    loop, valve, faults, clock, sent = make_gated(speed)
    await valve.connect()
    loop.bead_start(8.0, 2.0, 20.0, bead_id=1)
    while not sent:
        await run_for(loop, clock, 0.01)
    speed[:] = [19.0, 2000.0]  # nearly there, still "accelerating" in the fit
    await run_for(loop, clock, 0.5)
    assert valve.setpoint == pytest.approx(loop.controller.feedforward(20.0), rel=0.02)
    loop.bead_start(8.0, 2.0, 0.0)  # a bead whose speed nobody gave: the trend leads as ever
    await run_for(loop, clock, 0.5)
    assert valve.setpoint > 1.5 * loop.controller.feedforward(20.0)
