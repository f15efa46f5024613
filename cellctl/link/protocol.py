"""The robot link's wire protocol, defined once: limits, type ids, and every message's fields in wire order.

The codec (`codec.py`), the RAPID generator (`scripts/gen_rapid_protocol.py`) and the tests that pin
`docs/protocol.md` all read this module, so a change here is a change everywhere or a failing test.
A message is a frozen dataclass whose fields carry their wire type, unit and bounds; constructing one
validates it (and rounds float fields to float32, what the wire carries), so an invalid message cannot
exist on either side of the codec.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass, field, fields
from enum import Enum, IntEnum
from typing import Any, ClassVar, Literal

# --- the one place for versions and limits -------------------------------------------------------------

PROTOCOL_VERSION = 2
"""Bumped on any change of layout or meaning; HELLO and WELCOME carry it at a fixed offset forever."""
MAX_FRAME = 1024
"""Whole frame, header included: a RAPID `rawbytes` holds 1024 bytes."""
HEADER_SIZE = 8
MAX_TEXT = 80
"""Bytes in a text field: a RAPID `string` holds 80 characters."""
RAPID_INT_MAX = 8_388_608
"""ABB's documented exact-integer range of RAPID `num` (float32): ids and counters held in a `num`."""
EVENT_WRAP = RAPID_INT_MAX
"""Event numbers run 0..EVENT_WRAP-1 and wrap (the robot counts them in a `num`)."""
SEQ_MOD = 2**32
"""Sequence numbers are u32 and wrap (the robot counts them in a `dnum`)."""
U32_MAX = SEQ_MOD - 1
USEC_MAX = 999_999
POSITION_LIMIT_MM = 100_000.0
"""|x|, |y|, |z| of a TCP pose: 100 m covers any cell with a track; beyond it the bytes are garbage."""
QUAT_NORM_TOL = 1e-3
"""A pose quaternion from CRobT is a unit quaternion in float32; a larger error means misaligned bytes."""
BEAD_SIZE_MM = (0.01, 1000.0)
"""Target width and height of a bead."""
FLOW_MAX = 1e6
SPEED_MAX_MM_S = 10_000.0
"""A programmed tool speed (RAPID speeddata v_tcp): 10 m/s is beyond any robot's TCP."""
HEARTBEAT_MS = (100, 10_000)
"""Heartbeat period the daemon may ask for in WELCOME; silence for 3 periods ends the session."""
DEFAULT_HEARTBEAT_MS = 1000
DEFAULT_PORT = 5115
"""TCP port the daemon listens on by default (below Linux's ephemeral range 32768-60999)."""

FLAG_HELD = 0x01
"""HELLO/HEARTBEAT flags bit: the robot's hold flag is set (a HOLD has not been RESUMEd)."""
FLAG_JOB_ACTIVE = 0x02
"""HELLO/HEARTBEAT flags bit: CellctlJobStart ran and CellctlJobEnd has not."""


class Severity(IntEnum):
    INFO = 0
    WARNING = 1
    ERROR = 2


class RejectCode(IntEnum):
    VERSION = 1  # the robot speaks another protocol version
    BUSY = 2  # another robot session is active
    PROTOCOL = 3  # the HELLO was malformed


class Direction(Enum):
    ROBOT_TO_DAEMON = "robot->daemon"
    DAEMON_TO_ROBOT = "daemon->robot"


class Wire(Enum):
    """Wire types: little-endian integers, IEEE float32, and text (u8 byte count, then ISO-8859-1 bytes)."""

    U8 = "u8"
    U16 = "u16"
    U32 = "u32"
    F32 = "f32"
    TEXT = "text"

    @property
    def size(self) -> int:
        """Fixed size in bytes; for TEXT the size of its length byte (the bytes follow)."""
        return {"u8": 1, "u16": 2, "u32": 4, "f32": 4, "text": 1}[self.value]

    @property
    def struct_code(self) -> str:
        return {"u8": "B", "u16": "H", "u32": "I", "f32": "f", "text": "B"}[self.value]


ErrorCode = Literal[
    "bad_length", "too_long", "unknown_type", "wrong_direction", "bad_version", "truncated",
    "trailing_bytes", "bad_field", "bad_seq",
]
ERROR_CODES: tuple[str, ...] = ErrorCode.__args__  # type: ignore[attr-defined]


class ProtocolError(ValueError):
    """A frame or message that breaks the protocol; `code` says which rule, the text says what is allowed.

    After a ProtocolError from a stream the byte stream is out of step: close the connection.
    `decoded` holds the frames decoded from the same `feed()` call before the bad one, so nothing
    measured is lost; `offset` is the stream offset of the bad frame's first byte when known.
    """

    def __init__(self, code: ErrorCode, detail: str, *, offset: int | None = None):
        assert code in ERROR_CODES, code
        self.code: ErrorCode = code
        self.detail = detail
        self.offset = offset
        self.decoded: list[Any] = []
        where = f" (stream offset {offset})" if offset is not None else ""
        super().__init__(f"{code}: {detail}{where}")


# --- field specs ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One field in wire order: its type, unit, meaning and the values allowed on the wire."""

    name: str
    wire: Wire
    unit: str
    meaning: str
    lo: float = 0
    hi: float = 0
    version: bool = False  # must equal PROTOCOL_VERSION (code bad_version, checked before the length)
    lo32: float = field(init=False, repr=False, compare=False, default=0.0)
    hi32: float = field(init=False, repr=False, compare=False, default=0.0)

    def __post_init__(self) -> None:
        # the bounds as float32, what the wire and RAPID's num hold (checked on every frame)
        object.__setattr__(self, "lo32", _round32(self.lo))
        object.__setattr__(self, "hi32", _round32(self.hi))

    def allowed(self) -> str:
        """The rule in words, for error messages and the docs."""
        if self.version:
            return f"{PROTOCOL_VERSION} (this protocol version)"
        if self.wire is Wire.TEXT:
            return f"0..{MAX_TEXT} bytes of ISO-8859-1 text"
        unit = f" {self.unit}" if self.unit else ""
        if self.wire is Wire.F32:
            return f"finite, {_num(self.lo)}..{_num(self.hi)}{unit}"
        return f"integer {_num(self.lo)}..{_num(self.hi)}{unit}"


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def _spec(wire: Wire, meaning: str, unit: str = "", lo: float = 0, hi: float | None = None,
          version: bool = False) -> Any:
    if hi is None:
        hi = {Wire.U8: 255, Wire.U16: 65535, Wire.U32: U32_MAX}.get(wire, 0)
    return field(metadata={"spec": (wire, unit, meaning, lo, hi, version)})


def _u8(meaning: str, lo: int = 0, hi: int = 255, unit: str = "") -> Any:
    return _spec(Wire.U8, meaning, unit, lo, hi)


def _u16(meaning: str, lo: int = 0, hi: int = 65535, unit: str = "", version: bool = False) -> Any:
    return _spec(Wire.U16, meaning, unit, lo, hi, version)


def _u32(meaning: str, lo: int = 0, hi: int = U32_MAX, unit: str = "") -> Any:
    return _spec(Wire.U32, meaning, unit, lo, hi)


def _f32(meaning: str, lo: float, hi: float, unit: str = "") -> Any:
    return _spec(Wire.F32, meaning, unit, lo, hi)


def _text(meaning: str) -> Any:
    return _spec(Wire.TEXT, meaning)


def _t_s() -> Any:
    return _u32("robot time, whole seconds since the link task started", unit="s")


def _t_us() -> Any:
    return _u32("robot time, microseconds within the second", hi=USEC_MAX, unit="us")


def _event() -> Any:
    return _u32("event number from the motion task's counter; a gap means events were dropped",
                hi=EVENT_WRAP - 1)


def _flags() -> Any:
    return _u8("bit 0: held (FLAG_HELD), bit 1: job active (FLAG_JOB_ACTIVE); other bits 0",
               hi=FLAG_HELD | FLAG_JOB_ACTIVE)


# --- messages ------------------------------------------------------------------------------------------


class Message:
    """Base of every message: validates on construction; class attributes describe the wire form."""

    __slots__ = ()
    TYPE: ClassVar[int]
    NAME: ClassVar[str]
    DIRECTION: ClassVar[Direction]
    EVENT: ClassVar[bool] = False  # a job event queued by the motion task through the PERS ring
    FIELDS: ClassVar[tuple[FieldSpec, ...]]

    def __post_init__(self) -> None:
        for spec in self.FIELDS:
            value = getattr(self, spec.name)
            object.__setattr__(self, spec.name, _checked(self.NAME, spec, value))
        self._check()

    def _check(self) -> None:
        """Cross-field rules; raise bad_field."""


def split_robot_time(t: float) -> tuple[int, int]:
    """Robot time in seconds as the wire's (t_s, t_us), t_us in 0..999999. A fraction that
    rounds up to a whole second is 999999 us (1 us early), never 0 us of the same second:
    that would stamp the message a second in the past."""
    s = math.floor(t)
    return int(s), min(int(round((t - s) * 1e6)), 999_999)


class _Timed:
    """Messages stamped with robot time (t_s, t_us)."""

    __slots__ = ()
    t_s: int
    t_us: int

    @property
    def robot_time(self) -> float:
        """Robot time in seconds (float64 keeps microseconds for 280 years)."""
        return self.t_s + self.t_us * 1e-6


class _Placed:
    """Events that say where the tool stands (x, y, z in the job's work object)."""

    __slots__ = ()
    x: float
    y: float
    z: float

    @property
    def position_mm(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)


def _checked(message: str, spec: FieldSpec, value: Any) -> Any:
    """The value as the wire carries it, or ProtocolError. The common case (a valid number)
    takes no string formatting: this runs for every field of every frame, 250 times a second."""
    wire = spec.wire
    if wire is _F32_WIRE:
        if value.__class__ is float or (isinstance(value, int) and not isinstance(value, bool)):
            lo, hi = spec.lo32, spec.hi32
            if lo <= value <= hi:  # NaN fails here
                rounded = _round32(float(value))
                # bounds compared in float32 too, as RAPID compares its num with the same literals
                if lo <= rounded <= hi:
                    return rounded
        return _bad_number(message, spec, value)
    if wire is _TEXT_WIRE:
        return _checked_text(message, spec, value)
    if value.__class__ is int and spec.lo <= value <= spec.hi and not (
            spec.version and value != PROTOCOL_VERSION):
        return value
    return _bad_integer(message, spec, value)


def _checked_text(message: str, spec: FieldSpec, value: Any) -> str:
    where = f"{message}.{spec.name}"
    if not isinstance(value, str):
        raise ProtocolError("bad_field", f"{where} = {value!r}: not text; allowed: {spec.allowed()}")
    try:
        size = len(value.encode("latin-1"))
    except UnicodeEncodeError:
        raise ProtocolError("bad_field", f"{where} = {value!r}: not ISO-8859-1; "
                            f"allowed: {spec.allowed()} (use clip_text)") from None
    if size > MAX_TEXT:
        raise ProtocolError("bad_field", f"{where}: {size} bytes; allowed: {spec.allowed()} "
                            "(use clip_text)")
    return value


def _bad_number(message: str, spec: FieldSpec, value: Any) -> Any:
    where = f"{message}.{spec.name}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError("bad_field", f"{where} = {value!r}: not a number; allowed: {spec.allowed()}")
    raise ProtocolError("bad_field", f"{where} = {float(value)!r}; allowed: {spec.allowed()}")


def _bad_integer(message: str, spec: FieldSpec, value: Any) -> Any:
    where = f"{message}.{spec.name}"
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError("bad_field", f"{where} = {value!r}: not an integer; allowed: {spec.allowed()}")
    if spec.version and value != PROTOCOL_VERSION:
        raise ProtocolError("bad_version", f"{where} = {value}; this side speaks version {PROTOCOL_VERSION}")
    raise ProtocolError("bad_field", f"{where} = {value}; allowed: {spec.allowed()}")


_F32 = struct.Struct("<f")
_F32_WIRE, _TEXT_WIRE = Wire.F32, Wire.TEXT


def _round32(x: float) -> float:
    return _F32.unpack(_F32.pack(x))[0]
MESSAGES: dict[int, type[Message]] = {}
"""Every message class by type id."""


def _message(type_id: int, name: str, direction: Direction, event: bool = False):
    def register(cls: type) -> type[Message]:
        made = dataclass(frozen=True, slots=True)(cls)
        specs = []
        for f in fields(made):
            wire, unit, meaning, lo, hi, version = f.metadata["spec"]
            specs.append(FieldSpec(f.name, wire, unit, meaning, lo, hi, version))
        made.TYPE, made.NAME, made.DIRECTION, made.EVENT = type_id, name, direction, event
        made.FIELDS = tuple(specs)
        assert type_id not in MESSAGES and 0 < type_id < 256, type_id
        assert (type_id >= 0x80) == (direction is Direction.DAEMON_TO_ROBOT), name
        assert frame_size_range(made)[1] <= MAX_FRAME, name
        MESSAGES[type_id] = made
        return made

    return register


@functools.cache
def frame_size_range(cls: type[Message]) -> tuple[int, int]:
    """(smallest, largest) whole-frame size in bytes; equal for messages without text."""
    fixed = HEADER_SIZE + sum(s.wire.size for s in cls.FIELDS)
    texts = sum(1 for s in cls.FIELDS if s.wire is Wire.TEXT)
    return fixed, fixed + texts * MAX_TEXT


R2D, D2R = Direction.ROBOT_TO_DAEMON, Direction.DAEMON_TO_ROBOT


@_message(0x01, "HELLO", R2D)
class Hello(Message):
    """First frame of every session: who is calling, in which protocol version, and in which state."""

    version: int = _u16("protocol version the robot speaks", version=True)
    flags: int = _flags()
    controller: str = _text("controller id (GetSysInfo(\\CtrlId))")
    robotware: str = _text("RobotWare version (GetSysInfo(\\SWVersion))")
    motion_task: str = _text("motion task whose TCP is streamed, e.g. T_ROB1")

    @property
    def held(self) -> bool:
        return bool(self.flags & FLAG_HELD)

    @property
    def job_active(self) -> bool:
        return bool(self.flags & FLAG_JOB_ACTIVE)


@_message(0x02, "POSE", R2D)
class Pose(_Timed, Message):
    """TCP pose of the motion task (CRobT with the job's tool and work object), at >= 100 Hz."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    x: float = _f32("TCP x in the work object", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")
    y: float = _f32("TCP y in the work object", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")
    z: float = _f32("TCP z in the work object", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")
    q1: float = _f32("orientation quaternion, scalar part", -1.001, 1.001)
    q2: float = _f32("orientation quaternion, x", -1.001, 1.001)
    q3: float = _f32("orientation quaternion, y", -1.001, 1.001)
    q4: float = _f32("orientation quaternion, z", -1.001, 1.001)

    def _check(self) -> None:
        norm = math.sqrt(self.q1**2 + self.q2**2 + self.q3**2 + self.q4**2)
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ProtocolError("bad_field", f"POSE quaternion norm {norm:.6f}; "
                                f"allowed: 1 +- {QUAT_NORM_TOL}")


@_message(0x03, "ROBOT_HEARTBEAT", R2D)
class RobotHeartbeat(_Timed, Message):
    """The robot's immediate answer to a DAEMON_HEARTBEAT: round trip and clock offset in one exchange."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    echo_token: int = _u32("token of the DAEMON_HEARTBEAT this answers")
    flags: int = _flags()

    @property
    def held(self) -> bool:
        return bool(self.flags & FLAG_HELD)

    @property
    def job_active(self) -> bool:
        return bool(self.flags & FLAG_JOB_ACTIVE)


@_message(0x10, "JOB_START", R2D, event=True)
class JobStart(_Timed, Message):
    """CellctlJobStart: a print job begins (the tool and work object of the pose stream are now the job's)."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    event: int = _event()
    name: str = _text("job name given by the print program")


@_message(0x11, "JOB_END", R2D, event=True)
class JobEnd(_Timed, Message):
    """CellctlJobEnd: the print job finished (a job stopped by the operator never sends one)."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    event: int = _event()


@_message(0x12, "LAYER_START", R2D, event=True)
class LayerStart(_Timed, Message):
    """CellctlLayerStart: a new layer begins."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    event: int = _event()
    layer: int = _u32("layer number", hi=RAPID_INT_MAX)


@_message(0x13, "BEAD_START", R2D, event=True)
class BeadStart(_Timed, _Placed, Message):
    """CellctlBeadStart: a bead begins here (when, and where the tool stands), and its geometry."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    event: int = _event()
    bead_id: int = _u32("bead id given by the print program", hi=RAPID_INT_MAX)
    target_width: float = _f32("target bead width", *BEAD_SIZE_MM, unit="mm")
    target_height: float = _f32("target bead height", *BEAD_SIZE_MM, unit="mm")
    layer: int = _u32("layer number", hi=RAPID_INT_MAX)
    nominal_flow: float = _f32("feed-forward flow set-point, in the unit of the cell's flow actuator", 0.0,
                               FLOW_MAX)
    speed: float = _f32("programmed tool speed along the bead, the one nominal_flow is meant for (0: not "
                        "given, the daemon uses control.nominal_speed_mm_s)", 0.0, SPEED_MAX_MM_S, "mm/s")
    x: float = _f32("TCP x where the bead starts (CRobT in the motion task)", -POSITION_LIMIT_MM,
                    POSITION_LIMIT_MM, "mm")
    y: float = _f32("TCP y where the bead starts", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")
    z: float = _f32("TCP z where the bead starts", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")


@_message(0x14, "BEAD_END", R2D, event=True)
class BeadEnd(_Timed, _Placed, Message):
    """CellctlBeadEnd: the bead ends here (when and where the tool stands)."""

    t_s: int = _t_s()
    t_us: int = _t_us()
    event: int = _event()
    bead_id: int = _u32("bead id given by the print program", hi=RAPID_INT_MAX)
    x: float = _f32("TCP x where the bead ends (CRobT in the motion task)", -POSITION_LIMIT_MM,
                    POSITION_LIMIT_MM, "mm")
    y: float = _f32("TCP y where the bead ends", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")
    z: float = _f32("TCP z where the bead ends", -POSITION_LIMIT_MM, POSITION_LIMIT_MM, "mm")


@_message(0x81, "WELCOME", D2R)
class Welcome(Message):
    """The daemon accepts the HELLO; the robot starts streaming."""

    version: int = _u16("protocol version the daemon speaks", version=True)
    heartbeat_ms: int = _u16("period of the daemon's heartbeats; 3 silent periods end the session",
                             *HEARTBEAT_MS, unit="ms")


@_message(0x82, "REJECT", D2R)
class Reject(Message):
    """The daemon refuses the session and closes; the robot shows the reason and backs off."""

    code: int = _u8("1 version, 2 busy, 3 protocol (RejectCode)", 1, 3)
    reason: str = _text("operator-readable reason")


@_message(0x83, "DAEMON_HEARTBEAT", D2R)
class DaemonHeartbeat(Message):
    """Liveness from the daemon; the robot echoes the token at once in a ROBOT_HEARTBEAT."""

    token: int = _u32("any value; echoed back")


@_message(0x90, "HOLD", D2R)
class Hold(Message):
    """Do not start the next bead or layer: honoured at the print program's hold points."""

    fault_code: int = _u16("daemon fault code", 1, 65535)
    text: str = _text("operator message shown on the FlexPendant")


@_message(0x91, "RESUME", D2R)
class Resume(Message):
    """The hold is released."""


@_message(0x93, "BEAD_GO", D2R)
class BeadGo(Message):
    """The flow for this bead is up at the nozzle: the print program, waiting after BEAD_START, moves."""

    bead_id: int = _u32("the bead whose BEAD_START this answers", hi=RAPID_INT_MAX)


@_message(0x92, "FAULT_TEXT", D2R)
class FaultText(Message):
    """An operator message for the FlexPendant and the controller's event log; no effect on motion."""

    fault_code: int = _u16("daemon fault code (0: none)")
    severity: int = _u8("0 info, 1 warning, 2 error (Severity)", 0, 2)
    text: str = _text("operator message")


# --- helpers for peers ---------------------------------------------------------------------------------


def seq_distance(expected: int, got: int, modulus: int = SEQ_MOD) -> int:
    """Signed distance of a received sequence (or event) number from the expected one, modulo wrap.

    0: in order; n > 0: n frames are missing; n < 0: a duplicate or out-of-order frame.
    Use `modulus=EVENT_WRAP` for event numbers.
    """
    half = modulus // 2
    return (got - expected + half) % modulus - half


def next_seq(seq: int) -> int:
    """The sequence number after `seq` (u32, wraps)."""
    return (seq + 1) % SEQ_MOD


def clip_text(text: str) -> str:
    """Make any string a valid text field: ISO-8859-1 printable, at most MAX_TEXT bytes ('...' if cut)."""
    cleaned = "".join(c if (" " <= c <= "~" or "\xa0" <= c <= "\xff") else "?" for c in text)
    return cleaned if len(cleaned) <= MAX_TEXT else cleaned[: MAX_TEXT - 3] + "..."
