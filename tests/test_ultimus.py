"""devices.ultimus: the framing against the manual's own example packets, the driver against
the pty fake (devices.fake_ultimus), the `cellctl fake dispenser` handler, the example config,
and a contract test against a real dispenser (hardware; needs CELLCTL_ULTIMUS_PORT).

Test vectors: Nordson Ultimus V operating manual, Appendix B (easymanua.ls/nordson/ultimus-v/
manual, page numbers below) and the older EFD edition (manualslib.com/manual/1381598, p. 36).
Every one was also checked by hand: checksum = (-sum of count+command+data) & 0xFF.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import math
import os
import threading
import time
from pathlib import Path

import pytest
import serial

from cellctl.cli import common_options
from cellctl.commands.fake_dispenser import parse_fault, register_dispenser, run_dispenser
from cellctl.config import load_settings
from cellctl.config.schema import ActuatorSection
from devices.actuator import ActuatorError, ActuatorTimeout, FlowActuator
from devices.factory import make_actuator
from devices.fake_ultimus import FakeUltimus
from devices.ultimus import (
    ACK,
    ALARMS,
    ENQ,
    EOT,
    PRESSURE_UNITS,
    FramingError,
    UltimusDispenser,
    UnitMismatch,
    alarms_reply,
    build_packet,
    checksum,
    field_pressure,
    frame,
    parse_alarms_reply,
    parse_packet,
    parse_setpoint_reply,
    parse_units_reply,
    pressure_field,
    pressure_unit,
    setpoint_reply,
    split_command,
    units_reply,
)

ROOT = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------ framing: the manual's packets

# (command, data, the packet as the manual prints it, where)
HOST_PACKETS = [
    ("PS", "0500", b"\x0208PS  0500F0\x03", "2.4.1 p. 46; older ed. 1.4 p. 36 (50.0 psi)"),
    ("UD", "", b"\x0204UD  C3\x03", "2.6.3.2 p. 64"),
    ("UA", "", b"\x0204UA  C6\x03", "2.6.3.4 p. 66"),
    ("E4", "", b"\x0204E4  E3\x03", "2.6.3.5 p. 67"),
    ("E5", "", b"\x0204E5  E2\x03", "2.6.3.6 p. 67"),
    ("EL", "", b"\x0204EL  CB\x03", "2.6.3.14 p. 74"),
    ("EK", "", b"\x0204EK  CC\x03", "2.6.2.26 p. 62"),
    ("DI", "", b"\x0204DI  CF\x03", "2.6.2.27 p. 62"),
    ("DH", "CH001T10125", b"\x020FDH  CH001T1012555\x03", "2.6.2.10 p. 55 (count 0F: hex)"),
    ("EI", "IN0IO0IL0PO1PL1AE0AO0", b"\x0219EI  IN0IO0IL0PO1PL1AE0AO061\x03",
     "2.6.2.25 p. 62 (count 19 = 25)"),
]

# (packet from the dispenser, its content, where)
REPLIES = [
    (b"\x0202A02D\x03", "A0", "2.4.1 p. 46"),
    (b"\x0202A22B\x03", "A2", "2.4.1 p. 47"),
    (b"\x0205D000196\x03", "D0001", "2.4.2 p. 49, 2.6.3.4 p. 66"),
    (b"\x0213D0CH001PD0500DT100555\x03", "D0CH001PD0500DT1005", "2.6.3.2 p. 64 (count 13 = 19)"),
    (b"\x0215D0PD0500DT10055VC0100E0\x03", "D0PD0500DT10055VC0100", "2.6.3.3 p. 66"),
    (b"\x0206D0PU021F\x03", "D0PU02", "2.6.3.5 p. 67"),
    (b"\x0206D0VU011A\x03", "D0VU01", "2.6.3.6 p. 67"),
    (b"\x020BD0IN2PA1AI2D3\x03", "D0IN2PA1AI2", "2.6.3.14 p. 74 (count 0B = 11)"),
]


def test_the_pressure_set_example_byte_by_byte():
    """The manual's hex listing of STX 0 8 P S space space 0 5 0 0 F 0 ETX (p. 46)."""
    assert build_packet("PS", "0500") == bytes([0x02, 0x30, 0x38, 0x50, 0x53, 0x20, 0x20, 0x30,
                                                0x35, 0x30, 0x30, 0x46, 0x30, 0x03])


@pytest.mark.parametrize(("command", "data", "packet", "where"), HOST_PACKETS,
                         ids=[p[0] for p in HOST_PACKETS])
def test_host_packets_match_the_manual(command, data, packet, where):
    assert build_packet(command, data) == packet, where
    assert split_command(parse_packet(packet)) == (command, data)


@pytest.mark.parametrize(("packet", "content", "where"), REPLIES, ids=[r[1] for r in REPLIES])
def test_dispenser_packets_match_the_manual(packet, content, where):
    assert parse_packet(packet) == content, where
    assert frame(content) == packet  # the fake's side builds the same bytes


def test_checksum_is_the_negated_sum_low_byte():
    assert checksum(b"08PS  0500") == b"F0"  # 0x30+0x38+0x50+0x53+0x20+0x20+0x30+0x35+0x30+0x30
    assert (sum(b"08PS  0500") + 0xF0) & 0xFF == 0
    assert checksum(b"") == b"00"


@pytest.mark.parametrize(("raw", "why"), [
    (b"\x0202A02E\x03", "checksum"),
    (b"\x0203A02D\x03", "count 03"),
    (b"\x02ZZA02D\x03", "not 2 hex digits"),
    (b"\x0202A02D", "STX to ETX"),
    (b"0202A02D\x03", "STX to ETX"),
    (b"\x02\x03", "too short"),
    (b"\x0202\xc3\xa9\x00\x00\x03", "checksum"),
])
def test_parse_refuses_a_bad_packet(raw, why):
    with pytest.raises(FramingError, match=why):
        parse_packet(raw)


def test_lower_case_checksum_digits_are_accepted():
    assert parse_packet(b"\x020FDH  CH001T1012555\x03") == "DH  CH001T10125"
    assert parse_packet(b"\x0204EL  cb\x03") == "EL  "


@pytest.mark.parametrize("content", ["", "x" * 256, "PS\x030500", "PS  05é0"])
def test_frame_refuses_what_cannot_be_a_packet(content):
    with pytest.raises(FramingError):
        frame(content)


def test_command_width():
    with pytest.raises(FramingError):
        build_packet("PSPSX")
    with pytest.raises(FramingError):
        build_packet("")


# ------------------------------------------------------------------ units and the pppp field

def test_the_three_units_per_the_manual_table():
    """p. 64 / p. 55: psi 0000-1000 = 0.0-100.0; kPa 0000-6895 = 0.0-689.5; bar 0000-6895 =
    0.000-6.895. E4/E6 codes 00 psi, 01 bar, 02 kPa (p. 67)."""
    psi, bar, kpa = (pressure_unit(n) for n in ("psi", "BAR", "kpa"))
    assert (psi.code, bar.code, kpa.code) == ("00", "01", "02")
    assert (psi.resolution, bar.resolution, kpa.resolution) == (0.1, 0.001, 0.1)
    assert (psi.full_scale, bar.full_scale, kpa.full_scale) == (100.0, 6.895, 689.5)
    assert [u.name for u in PRESSURE_UNITS] == ["psi", "bar", "kPa"]
    with pytest.raises(ValueError, match="psi, bar, kPa"):
        pressure_unit("m/min")


@pytest.mark.parametrize(("unit", "value", "field"), [
    ("psi", 50.0, "0500"), ("psi", 0.1, "0001"), ("psi", 100.0, "1000"), ("psi", 0.0, "0000"),
    ("bar", 6.895, "6895"), ("bar", 1.234, "1234"), ("kPa", 689.5, "6895"), ("kPa", 345.7, "3457"),
])
def test_pressure_field_both_ways(unit, value, field):
    u = pressure_unit(unit)
    assert pressure_field(value, u) == field
    assert field_pressure(field, u) == pytest.approx(value)


@pytest.mark.parametrize(("unit", "value"), [("psi", 100.1), ("psi", -0.1), ("bar", 6.9),
                                             ("kPa", 690.0)])
def test_pressure_field_refuses_out_of_range(unit, value):
    with pytest.raises(ValueError, match="outside"):
        pressure_field(value, pressure_unit(unit))


def test_reply_helpers():
    assert parse_units_reply("D0PU02") == pressure_unit("kPa")  # p. 67's example
    assert units_reply(pressure_unit("bar")) == "D0PU01"
    assert parse_setpoint_reply("D0CH001PD0500DT1005") == "0500"  # p. 64's example
    assert parse_setpoint_reply("D0Ch001PD0500DT10050") == "0500"  # the older edition's format
    assert setpoint_reply(1, "0500", "1005") == "D0CH001PD0500DT1005"
    assert parse_alarms_reply("D0IN2PA1AI2") == {"input": False, "pressure": True,
                                                  "auto_increment": False}  # p. 74's example
    assert alarms_reply({"pressure": True}) == "D0IN2PA1AI2"
    for bad, parse in (("D0PU07", parse_units_reply), ("D0PD0500", parse_setpoint_reply),
                       ("D0IN3PA1AI2", parse_alarms_reply)):
        with pytest.raises(FramingError):
            parse(bad)


# ------------------------------------------------------------------ the driver against the fake

def _pty_fds() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            target = os.readlink(f"/proc/self/fd/{fd}")
            if target.startswith("/dev/pts/") or target == "/dev/ptmx":
                out.add(f"{fd}:{target}")
    return out


def _our_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if "ultimus" in t.name]


@pytest.fixture(autouse=True)
def nothing_leaks():
    before = _pty_fds()
    yield
    assert not _our_threads(), "threads left running"
    assert _pty_fds() <= before, "pty fds left open"


@pytest.fixture
def fake():
    with FakeUltimus("psi", 10.0) as f:
        yield f
    assert not f.alive


def _cfg(device: str, **kw) -> ActuatorSection:
    values = dict(driver="ultimus", device=device, baudrate=115200, unit="psi", min=0.0,
                  max=80.0, safe_value=0.0, timeout_s=0.15, retries=1)
    values.update(kw)
    return ActuatorSection(**values)


@contextlib.asynccontextmanager
async def connected(device: str, **kw):
    dev = UltimusDispenser(_cfg(device, **kw))
    await dev.connect()
    try:
        yield dev
    finally:
        await dev.close()
    assert not dev.link.is_open


async def _settled(fake: FakeUltimus) -> None:
    """Until the fake has read everything (the driver's last EOT does not wait for it)."""
    for _ in range(100):
        n = len(fake.raw)
        await asyncio.sleep(0.02)
        if len(fake.raw) == n:
            return


def _commands(fake: FakeUltimus) -> list[str]:
    return [r.command for r in fake.received]


async def test_write_and_read_back(fake):
    async with connected(fake.path) as dev:
        assert isinstance(dev, FlowActuator)
        assert dev.info.driver == "ultimus" and dev.info.readback
        assert dev.info.resolution == 0.1 and dev.info.unit == "psi"
        assert await dev.read() == 10.0
        assert await dev.write(50.0) == 50.0
        assert fake.pressure == 50.0
        assert await dev.read() == 50.0
        assert dev.last_written == 50.0
    await _settled(fake)
    assert _commands(fake) == ["E4", "EL", "UD", "PS", "UD"]
    # the bytes on the wire, as the manual's sequences draw them (p. 47, p. 49)
    assert b"\x05\x0208PS  0500F0\x03\x04" in fake.raw  # ENQ, packet, EOT (ACK, A0 came back)
    assert b"\x05\x0204UD  C3\x03\x06\x04" in fake.raw  # ENQ, packet, ACK after A0, EOT
    assert fake.raw.startswith(b"\x05\x0204E4  E3\x03\x06\x04")  # the unit check comes first
    assert not fake.rejected


async def test_clamped_and_quantised(fake):
    async with connected(fake.path, min=0.0, max=80.0, safe_value=2.0) as dev:
        for asked, commanded in ((95.0, 80.0), (-3.0, 0.0), (12.34, 12.3), (12.36, 12.4),
                                 (math.nan, 2.0), (math.inf, 80.0), (79.99, 80.0)):
            assert await dev.write(asked) == commanded, asked
            assert fake.pressure == commanded
    async with connected(fake.path, min=5.05, max=79.96, safe_value=10.0) as dev:
        assert await dev.write(0.0) == 5.1  # never rounded below min
        assert await dev.write(100.0) == 79.9  # nor above max


@pytest.mark.parametrize(("unit", "maximum", "asked", "commanded", "counts"), [
    ("bar", 5.5, 1.23456, 1.235, 1235), ("kPa", 550.0, 345.67, 345.7, 3457),
])
async def test_other_units(unit, maximum, asked, commanded, counts):
    with FakeUltimus(unit) as fake:
        async with connected(fake.path, unit=unit, max=maximum) as dev:
            assert dev.info.resolution == pressure_unit(unit).resolution
            assert await dev.write(asked) == pytest.approx(commanded)
            assert fake.counts == counts
            assert await dev.read() == pytest.approx(commanded)


async def test_go_safe_writes_the_safe_value(fake):
    async with connected(fake.path, safe_value=2.5) as dev:
        await dev.write(40.0)
        await dev.go_safe()
        assert fake.pressure == 2.5


async def test_a2_once_is_retried(fake):
    async with connected(fake.path) as dev:
        fake.inject("a2", 1)
        assert await dev.write(30.0) == 30.0
        assert fake.pressure == 30.0
    assert _commands(fake)[-2:] == ["PS", "PS"]


async def test_a2_every_time_is_an_error_naming_port_and_command(fake):
    async with connected(fake.path, retries=2) as dev:
        fake.inject("a2")
        with pytest.raises(ActuatorError) as err:
            await dev.write(30.0)
        assert not isinstance(err.value, ActuatorTimeout)
        message = str(err.value)
        assert fake.path in message and "PS 0300" in message and "A2" in message
        assert "3 attempts" in message and "refused" in message
        assert _commands(fake).count("PS") == 3
        assert fake.pressure == 10.0  # an A2 executes nothing
        fake.clear_faults()
        assert await dev.write(30.0) == 30.0  # and the link recovers


async def test_a_bad_checksum(fake):
    async with connected(fake.path) as dev:
        fake.inject("bad-checksum", 1)
        assert await dev.write(20.0) == 20.0  # the reply was garbled, the retry confirms it
        fake.inject("bad-checksum")
        with pytest.raises(ActuatorError, match="checksum") as err:
            await dev.read()
        assert "garbled" in str(err.value) and "baud" in str(err.value)


async def test_no_answer_times_out_within_the_configured_time(fake):
    async with connected(fake.path, timeout_s=0.2, retries=1) as dev:
        fake.inject("silent")
        t0 = time.monotonic()
        with pytest.raises(ActuatorTimeout, match="no answer to ENQ within 0.2 s") as err:
            await dev.write(30.0)
        elapsed = time.monotonic() - t0
        # two attempts of 0.2 s, plus the drain after each: not less, and not the protocol's
        # 2 s per attempt (a bound a machine ten times slower still meets)
        assert 0.35 < elapsed < 4.0
        assert fake.path in str(err.value) and "cable" in str(err.value)
        fake.clear_faults()
        assert await dev.write(30.0) == 30.0


async def test_the_timeout_never_exceeds_the_protocols_2_s(fake):
    dev = UltimusDispenser(_cfg(fake.path, timeout_s=5.0))
    assert dev.link.answer_timeout_s == 2.0


async def test_the_event_loop_keeps_running_during_a_timeout(fake):
    async with connected(fake.path, timeout_s=0.2, retries=0) as dev:
        fake.inject("silent")
        ticks = 0

        async def ticker():
            nonlocal ticks
            while True:
                await asyncio.sleep(0.01)
                ticks += 1

        task = asyncio.create_task(ticker())
        with pytest.raises(ActuatorTimeout):
            await dev.write(30.0)
        task.cancel()
        assert ticks >= 8  # the serial wait ran on the worker thread


@pytest.mark.parametrize(("fault", "says"), [("garbage", "instead of ACK"), ("nak", "NAK")])
async def test_noise_and_nak(fake, fault, says):
    async with connected(fake.path) as dev:
        fake.inject(fault)
        with pytest.raises(ActuatorError, match=says):
            await dev.write(30.0)
        fake.clear_faults()
        assert await dev.write(31.0) == 31.0


@pytest.mark.parametrize("how", ["at-enq", "now"])
async def test_a_hang_up(fake, how):
    async with connected(fake.path) as dev:
        if how == "now":
            fake.hang_up()
            for _ in range(100):
                if fake.hung_up:
                    break
                await asyncio.sleep(0.01)
        else:
            fake.inject("hangup")
        with pytest.raises(ActuatorError) as err:
            await dev.write(30.0)
        message = str(err.value)
        assert fake.path in message and "cannot open the port" in message
        assert not dev.link.is_open
        with pytest.raises(ActuatorError, match="cannot open"):
            await dev.read()
    assert fake.hung_up and not fake.alive


async def test_unit_mismatch_is_refused_at_connect():
    with FakeUltimus("bar", 1.0) as fake:
        dev = UltimusDispenser(_cfg(fake.path, unit="psi"))
        with pytest.raises(UnitMismatch) as err:
            await dev.connect()
        message = str(err.value)
        assert "shows pressure in bar but actuator.unit is psi" in message
        assert "actuator.unit: bar" in message
        assert not dev.link.is_open
        assert _commands(fake) == ["E4"]  # nothing was written
        with pytest.raises(ActuatorError, match="not connected"):
            await dev.write(1.0)


async def test_the_unit_is_checked_again_after_the_port_is_reopened(tmp_path):
    """A re-plugged adapter may lead to another dispenser: the first write after reopening
    checks E4 again, and refuses to write psi numbers into a bar dispenser."""
    link = tmp_path / "ultimus"
    with FakeUltimus("psi", 10.0) as first:
        link.symlink_to(first.path)
        dev = UltimusDispenser(_cfg(str(link)))
        await dev.connect()
        try:
            first.hang_up()
            with pytest.raises(ActuatorError):
                await dev.write(20.0)
            with FakeUltimus("bar", 1.0) as second:
                link.unlink()
                link.symlink_to(second.path)
                with pytest.raises(UnitMismatch):
                    await dev.write(20.0)
                assert _commands(second) == ["E4"]
                assert second.pressure == 1.0
        finally:
            await dev.close()


async def test_configs_the_dispenser_cannot_take():
    with pytest.raises(ActuatorError, match="psi, bar, kPa"):
        UltimusDispenser(_cfg("/dev/null", unit="m/min"))
    with pytest.raises(ActuatorError, match=r"0\.\.100 psi"):
        UltimusDispenser(_cfg("/dev/null", max=150.0))


async def test_a_missing_port():
    dev = UltimusDispenser(_cfg("/dev/does-not-exist", retries=0))
    with pytest.raises(ActuatorError, match="cannot open the port") as err:
        await dev.connect()
    assert "/dev/does-not-exist" in str(err.value) and "dialout" in str(err.value)


async def test_write_before_connect_and_after_close(fake):
    dev = UltimusDispenser(_cfg(fake.path))
    with pytest.raises(ActuatorError, match="not connected"):
        await dev.write(1.0)
    await dev.connect()
    await dev.close()
    await dev.close()  # twice is fine
    with pytest.raises(ActuatorError, match="not connected"):
        await dev.read()
    await _settled(fake)
    assert fake.raw.count(bytes([ENQ])) == 2  # E4, EL at connect; close wrote nothing
    assert fake.raw.endswith(bytes([EOT]))


async def test_alarms(fake):
    fake.alarms["pressure"] = True
    async with connected(fake.path) as dev:
        assert dev.alarms_at_connect == {"input": False, "pressure": True,
                                         "auto_increment": False}
        fake.alarms = dict.fromkeys(ALARMS, False)
        assert await dev.alarms() == dict.fromkeys(ALARMS, False)


async def test_concurrent_calls_take_turns(fake):
    async with connected(fake.path) as dev:
        values = [float(v) for v in range(20, 40)]
        results = await asyncio.gather(*(dev.write(v) for v in values), dev.read())
        assert results[:-1] == values
        assert [r.data for r in fake.received if r.command == "PS"] == [
            pressure_field(v, dev.unit) for v in values]
        assert not fake.rejected


async def test_the_fake_refuses_an_out_of_range_pressure(fake):
    async with connected(fake.path) as dev:
        with pytest.raises(ActuatorError, match="A2"):
            await dev._run(dev.link.command, "PS", "1001", "set 100.1 psi")
        assert fake.pressure == 10.0


def test_the_fakes_communication_timeout():
    """ENQ answered, then no packet: A2 after the protocol's timeout (2 s; 0.1 s here)."""
    with FakeUltimus(comm_timeout_s=0.1) as fake, serial.Serial(fake.path, 115200,
                                                                timeout=5.0) as port:
        port.write(bytes([ENQ]))
        assert port.read(1) == bytes([ACK])
        t0 = time.monotonic()
        assert port.read(8) == b"\x0202A22B\x03"  # within the port's 5 s, or short
        # after the 0.1 s it was given, not before, and not after the protocol's own 2 s
        # (1.5 s: room for a machine ten times slower)
        assert 0.05 < time.monotonic() - t0 < 1.5


# ------------------------------------------------------------------ config and command line

def test_the_example_config_loads():
    settings = load_settings(ROOT / "config" / "dispenser-ultimus.yaml")
    a = settings.actuator
    assert (a.driver, a.unit, a.baudrate) == ("ultimus", "psi", 115200)
    assert a.min <= a.safe_value <= a.max <= pressure_unit("psi").full_scale
    assert a.timeout_s <= 2.0
    dev = make_actuator(a)
    assert isinstance(dev, UltimusDispenser) and dev.info.unit == "psi"


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="cellctl fake")
    register_dispenser(parser.add_subparsers(dest="device", required=True), common_options())
    return parser.parse_args(argv)


async def test_cellctl_fake_dispenser(tmp_path):
    link = tmp_path / "ultimus"
    args = _parse(["dispenser", "--pty", "--unit", "psi", "--pressure", "12.5",
                   "--fault", "a2:1", "--link", str(link)])
    out, stop, rc = io.StringIO(), threading.Event(), []
    runner = threading.Thread(target=lambda: rc.append(run_dispenser(args, load_settings(),
                                                                     stop=stop, out=out)))
    runner.start()
    try:
        for _ in range(200):
            if out.getvalue():
                break
            await asyncio.sleep(0.01)
        path = out.getvalue().splitlines()[0]
        assert path.startswith("/dev/pts/") and os.path.realpath(link) == path
        async with connected(str(link)) as dev:
            assert await dev.read() == 12.5
            assert await dev.write(20.0) == 20.0  # the injected A2 was retried
    finally:
        stop.set()
        runner.join(5.0)
    assert rc == [0] and not link.exists()


def test_cellctl_fake_dispenser_refuses_bad_options(capsys):
    assert run_dispenser(_parse(["dispenser", "--pty", "--pressure", "101"]),
                         load_settings()) == 2  # default unit: actuator.unit (bar): 0..6.895
    assert "allowed 0 to 6.895 bar" in capsys.readouterr().err
    assert run_dispenser(_parse(["dispenser", "--pty", "--fault", "fire"]), load_settings()) == 2
    assert parse_fault("a2") == ("a2", None) and parse_fault("silent:2") == ("silent", 2)
    with pytest.raises(ValueError, match="COUNT"):
        parse_fault("a2:0")
    with pytest.raises(SystemExit):
        _parse(["dispenser"])  # --pty is required


# ------------------------------------------------------------------ contract: a real dispenser

@pytest.mark.hardware
@pytest.mark.skipif(not os.environ.get("CELLCTL_ULTIMUS_PORT"),
                    reason="set CELLCTL_ULTIMUS_PORT (and CELLCTL_ULTIMUS_BAUD, "
                    "CELLCTL_ULTIMUS_UNIT) to run against a real Ultimus V")
async def test_contract_on_a_real_dispenser():
    """Against a real Ultimus V, idle (no dispense trigger): it changes the pressure of the
    current memory channel to 10 % of full scale and back, and checks what the fake assumes:
    the reply formats, UD's read-back, the answer time. Nothing out of range is sent."""
    unit = pressure_unit(os.environ.get("CELLCTL_ULTIMUS_UNIT", "psi"))
    cfg = ActuatorSection(driver="ultimus", device=os.environ["CELLCTL_ULTIMUS_PORT"],
                          baudrate=int(os.environ.get("CELLCTL_ULTIMUS_BAUD", "115200")),
                          unit=unit.name, min=0.0, max=unit.full_scale * 0.2, safe_value=0.0,
                          timeout_s=1.0, retries=0)
    dev = UltimusDispenser(cfg)
    await dev.connect()
    original = await dev.read()
    try:
        assert set(dev.alarms_at_connect or {}) == set(ALARMS)
        target = dev.quantise(unit.full_scale * 0.1)
        if target == original:
            target = dev.quantise(unit.full_scale * 0.05)
        t0 = time.monotonic()
        assert await dev.write(target) == target
        write_s = time.monotonic() - t0
        assert await dev.read() == pytest.approx(target)
        assert write_s < 1.0
        print(f"PS sequence took {write_s * 1000:.1f} ms")
    finally:
        await dev._run(dev.link.command, "PS", pressure_field(original, unit),
                       f"restore {original:g} {unit.name}")
        await dev.close()
