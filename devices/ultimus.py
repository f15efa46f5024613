"""Nordson EFD Ultimus V fluid dispenser over RS-232 (`actuator.driver: ultimus`).

The controller's flow correction goes out as the dispenser's pressure setpoint (`PS`); `read`
asks the dispenser what it holds (`UD`). This module holds the one framing definition: the
driver below and the fake dispenser (`devices.fake_ultimus`) both build and parse packets with
these helpers, so the fake cannot drift from the bytes the driver sends.

The protocol (Ultimus V operating manual, Appendix B "RS-232 Protocol"; docs/ultimus.md has it
byte by byte, with what is verified and what is not):

- 8 data bits, no parity, 1 stop bit, half duplex; 9600, 19200, 38400 or 115200 baud [M1].
- Control bytes travel alone, never inside a packet: ENQ 0x05, ACK 0x06, NAK 0x15, EOT 0x04 [M1].
- A text packet is STX 0x02, a 2-digit hex count of the command and data characters, the command
  (4 characters, padded with spaces: "PS  "), the data, a 2-digit hex checksum, ETX 0x03 [M2].
- The checksum is 0 minus the ASCII values of the count, command and data, borrows ignored
  (the low byte of the negated sum), sent as 2 upper-case hex digits [M2]. Example from the
  manual: STX "08" "PS  " "0500" "F0" ETX sets 50.0 psi [M2, M3].
- Write: host ENQ, dispenser ACK, host packet within 2 s, dispenser "A0" (done) or "A2"
  (refused, bad packet, or the 2 s communication timeout ran out), host EOT [M3].
- Read: the same, then after "A0" the host sends ACK and the dispenser sends a data packet
  ("D0..."), then host EOT [M3, M4].
- PS--pppp: the pressure as 4 digits without the decimal point: psi 0000-1000 (0.0-100.0),
  kPa 0000-6895 (0.0-689.5), bar 0000-6895 (0.000-6.895) [M5].
- UD-- returns D0CHcccPDppppDTtttt: memory channel, its pressure (same encoding), its time [M5].
- E4-- returns D0PUuu, the pressure units: 00 psi, 01 bar, 02 kPa [M6].
- EL-- returns D0INiPApAIa, input / pressure / auto-increment alarm: 1 set, 2 clear [M7].

Sources (every manual example packet is a test vector in tests/test_ultimus.py):
[M1] EFD Ultimus V user's guide, Appendix B p. 33 (http://38.142.81.21:8001/manual/efd/900-15/
     user-s-guide-english/page-33.html): pins, baud rates, 8N1, the control codes.
[M2] EFD Ultimus V user manual (older edition) 1.4 "Command Packet Format", manualslib 1381598
     p. 36: the packet, "No. of Bytes" in hex 0x04-0xFF, the checksum rule, the PS example.
[M3] Nordson Ultimus V operating manual 2.4.1 "Write Text Packets", easymanua.ls p. 46-47:
     the write sequence, the 2 s timeout, A0 = STX "02A02D" ETX, A2 = STX "02A22B" ETX.
[M4] same, 2.4.2 "Read Text Packets", p. 49 (and 1.3.2 of the older edition, manualslib p. 35).
[M5] same, 2.6.3.2 "Memory Channel, Dispense Pressure, and Dispense Time Read Command", p. 64;
     2.6.2.11 p. 55 gives the same pppp table for writing.
[M6] same, 2.6.3.5 "Pressure Units Read Command", p. 67; E6--uu sets them [older ed. 2.2.12].
[M7] same, 2.6.3.14 "Alarm Status Read Command", p. 74.
Reference implementations read for cross-checking (same checksum, same sequence):
usnistgov/AFL-automation UltimusVPressureController.py, afornelas/Nordson-EFD NordsonEFD.py,
VplateroIFIC/MATLAB_app2 DISPENSER.m.

Not verified on a device (choices, each in one place below):
- how long the dispenser takes to answer: we wait `actuator.timeout_s` per answer, never more
  than the protocol's 2 s (`PROTOCOL_TIMEOUT_S`), since after 2 s the dispenser has given up;
- what it does with bytes that arrive outside a sequence: after any failure we send EOT, drain
  the input until it is quiet (`RESYNC_QUIET_S`) and start again with ENQ;
- the manual covers the Ultimus V only; the Ultimus I, II and IV were not checked;
- that `UD`'s pressure is the setpoint the pressure regulator is driven to (the manual calls it
  "the pressure setting" of the current memory channel; the measured pressure has no command).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import serial

from cellctl.config.schema import ActuatorSection
from cellctl.log import get_logger
from devices.actuator import ActuatorError, ActuatorInfo, ActuatorTimeout

try:  # a hung-up tty makes pyserial's flush raise termios.error, which is not an OSError
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - not POSIX
    _TermiosError = OSError  # type: ignore[assignment,misc]

_log = get_logger("devices.ultimus")
_T = TypeVar("_T")

# --- protocol constants (the manual's; [Mn] refer to the module docstring) ---------------------

STX, ETX, EOT, ENQ, ACK, NAK = 0x02, 0x03, 0x04, 0x05, 0x06, 0x15  # [M1]
SUCCESS, FAILURE = "A0", "A2"  # the dispenser's answers to a packet [M3]
COMMAND_WIDTH = 4  # commands are padded with spaces to 4 characters [M2]
MAX_CONTENT = 0xFF  # the count is 2 hex digits [M2]
PROTOCOL_TIMEOUT_S = 2.0  # the dispenser abandons a sequence after 2 s [M3]
BAUD_RATES = (9600, 19200, 38400, 115200)  # [M1]

# Commands used here ([M3]-[M7]).
PRESSURE_SET = "PS"
SETPOINT_READ = "UD"
UNITS_READ = "E4"
UNITS_SET = "E6"  # not sent by the driver (it refuses a mismatch rather than change the panel)
ALARMS_READ = "EL"
ALARMS_RESET = "EK"
DISPENSE = "DI"

# Recovery after a failure (not verified on a device): quiet time that counts as "drained", and
# the longest we spend draining before the next ENQ.
RESYNC_QUIET_S = 0.02
RESYNC_LIMIT_S = 0.2
_MAX_PACKET = 2 * MAX_CONTENT  # a reply longer than this without ETX is noise, not a packet


# --- framing -----------------------------------------------------------------------------------

class FramingError(ValueError):
    """Bytes that are not a well-formed Ultimus text packet; the message says what is wrong."""


def checksum(body: bytes) -> bytes:
    """Two upper-case hex digits: 0 minus the bytes of count + command + data, borrows ignored."""
    return b"%02X" % (-sum(body) & 0xFF)


def frame(content: str) -> bytes:
    """STX + hex count + `content` + checksum + ETX. `content` is everything between the count
    and the checksum: a padded command and its data ("PS  0500"), or a reply ("A0", "D0PU02")."""
    try:
        raw = content.encode("ascii")
    except UnicodeEncodeError:
        raise FramingError(f"packet content {content!r} is not ASCII") from None
    if not 0 < len(raw) <= MAX_CONTENT:
        raise FramingError(f"packet content of {len(raw)} characters: allowed 1 to {MAX_CONTENT}")
    if any(not 0x20 <= b <= 0x7E for b in raw):
        raise FramingError(f"packet content {content!r} holds a control character")
    body = b"%02X" % len(raw) + raw
    return bytes([STX]) + body + checksum(body) + bytes([ETX])


def build_packet(command: str, data: str = "") -> bytes:
    """The host's packet for `command` (1 to 4 characters, padded with spaces) and its data."""
    if not 0 < len(command) <= COMMAND_WIDTH:
        raise FramingError(f"command {command!r}: 1 to {COMMAND_WIDTH} characters")
    return frame(command.ljust(COMMAND_WIDTH) + data)


def parse_packet(raw: bytes) -> str:
    """The content of one packet (STX ... ETX), checked: count, checksum, ASCII."""
    if len(raw) < 6:
        raise FramingError(f"{raw!r} is too short for a packet")
    if raw[0] != STX or raw[-1] != ETX:
        raise FramingError(f"{raw!r} does not run from STX to ETX")
    body, got = raw[1:-3], raw[-3:-1]
    count, content = body[:2], body[2:]
    if not re.fullmatch(rb"[0-9A-Fa-f]{2}", count):
        raise FramingError(f"count {count!r} is not 2 hex digits")
    if int(count, 16) != len(content):
        raise FramingError(f"count {count.decode()} (= {int(count, 16)}) but {len(content)} "
                           "characters follow")
    if got.upper() != checksum(body):
        raise FramingError(f"checksum {got!r}, expected {checksum(body)!r}")
    try:
        return content.decode("ascii")
    except UnicodeDecodeError:
        raise FramingError(f"content {content!r} is not ASCII") from None


def split_command(content: str) -> tuple[str, str]:
    """(command without its padding, data) of a host packet's content: "PS  0500" -> PS, 0500."""
    return content[:COMMAND_WIDTH].rstrip(" "), content[COMMAND_WIDTH:]


# --- pressure units ----------------------------------------------------------------------------

@dataclass(frozen=True)
class PressureUnit:
    """How the 4-digit pppp field encodes a pressure in one of the dispenser's units [M5]."""

    name: str  # as cellctl's config spells it: psi, bar, kPa
    code: str  # E4 / E6 code [M6]
    decimals: int  # digits after the (omitted) decimal point
    max_counts: int  # largest pppp

    @property
    def resolution(self) -> float:
        return 10.0 ** -self.decimals

    @property
    def full_scale(self) -> float:
        return self.max_counts / 10**self.decimals


PRESSURE_UNITS = (PressureUnit("psi", "00", 1, 1000), PressureUnit("bar", "01", 3, 6895),
                  PressureUnit("kPa", "02", 1, 6895))


def pressure_unit(name: str) -> PressureUnit:
    """The unit called `name` (case-insensitive: psi, bar, kPa)."""
    for unit in PRESSURE_UNITS:
        if unit.name.lower() == name.strip().lower():
            return unit
    raise ValueError(f"{name!r} is not an Ultimus pressure unit: use "
                     f"{', '.join(u.name for u in PRESSURE_UNITS)}")


def unit_from_code(code: str) -> PressureUnit:
    for unit in PRESSURE_UNITS:
        if unit.code == code:
            return unit
    raise FramingError(f"unknown pressure unit code {code!r} (00 psi, 01 bar, 02 kPa)")


def pressure_counts(value: float, unit: PressureUnit) -> int:
    """`value` in `unit` to the nearest pppp count; outside 0..full scale is an error."""
    counts = round(value * 10**unit.decimals)
    if not 0 <= counts <= unit.max_counts:
        raise ValueError(f"{value:g} {unit.name} is outside the dispenser's 0 to "
                         f"{unit.full_scale:g} {unit.name}")
    return counts


def pressure_field(value: float, unit: PressureUnit) -> str:
    """The 4-digit pppp field for `value`: 50.0 psi -> "0500", 1.234 bar -> "1234"."""
    return f"{pressure_counts(value, unit):04d}"


def field_pressure(field: str, unit: PressureUnit) -> float:
    """The pressure a pppp field stands for: "0500" in psi -> 50.0."""
    if not re.fullmatch(r"\d{4}", field):
        raise FramingError(f"pressure field {field!r} is not 4 digits")
    return int(field) / 10**unit.decimals


# --- replies (built by the fake, parsed by the driver) -----------------------------------------

ALARMS = ("input", "pressure", "auto_increment")  # EL's order [M7]


def units_reply(unit: PressureUnit) -> str:
    return f"D0PU{unit.code}"


def parse_units_reply(content: str) -> PressureUnit:
    m = re.fullmatch(r"D0PU(\d\d)", content)
    if not m:
        raise FramingError(f"{content!r} is not a units reply (D0PUuu)")
    return unit_from_code(m.group(1))


def setpoint_reply(channel: int, field: str, time_field: str = "1000") -> str:
    """UD's answer as the current manual's example writes it: D0CH001PD0500DT1005 [M5]."""
    return f"D0CH{channel:03d}PD{field}DT{time_field}"


def parse_setpoint_reply(content: str) -> str:
    """The pppp field of UD's answer. The older manual spells it D0Chccc...DTttttt (5-digit
    time), the newer D0CHccc...DTtttt, so only the channel and PD field are insisted on."""
    m = re.fullmatch(r"D0C[Hh]\d{3}PD(\d{4})DT\d{4,5}", content)
    if not m:
        raise FramingError(f"{content!r} is not a setpoint reply (D0CHcccPDppppDTtttt)")
    return m.group(1)


def alarms_reply(alarms: dict[str, bool]) -> str:
    i, p, a = ("1" if alarms.get(name) else "2" for name in ALARMS)
    return f"D0IN{i}PA{p}AI{a}"


def parse_alarms_reply(content: str) -> dict[str, bool]:
    m = re.fullmatch(r"D0IN([12])PA([12])AI([12])", content)
    if not m:
        raise FramingError(f"{content!r} is not an alarm reply (D0INiPApAIa)")
    return {name: flag == "1" for name, flag in zip(ALARMS, m.groups(), strict=True)}


# --- the serial link (blocking: runs on the driver's worker thread) ----------------------------

class _Failure(Exception):
    """One attempt failed; retried, then reported as ActuatorError / ActuatorTimeout."""

    def __init__(self, reason: str, hint: str, timeout: bool = False) -> None:
        super().__init__(reason)
        self.reason, self.hint, self.timeout = reason, hint, timeout


class UnitMismatch(ActuatorError):
    """The dispenser shows another pressure unit than `actuator.unit` (not retried)."""


_IO_ERRORS = (serial.SerialException, OSError, _TermiosError)


class UltimusLink:
    """One serial port, one ENQ ... EOT sequence at a time, retried on failure. Blocking: the
    async driver runs it on its own worker thread; a lock keeps direct callers in line too."""

    def __init__(self, device: str, baudrate: int, answer_timeout_s: float, retries: int,
                 expected_unit: PressureUnit | None = None) -> None:
        self.device, self.baudrate, self.retries = device, baudrate, retries
        self.answer_timeout_s = min(answer_timeout_s, PROTOCOL_TIMEOUT_S)
        self.expected_unit = expected_unit
        self._ser: serial.Serial | None = None
        self._verified = False
        self._lock = threading.Lock()

    # public, one sequence each

    def connect(self) -> None:
        """Open the port and, if a unit is expected, check the dispenser's (E4)."""
        with self._lock:
            self._retrying("open the port and read the pressure units (E4)", lambda: None)

    def command(self, command: str, data: str, what: str) -> None:
        """A write sequence: ENQ, ACK, packet, A0, EOT."""
        packet = build_packet(command, data)
        with self._lock:
            self._retrying(what, lambda: self._sequence(packet, expect_data=False))

    def query(self, command: str, data: str, what: str) -> str:
        """A read sequence: ENQ, ACK, packet, A0, ACK, data packet, EOT; returns its content."""
        packet = build_packet(command, data)
        with self._lock:
            content = self._retrying(what, lambda: self._sequence(packet, expect_data=True))
        assert content is not None
        return content

    def close(self) -> None:
        with self._lock:
            self._drop()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    # attempts

    def _retrying(self, what: str, attempt: Callable[[], _T]) -> _T:
        failures: list[_Failure] = []
        attempts = self.retries + 1
        for _ in range(attempts):
            try:
                self._ready()
                return attempt()
            except _Failure as failure:
                failures.append(failure)
                self._resync()
        last = failures[-1]
        reasons = [f.reason for i, f in enumerate(failures)
                   if i == 0 or f.reason != failures[i - 1].reason]
        kind = ActuatorTimeout if last.timeout else ActuatorError
        raise kind(f"Ultimus on {self.device}: {what} failed after {attempts} attempt"
                   f"{'s' if attempts > 1 else ''}: {'; then '.join(reasons)}. {last.hint}")

    def _ready(self) -> None:
        """Open the port if it is closed (first use, or after it failed) and check the units
        once per opening: a re-plugged adapter may lead to another dispenser."""
        if self._ser is None:
            try:
                self._ser = serial.Serial(
                    port=self.device, baudrate=self.baudrate, bytesize=serial.EIGHTBITS,
                    parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                    # a write of a few bytes is done at once; the timeout is for a port
                    # that takes none. pyserial checks it after a write that completed too,
                    # so a thread descheduled for longer (a busy machine) got "Write timeout"
                    # for bytes it had sent: the protocol's 2 s, not the answer's timeout
                    timeout=self.answer_timeout_s, write_timeout=PROTOCOL_TIMEOUT_S,
                    exclusive=True)
            except (*_IO_ERRORS, ValueError) as exc:
                raise _Failure(f"cannot open the port ({exc})",
                               "Check the USB-serial adapter is plugged in, the path "
                               "(ls -l /dev/serial/by-id/), that the user is in group dialout, "
                               "and that no other program holds the port") from None
            self._verified = False
        if not self._verified and self.expected_unit is not None:
            content = self._sequence(build_packet(UNITS_READ), expect_data=True)
            try:
                unit = parse_units_reply(content)
            except FramingError as exc:
                raise _Failure(f"the units query (E4) was answered with {content!r} ({exc})",
                               "Is this an Ultimus V?") from None
            if unit != self.expected_unit:
                self._drop()
                raise UnitMismatch(
                    f"Ultimus on {self.device}: the dispenser shows pressure in {unit.name} but "
                    f"actuator.unit is {self.expected_unit.name}. Set actuator.unit: {unit.name} "
                    f"(and min, max, safe_value in {unit.name}), or switch the dispenser's "
                    f"pressure units to {self.expected_unit.name} on its front panel; cellctl "
                    "does not change them")
        self._verified = True

    def _sequence(self, packet: bytes, expect_data: bool) -> str | None:
        ser = self._ser
        assert ser is not None
        try:
            ser.reset_input_buffer()  # nothing left over from a previous sequence
            ser.write(bytes([ENQ]))
            answer = self._read_byte(ser, "to ENQ")
            if answer == NAK:
                raise _Failure("the dispenser answered NAK to ENQ", _BUSY)
            if answer != ACK:
                raise _Failure(f"the dispenser answered {self._with_rest(ser, answer)!r} to ENQ "
                               "instead of ACK", _NOISE.format(self.baudrate))
            ser.write(packet)
            reply = self._read_packet(ser, f"to {packet[3:-3].decode()!r}")
            if reply == FAILURE:
                raise _Failure("the dispenser answered A2 (failure)", _REFUSED)
            if reply != SUCCESS:
                raise _Failure(f"the dispenser answered {reply!r} instead of A0 or A2",
                               "Is this an Ultimus V?")
            content = None
            if expect_data:
                ser.write(bytes([ACK]))
                content = self._read_packet(ser, "with the data after A0")
            ser.write(bytes([EOT]))
            return content
        except _IO_ERRORS as exc:
            self._drop()
            raise _Failure(f"the port failed ({_describe(exc)})", _GONE) from None

    def _read_byte(self, ser: serial.Serial, what: str) -> int:
        got = ser.read(1)
        if not got:
            raise _Failure(f"no answer {what} within {self.answer_timeout_s:g} s",
                           _SILENT.format(self.baudrate), timeout=True)
        return got[0]

    def _read_packet(self, ser: serial.Serial, what: str) -> str:
        deadline = time.monotonic() + self.answer_timeout_s
        buf = bytearray()
        try:
            while ETX not in buf:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    partial = f" (got only {bytes(buf)!r})" if buf else ""
                    raise _Failure(f"no complete packet {what} within "
                                   f"{self.answer_timeout_s:g} s{partial}",
                                   _SILENT.format(self.baudrate), timeout=True)
                if remaining < ser.timeout:
                    ser.timeout = remaining  # the last read must not outlive the deadline
                buf += ser.read(max(1, ser.in_waiting))
                if (buf and buf[0] != STX) or len(buf) > _MAX_PACKET:
                    raise _Failure(f"the dispenser answered {bytes(buf[:40])!r} {what}, not a "
                                   "packet", _NOISE.format(self.baudrate))
        finally:
            if ser.is_open and ser.timeout != self.answer_timeout_s:
                ser.timeout = self.answer_timeout_s
        raw = bytes(buf[: buf.index(ETX) + 1])
        try:
            return parse_packet(raw)
        except FramingError as exc:
            raise _Failure(f"the dispenser's packet {what} was garbled: {exc}",
                           _NOISE.format(self.baudrate)) from None

    @staticmethod
    def _with_rest(ser: serial.Serial, first: int) -> bytes:
        """`first` and whatever else is already waiting (for the error message)."""
        return bytes([first]) + ser.read(min(ser.in_waiting, 40))

    def _resync(self) -> None:
        """After a failure: end the dispenser's sequence (EOT) and drop what it still sends."""
        ser = self._ser
        if ser is None:
            return
        try:
            ser.write(bytes([EOT]))
            end = time.monotonic() + RESYNC_LIMIT_S
            while time.monotonic() < end:
                time.sleep(RESYNC_QUIET_S)
                if not ser.in_waiting:
                    break
                ser.reset_input_buffer()
        except _IO_ERRORS:
            self._drop()

    def _drop(self) -> None:
        ser, self._ser = self._ser, None
        self._verified = False
        if ser is not None:
            with contextlib.suppress(*_IO_ERRORS):
                ser.close()


def _describe(exc: BaseException) -> str:
    """termios.error carries (errno, text) without OSError's formatting."""
    if isinstance(exc, _TermiosError) and len(exc.args) == 2:
        return f"[Errno {exc.args[0]}] {exc.args[1]}"
    return str(exc)


_SILENT = ("Check that the dispenser is on, the cable (straight-through DB9: pin 2 TX, 3 RX, "
           "5 ground, see docs/ultimus.md) and that its RS-232 baud rate is actuator.baudrate "
           "({})")
_NOISE = ("Line noise or a baud-rate mismatch: check the dispenser's RS-232 setting is "
          "actuator.baudrate ({}), 8N1, and the cable's ground")
_REFUSED = ("The dispenser refused it: a value outside its range, a front-panel lockout, or a "
            "packet it could not read")
_BUSY = "The dispenser is busy or its remote interface is off"
_GONE = "The port went away: USB-serial adapter unplugged, or the dispenser switched off"


# --- the FlowActuator ---------------------------------------------------------------------------

class UltimusDispenser:
    """`actuator.driver: ultimus`: the setpoint is the dispenser's pressure (PS), in its own
    unit, which must be `actuator.unit`. Serial I/O runs on one worker thread (one sequence at
    a time, never on the event loop); connect() starts it, close() joins it."""

    def __init__(self, cfg: ActuatorSection) -> None:
        self.cfg = cfg
        try:
            self.unit = pressure_unit(cfg.unit)
        except ValueError as exc:
            raise ActuatorError(f"actuator.unit: {exc} (the unit shown on the dispenser)") from None
        if cfg.min < 0.0 or cfg.max > self.unit.full_scale:
            raise ActuatorError(
                f"actuator.min..max ({cfg.min:g}..{cfg.max:g} {self.unit.name}) must lie within "
                f"the Ultimus's 0..{self.unit.full_scale:g} {self.unit.name}")
        if cfg.baudrate not in BAUD_RATES:
            _log.warning("ultimus_baudrate", device=cfg.device, baudrate=cfg.baudrate,
                         note=f"the Ultimus V offers {', '.join(map(str, BAUD_RATES))}")
        self._info = ActuatorInfo("ultimus", f"{cfg.device} {cfg.baudrate} 8N1", cfg.unit,
                                  cfg.min, cfg.max, cfg.safe_value, True, self.unit.resolution)
        scale = 10**self.unit.decimals
        self._lo = math.ceil(cfg.min * scale - 1e-9)  # counts inside [min, max]
        self._hi = math.floor(cfg.max * scale + 1e-9)
        self.link = UltimusLink(cfg.device, cfg.baudrate, cfg.timeout_s, cfg.retries, self.unit)
        self._executor: ThreadPoolExecutor | None = None
        self.last_written: float | None = None
        self.alarms_at_connect: dict[str, bool] | None = None

    @property
    def info(self) -> ActuatorInfo:
        return self._info

    def quantise(self, value: float) -> float:
        """What `write(value)` commands: clamped to [min, max] (NaN: the safe value), rounded
        to the unit's resolution, and never rounded outside [min, max]."""
        counts = min(max(round(self._info.clamp(value) * 10**self.unit.decimals), self._lo),
                     self._hi)
        return counts / 10**self.unit.decimals

    async def connect(self) -> None:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ultimus")
        try:
            await self._run(self.link.connect)
        except BaseException:
            await self.close()
            raise
        try:
            self.alarms_at_connect = await self.alarms()
        except ActuatorError as exc:  # older firmware may lack EL: not a reason to refuse
            _log.warning("ultimus_alarms_unread", device=self.cfg.device, error=str(exc))
        else:
            raised = [name for name, on in self.alarms_at_connect.items() if on]
            if raised:
                _log.warning("ultimus_alarm", device=self.cfg.device, alarms=raised)

    async def write(self, value: float) -> float:
        commanded = self.quantise(value)
        field = pressure_field(commanded, self.unit)
        await self._run(self.link.command, PRESSURE_SET, field,
                        f"set the pressure to {commanded:g} {self.unit.name} (PS {field})")
        self.last_written = commanded
        return commanded

    async def read(self) -> float:
        content = await self._run(self.link.query, SETPOINT_READ, "",
                                  "read the pressure setpoint (UD)")
        try:
            return field_pressure(parse_setpoint_reply(content), self.unit)
        except FramingError as exc:
            raise ActuatorError(f"Ultimus on {self.cfg.device}: UD was answered with "
                                f"{content!r} ({exc})") from None

    async def alarms(self) -> dict[str, bool]:
        """The dispenser's alarms (EL): input, pressure, auto_increment -> set?"""
        content = await self._run(self.link.query, ALARMS_READ, "", "read the alarms (EL)")
        try:
            return parse_alarms_reply(content)
        except FramingError as exc:
            raise ActuatorError(f"Ultimus on {self.cfg.device}: EL was answered with "
                                f"{content!r} ({exc})") from None

    async def go_safe(self) -> None:
        await self.write(self._info.safe_value)

    async def close(self) -> None:
        executor, self._executor = self._executor, None
        if executor is None:
            return
        try:
            await asyncio.get_running_loop().run_in_executor(executor, self.link.close)
        finally:
            executor.shutdown(wait=True)  # idle by now: the close ran after everything queued

    async def _run(self, fn: Callable[..., _T], *args: object) -> _T:
        executor = self._executor
        if executor is None:
            raise ActuatorError(f"Ultimus on {self.cfg.device}: not connected (connect first)")
        try:
            return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)
        except RuntimeError as exc:  # the executor was shut down by a concurrent close()
            if "shutdown" not in str(exc):
                raise
            raise ActuatorError(f"Ultimus on {self.cfg.device}: closed") from None
