"""The control loop's safety rules against the in-process simulated valve."""

from __future__ import annotations

import asyncio

import pytest

from cellctl.config import load_settings
from cellctl.control.flow import ControllerParams, FlowController
from cellctl.control.loop import ControlLoop
from cellctl.faults import FaultLog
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
