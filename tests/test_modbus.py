"""ModbusActuator against the fake valve (a real pymodbus server) over loopback, the value <->
counts helpers, `cellctl valve` and `cellctl fake valve`, the example configurations, and a
contract test against a real device (CELLCTL_MODBUS_DEVICE=HOST:PORT)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

import pytest
import yaml
from ports import free_port

from cellctl.cli import main as cli
from cellctl.config import load_settings
from cellctl.config.schema import ActuatorSection
from devices.actuator import ActuatorError, ActuatorTimeout, FlowActuator
from devices.factory import make_actuator
from devices.fake_valve import FakeValve, PtyPair, parse_fault
from devices.modbus import (
    ModbusActuator,
    counts_to_raw,
    counts_to_value,
    raw_to_counts,
    value_to_counts,
)

ROOT = Path(__file__).resolve().parent.parent
FAST = ["actuator.driver=modbus-tcp", "actuator.timeout_s=0.05", "actuator.retries=1"]


def section(*overrides: str) -> ActuatorSection:
    return load_settings(None, [*FAST, *(f"actuator.{o}" for o in overrides)]).actuator


@asynccontextmanager
async def pair(*overrides: str, valve_cfg: ActuatorSection | None = None
               ) -> AsyncIterator[tuple[FakeValve, ModbusActuator]]:
    """A fake valve on a free loopback port and a connected driver; both closed after, and
    nothing either started may be left running."""
    before = asyncio.all_tasks()
    cfg = section(*overrides)
    valve = FakeValve(valve_cfg or cfg, port=0)
    await valve.start()
    actuator = ModbusActuator(cfg.model_copy(update={"port": valve.port}))
    try:
        await actuator.connect()
        yield valve, actuator
    finally:
        await actuator.close()
        await valve.close()
        await asyncio.sleep(0)
        assert asyncio.all_tasks() - before == set(), "a task outlived the test"


async def eventually(predicate, seconds: float = 5.0) -> bool:
    """Poll until true (a generous deadline for a busy machine, not a timing assertion)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while not predicate():
        if loop.time() > end:
            return False
        await asyncio.sleep(0.01)
    return True


# ---------------------------------------------------------------- value <-> counts (pure)

def test_counts_clamp_round_and_nan_is_safe():
    cfg = section("min=0.5", "max=6.0", "safe_value=1.0")
    assert value_to_counts(2.5, cfg) == 2500
    assert value_to_counts(2.5004, cfg) == 2500
    assert value_to_counts(2.5006, cfg) == 2501
    assert value_to_counts(99.0, cfg) == 6000
    assert value_to_counts(-3.0, cfg) == 500
    assert value_to_counts(math.inf, cfg) == 6000
    assert value_to_counts(math.nan, cfg) == 1000
    assert counts_to_value(2501, cfg) == pytest.approx(2.501)


def test_rounding_never_leaves_the_range():
    # 0.5 bar at 3 counts/bar is 1.5 counts: rounding up would give 0.667 bar > max
    cfg = section("counts_per_unit=3.0", "min=0.0", "max=0.5")
    counts = value_to_counts(0.5, cfg)
    assert counts == 1 and counts_to_value(counts, cfg) <= 0.5
    low = section("counts_per_unit=3.0", "min=0.5", "max=2.0", "safe_value=0.5")
    assert counts_to_value(value_to_counts(0.5, low), low) >= 0.5


def test_offset_and_negative_scale():
    cfg = section("counts_per_unit=-100.0", "offset_counts=1000.0", "min=0.0", "max=10.0")
    assert value_to_counts(2.0, cfg) == 800
    assert counts_to_value(800, cfg) == pytest.approx(2.0)
    assert counts_to_value(value_to_counts(10.0, cfg), cfg) == pytest.approx(10.0)


def test_twos_complement():
    assert counts_to_raw(-1, True) == 0xFFFF
    assert counts_to_raw(-32768, True) == 0x8000
    assert counts_to_raw(32767, True) == 0x7FFF
    assert raw_to_counts(0xFFFF, True) == -1 and raw_to_counts(0xFFFF, False) == 0xFFFF
    for counts in (-32768, -2500, 0, 1, 32767):
        assert raw_to_counts(counts_to_raw(counts, True), True) == counts
    with pytest.raises(ValueError, match="16-bit"):
        counts_to_raw(-1, False)
    with pytest.raises(ValueError, match="16-bit"):
        counts_to_raw(40000, True)


def test_driver_refuses_a_heartbeat_on_the_setpoint_register():
    with pytest.raises(ActuatorError, match="heartbeat_register"):
        ModbusActuator(section("heartbeat_register=0"))


def test_factory_and_protocol():
    actuator = make_actuator(section())
    assert isinstance(actuator, ModbusActuator) and isinstance(actuator, FlowActuator)
    info = actuator.info
    assert (info.driver, info.readback, info.resolution) == ("modbus-tcp", True, 0.001)
    assert info.address == "127.0.0.1:5020 unit 1 register 0"


def test_fault_parsing():
    f = parse_fault("exception:code=2,after=10,times=3,register=0")
    assert (f.kind, f.code, f.after, f.times, f.register) == ("exception", 2, 10, 3, 0)
    assert parse_fault("delay:delay_s=0.25").delay_s == 0.25
    for bad in ("melt", "exception:code=99", "delay:delay_s=-1", "silent:after", "drop:when=1"):
        with pytest.raises(ValueError):
            parse_fault(bad)


# ---------------------------------------------------------------- contract, over loopback

async def test_write_and_read_back():
    async with pair() as (valve, actuator):
        assert await actuator.write(2.5) == 2.5
        assert valve.setpoint_counts == 2500 and valve.writes[-1] == (0, 2500)
        assert await actuator.read() == 2.5
        valve.holding[0] = 1234  # the device changed it (local mode, a panel): read tells
        assert await actuator.read() == pytest.approx(1.234)


async def test_clamped_in_the_driver():
    async with pair("safe_value=0.5") as (valve, actuator):
        assert await actuator.write(99.0) == 6.0
        assert valve.setpoint_counts == 6000
        assert await actuator.write(-1.0) == 0.0
        assert valve.setpoint_counts == 0
        assert await actuator.write(math.nan) == 0.5
        assert valve.setpoint_counts == 500


async def test_quantised_to_one_count():
    async with pair("counts_per_unit=100.0") as (valve, actuator):
        assert actuator.info.resolution == pytest.approx(0.01)
        assert await actuator.write(2.344) == pytest.approx(2.34)
        assert valve.setpoint_counts == 234
        assert await actuator.write(2.346) == pytest.approx(2.35)
        assert valve.setpoint_counts == 235
        assert await actuator.read() == pytest.approx(2.35)


async def test_signed_register():
    async with pair("signed=true", "min=-5.0", "max=5.0") as (valve, actuator):
        assert await actuator.write(-2.5) == -2.5
        assert valve.holding[0] == 0x10000 - 2500 and valve.setpoint_counts == -2500
        assert await actuator.read() == -2.5
        assert await actuator.write(-99.0) == -5.0
        assert valve.holding[0] == 0x10000 - 5000


async def test_go_safe_writes_the_safe_value():
    async with pair("safe_value=1.5") as (valve, actuator):
        await actuator.write(4.0)
        await actuator.go_safe()
        assert valve.setpoint == 1.5 and valve.writes[-1] == (0, 1500)


async def test_close_writes_nothing_and_twice_is_fine():
    async with pair() as (valve, actuator):
        await actuator.write(3.0)
        seen = valve.requests
        await actuator.close()
        await actuator.close()
        assert valve.requests == seen and valve.setpoint == 3.0
        with pytest.raises(ActuatorError, match="not connected"):
            await actuator.write(1.0)


async def test_retries_then_timeout_on_a_silent_device():
    async with pair("retries=2") as (valve, actuator):
        await actuator.write(1.0)
        valve.inject("silent")
        with pytest.raises(ActuatorTimeout) as err:
            await actuator.write(2.0)
        message = str(err.value)
        assert "127.0.0.1:" in message and "register 0" in message and "0.05 s" in message
        assert "3 attempts" in message
        assert valve.requests == 1 + 3  # the first write, then 1 + 2 retries
        assert valve.setpoint == 1.0  # lost requests change nothing
        valve.clear_faults()
        assert await actuator.write(2.0) == 2.0  # the link survived the silence


async def test_one_lost_request_is_retried():
    async with pair("retries=1") as (valve, actuator):
        valve.inject("silent", times=1)
        assert await actuator.write(2.0) == 2.0
        assert valve.requests == 2 and valve.writes == [(0, 2000)]


async def test_no_retries_means_one_attempt():
    async with pair("retries=0") as (valve, actuator):
        valve.inject("silent", times=1)
        with pytest.raises(ActuatorTimeout, match="1 attempt\\)"):
            await actuator.read()
        assert valve.requests == 1


async def test_exception_code_is_an_actuator_error_not_retried():
    async with pair("retries=2") as (valve, actuator):
        valve.inject("exception", code=3)
        with pytest.raises(ActuatorError) as err:
            await actuator.write(2.0)
        assert not isinstance(err.value, ActuatorTimeout)
        assert "0x03" in str(err.value) and "ILLEGAL DATA VALUE" in str(err.value)
        assert valve.requests == 1


async def test_busy_is_retried():
    async with pair("retries=1") as (valve, actuator):
        valve.inject("exception", code=6, times=1)
        assert await actuator.write(2.0) == 2.0
        assert valve.requests == 2


async def test_wrong_register_names_the_check():
    valve_cfg = section()  # the device has register 0 only
    async with pair("register=7", valve_cfg=valve_cfg) as (_valve, actuator):
        with pytest.raises(ActuatorError, match="0x02.*ILLEGAL DATA ADDRESS.*register"):
            await actuator.write(1.0)


async def test_wrong_unit_id_names_the_check():
    async with pair("unit_id=9", valve_cfg=section()) as (_valve, actuator):
        with pytest.raises(ActuatorError, match="0x0b.*unit_id"):
            await actuator.read()


async def test_late_answers_are_not_taken_for_the_next_request():
    async with pair("retries=0") as (valve, actuator):
        valve.inject("delay", delay_s=0.2, times=1)
        with pytest.raises(ActuatorTimeout):
            await actuator.write(5.0)
        assert await actuator.write(1.0) == 1.0
        assert await eventually(lambda: (0, 5000) in valve.writes)  # the late one lands...
        valve.holding[0] = 1000
        assert await actuator.read() == 1.0  # ...but its reply is not read as this one's


async def test_drop_fails_the_call_and_the_next_reconnects():
    async with pair() as (valve, actuator):
        await actuator.write(1.0)
        valve.inject("drop", times=1)
        with pytest.raises(ActuatorError) as err:
            await actuator.write(2.0)
        assert not isinstance(err.value, ActuatorTimeout)
        # failed when the link went down (fast), not at the timeout
        assert "dropped during the setpoint write" in str(err.value)
        assert "(the device closed it" in str(err.value)
        assert "next call reconnects" in str(err.value)
        assert valve.setpoint == 1.0
        assert await actuator.write(3.0) == 3.0
        assert valve.setpoint == 3.0


async def test_reconnects_after_a_drop_between_calls():
    async with pair() as (valve, actuator):
        await actuator.write(1.0)
        valve.drop_connections()
        assert await eventually(lambda: not valve._server.active_connections)
        assert await actuator.write(4.0) == 4.0 and valve.setpoint == 4.0


async def test_ignored_write_shows_in_the_read_back():
    async with pair() as (valve, actuator):
        await actuator.write(1.0)
        valve.inject("ignore", times=1)
        assert await actuator.write(2.0) == 2.0  # acknowledged...
        assert await actuator.read() == 1.0  # ...not applied


async def test_heartbeat_holds_off_the_watchdog_and_stopping_it_trips():
    async with pair("heartbeat_register=10", "heartbeat_s=0.1") as (valve, actuator):
        await actuator.write(2.0)
        assert await eventually(lambda: actuator.heartbeats >= 8)  # 0.8 s: > 2 watchdog periods
        assert valve.watchdog_trips == 0 and valve.setpoint == 2.0
        beats = [raw for reg, raw in valve.writes if reg == 10]
        assert beats == list(range(1, len(beats) + 1))
        await actuator.close()
        assert await eventually(lambda: valve.watchdog_trips == 1)
        assert valve.setpoint == 0.0
        # while tripped the device refuses setpoints; a live heartbeat re-arms it
        again = ModbusActuator(actuator.cfg.model_copy(update={"heartbeat_register": None}))
        await again.connect()
        try:
            with pytest.raises(ActuatorError, match="0x04"):
                await again.write(2.0)
        finally:
            await again.close()
        await actuator.connect()
        assert await eventually(lambda: not valve.tripped)
        assert await actuator.write(2.0) == 2.0 and valve.watchdog_trips == 1


async def test_a_failed_heartbeat_is_logged_and_the_next_one_goes_out():
    async with pair("heartbeat_register=10", "heartbeat_s=0.05") as (valve, actuator):
        assert await eventually(lambda: actuator.heartbeats >= 1)
        valve.inject("exception", code=4, register=10)
        seen = valve.requests
        assert await eventually(lambda: valve.requests >= seen + 3)  # beats keep coming
        stuck = actuator.heartbeats
        valve.clear_faults()
        assert await eventually(lambda: actuator.heartbeats > stuck)
        assert await actuator.write(1.0) == 1.0


@asynccontextmanager
async def rtu_pair(*overrides: str, pty: PtyPair | None = None
                   ) -> AsyncIterator[tuple[FakeValve, ModbusActuator]]:
    """The same over RTU on two ptys joined back to back (parity N: ptys here refuse parity)."""
    pty = pty or PtyPair()
    pty.start()
    cfg = section("driver=modbus-rtu", "parity=N", *overrides)
    valve = FakeValve(cfg, serial=pty.path_a)
    await valve.start()
    actuator = ModbusActuator(cfg.model_copy(update={"device": pty.path_b}))
    try:
        await actuator.connect()
        yield valve, actuator
    finally:
        await actuator.close()
        await valve.close()
        pty.close()


async def test_rtu_over_a_serial_line():
    async with rtu_pair("signed=true", "min=-2.0", "max=2.0") as (valve, actuator):
        assert await actuator.write(-1.5) == -1.5
        assert valve.setpoint_counts == -1500
        assert await actuator.read() == -1.5
        assert actuator.info.address.startswith(actuator.cfg.device)


async def test_rtu_late_write_echo_is_not_read_as_the_setpoint():
    """RTU has no transaction id: a write's late echo arriving while a read waits must not be
    taken for the read's answer. Ordered by cause, not by the wall clock: the device holds
    the write's answer until the write has timed out and the read has reached the device;
    then the echo crosses the line and is taken by the driver's side while the read waits;
    only then does the read's own answer go. The write is echoed but not applied ("ignore"),
    so the echo (5.0) and what the device holds (the safe value) differ: a read that returned
    5.0 took the echo. The pinned pymodbus skips a reply whose function code is not the
    request's; the driver's own check (ActuatorError "a reply to function 06 came for the
    read") stands behind it for a client that does not. The read's timeout has only to
    outlast two frames over a pty, hence a full second."""
    pty = PtyPair()
    async with rtu_pair("timeout_s=1.0", "retries=0", pty=pty) as (valve, actuator):
        valve.inject("hold", times=2)  # the write's answer, then the read's
        valve.inject("ignore", times=1)  # the write: echoed, not applied
        with pytest.raises(ActuatorTimeout):
            await actuator.write(5.0)
        read = asyncio.create_task(actuator.read())
        assert await eventually(lambda: valve.held == 2)  # the read is at the device, waiting
        crossed = pty.crossed_to_b
        valve.release(1)  # the write's late echo (8 bytes)...
        assert await eventually(lambda: pty.crossed_to_b >= crossed + 8 and pty.unread_at_b() == 0)
        valve.release()  # ...taken by the driver's side; now the read's answer
        assert await read == valve.setpoint == actuator.cfg.safe_value


async def test_connect_failure_names_what_to_check():
    port = free_port()  # nobody listens there
    actuator = ModbusActuator(section(f"port={port}"))
    with pytest.raises(ActuatorError, match=f"127.0.0.1:{port}.*cannot connect.*actuator.port"):
        await actuator.connect()
    await actuator.close()


# ---------------------------------------------------------------- cellctl valve

@contextmanager
def valve_in_thread(*overrides: str) -> Iterator[tuple[FakeValve, list[str]]]:
    """The fake valve in its own thread and loop (the CLI runs its own asyncio.run); yields it
    with the --set options that point the CLI at it. Stopped and joined after."""
    cfg = section(*overrides)
    valve = FakeValve(cfg, port=0)
    ready, failed = threading.Event(), []
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()

    def run() -> None:
        async def serve() -> None:
            await valve.start()
            ready.set()
            await stop.wait()
            await valve.close()
        try:
            loop.run_until_complete(serve())
        except BaseException as exc:  # noqa: BLE001 - reported to the test below
            failed.append(exc)
            ready.set()
        finally:
            loop.close()

    thread = threading.Thread(target=run, name="fake valve", daemon=True)
    thread.start()
    assert ready.wait(10) and not failed, failed
    sets = [a for o in [*FAST, *(f"actuator.{o}" for o in overrides), f"actuator.port={valve.port}"]
            for a in ("--set", o)]
    try:
        yield valve, sets
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        assert not thread.is_alive() and not failed, failed


def test_valve_set_writes_and_reads_back(capsys):
    with valve_in_thread() as (valve, sets):
        assert cli(["valve", "set", "2.5", *sets]) == 0
        out = capsys.readouterr().out
        assert "2.500 bar" in out and "read back" in out
        assert valve.setpoint == 2.5
        assert cli(["valve", "set", "1.25", "--json", *sets]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["ok"] and result["written"] == 1.25 and result["readback"] == 1.25
        assert valve.setpoint == 1.25


def test_valve_set_out_of_range_is_refused_before_any_request(capsys):
    with valve_in_thread("min=0.5", "safe_value=0.5") as (valve, sets):
        assert cli(["valve", "set", "6.5", *sets]) == 2
        err = capsys.readouterr().err
        assert "0.5 to 6 bar" in err
        assert cli(["valve", "set", "nan", *sets]) == 2
        assert cli(["valve", "set", "0.2", "--json", *sets]) == 2
        assert json.loads(capsys.readouterr().out)["ok"] is False
        assert valve.requests == 0


def test_valve_set_fails_when_the_read_back_differs(capsys):
    with valve_in_thread() as (valve, sets):
        valve.inject("ignore", times=1)
        assert cli(["valve", "set", "3.0", *sets]) == 1
        err = capsys.readouterr().err
        assert "wrote 3.000 bar but it reads back 0.000 bar" in err


def test_valve_set_reports_a_refusal(capsys):
    with valve_in_thread() as (valve, sets):
        valve.inject("exception", code=4)
        assert cli(["valve", "set", "3.0", "--json", *sets]) == 1
        captured = capsys.readouterr()
        assert "0x04" in captured.err and json.loads(captured.out)["ok"] is False


def test_valve_set_with_no_device(capsys):
    port = free_port()
    assert cli(["valve", "set", "1.0", *sum((["--set", o] for o in FAST), []),
                "--set", f"actuator.port={port}"]) == 1
    assert "cannot connect" in capsys.readouterr().err


def test_valve_get_prints_the_setpoint_with_its_unit(capsys):
    with valve_in_thread("counts_per_unit=100.0", "unit=m/min", "max=12.0") as (valve, sets):
        valve.holding[0] = 734
        assert cli(["valve", "get", *sets]) == 0
        assert capsys.readouterr().out.strip() == "7.34 m/min"
        assert cli(["valve", "get", "--json", *sets]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["value"] == pytest.approx(7.34) and result["unit"] == "m/min"


def test_fake_valve_command_serves_until_interrupted():
    proc = subprocess.Popen([sys.executable, "-m", "cellctl", "fake", "valve", "--listen",
                             "127.0.0.1:0", "--set", "actuator.unit=psi"], cwd=str(ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        port = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert port, line
        assert cli(["valve", "set", "4.2", "--set", "actuator.driver=modbus-tcp", "--set",
                    f"actuator.port={port.group(1)}"]) == 0
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "setpoint writes 1" in out and "setpoint 4.2 psi (4200 counts)" in out


def test_fake_valve_command_refuses_a_bad_fault(capsys):
    assert cli(["fake", "valve", "--fault", "explode"]) == 2
    assert "allowed: silent" in capsys.readouterr().err


# ---------------------------------------------------------------- example configurations

@pytest.mark.parametrize("name", ["valve-modbus-tcp.yaml", "cmt-modbus-tcp.yaml"])
def test_example_configs_load_and_hold_only_changes(name):
    path = ROOT / "config" / name
    actuator = load_settings(path).actuator
    assert actuator.driver == "modbus-tcp"
    ModbusActuator(actuator)  # the driver takes it
    defaults = ActuatorSection()
    written = yaml.safe_load(path.read_text())
    assert set(written) == {"actuator"}
    for key, value in written["actuator"].items():
        attr = "register_" if key == "register" else key
        assert getattr(defaults, attr) != value, f"{name}: actuator.{key} is the default"


def test_cmt_example_bounds():
    a = load_settings(ROOT / "config" / "cmt-modbus-tcp.yaml").actuator
    assert a.unit == "m/min" and a.counts_per_unit == 100.0
    assert 2.0 <= a.min <= a.safe_value <= a.max <= 12.0
    assert value_to_counts(a.max, a) == round(a.max * 100)


# ---------------------------------------------------------------- contract: a real device

@pytest.mark.hardware
async def test_contract_on_a_real_device():
    """CELLCTL_MODBUS_DEVICE=HOST:PORT names the device; CELLCTL_MODBUS_CONFIG (default
    config/valve-modbus-tcp.yaml) its register map. It moves the output inside [min, max] and
    leaves it at safe_value."""
    address = os.environ.get("CELLCTL_MODBUS_DEVICE")
    if not address:
        pytest.skip("set CELLCTL_MODBUS_DEVICE=HOST:PORT to run against a real Modbus device")
    host, _, port = address.rpartition(":")
    config = os.environ.get("CELLCTL_MODBUS_CONFIG", str(ROOT / "config" / "valve-modbus-tcp.yaml"))
    cfg = load_settings(config, [f"actuator.host={host}", f"actuator.port={port}"]).actuator
    actuator = ModbusActuator(cfg)
    await actuator.connect()
    try:
        res = actuator.info.resolution
        await actuator.go_safe()
        assert abs(await actuator.read() - cfg.safe_value) <= res
        middle = await actuator.write((cfg.min + cfg.max) / 2)
        assert abs(await actuator.read() - middle) <= res
        if cfg.heartbeat_register is not None:
            await asyncio.sleep(4 * cfg.heartbeat_s)  # the watchdog must not have dropped it
            assert abs(await actuator.read() - middle) <= res
        await actuator.go_safe()
        assert abs(await actuator.read() - cfg.safe_value) <= res
    finally:
        await actuator.close()
