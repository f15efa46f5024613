"""The robot link's wire protocol: round trips, framing, every malformed case, streaming, fuzzing, the doc."""

from __future__ import annotations

import math
import random
import re
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cellctl.link as link
from cellctl.link import (
    EVENT_WRAP,
    HEADER_SIZE,
    MAX_FRAME,
    MAX_TEXT,
    MESSAGES,
    PROTOCOL_VERSION,
    BeadStart,
    DaemonHeartbeat,
    Direction,
    FaultText,
    Frame,
    FrameDecoder,
    Hello,
    Hold,
    JobStart,
    Pose,
    ProtocolError,
    Reject,
    Resume,
    RobotHeartbeat,
    Welcome,
    clip_text,
    decode,
    encode,
    next_seq,
    seq_distance,
)
from cellctl.link.protocol import Message, Wire, frame_size_range

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
FUZZ = settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                          HealthCheck.data_too_large])


# --- strategies -----------------------------------------------------------------------------------------


def _field(spec) -> st.SearchStrategy:
    if spec.version:
        return st.just(PROTOCOL_VERSION)
    if spec.wire is Wire.TEXT:
        return st.text(st.characters(min_codepoint=0, max_codepoint=255), max_size=MAX_TEXT)
    if spec.wire is Wire.F32:
        return st.floats(spec.lo, spec.hi)  # the message rounds to float32, monotonically
    return st.integers(int(spec.lo), int(spec.hi))


@st.composite
def _pose(draw) -> Pose:
    t_s, t_us = draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 999_999))
    xyz = [draw(st.floats(-1e5, 1e5, width=32)) for _ in range(3)]
    q = [draw(st.floats(-1, 1)) for _ in range(4)]
    norm = math.sqrt(sum(v * v for v in q))
    q = [1.0, 0.0, 0.0, 0.0] if norm < 1e-3 else [v / norm for v in q]
    return Pose(t_s, t_us, *xyz, *q)


def message_of(cls: type[Message]) -> st.SearchStrategy:
    if cls is Pose:
        return _pose()
    return st.builds(cls, *(_field(s) for s in cls.FIELDS))


ANY_MESSAGE = st.one_of([message_of(c) for c in MESSAGES.values()])


def samples() -> list[Message]:
    """One readable message of every type, plus each type at the edges of its bounds."""
    out: list[Message] = [
        Hello(PROTOCOL_VERSION, 0, "IRC5-120-51234", "6.08.01.00", "T_ROB1"),
        Pose(12, 345678, 512.5, -120.25, 35.0, 0.0, 0.0, 1.0, 0.0),
        RobotHeartbeat(12, 400000, 41, link.FLAG_HELD | link.FLAG_JOB_ACTIVE),
        JobStart(12, 500000, 0, "wall_v3"), link.JobEnd(99, 1, 17), link.LayerStart(13, 0, 1, 2),
        BeadStart(13, 250000, 2, 7, 6.5, 2.25, 2, 40.0, 25.0, 120.5, -30.0, 2.25),
        link.BeadEnd(14, 999999, 3, 7, 180.5, -30.0, 2.25),
        Welcome(PROTOCOL_VERSION, 1000), Reject(1, "protocol 2 not supported; daemon speaks 1"),
        DaemonHeartbeat(41), Hold(301, "camera lost: check the USB cable"), Resume(), link.BeadGo(7),
        FaultText(205, 1, "bead 7 under-filled"),
    ]
    for cls in MESSAGES.values():
        for edge in ("lo", "hi"):
            values = []
            for s in cls.FIELDS:
                if s.version:
                    values.append(PROTOCOL_VERSION)
                elif s.wire is Wire.TEXT:
                    values.append("" if edge == "lo" else "\xff" * MAX_TEXT)
                elif cls is Pose and s.name.startswith("q"):
                    values.append(1.0 if s.name == "q2" else 0.0)
                else:
                    values.append(s.lo if edge == "lo" else s.hi)
            out.append(cls(*[int(v) if isinstance(v, float) and s.wire not in (Wire.F32, Wire.TEXT) else v
                             for v, s in zip(values, cls.FIELDS, strict=True)]))
    return out


# --- round trips and framing -----------------------------------------------------------------------------


@pytest.mark.parametrize("msg", samples(), ids=lambda m: m.NAME)
def test_every_message_round_trips(msg: Message) -> None:
    for seq in (0, 1, 2**32 - 1):
        frame = encode(msg, seq)
        assert decode(frame) == Frame(seq, msg)
        assert FrameDecoder().feed(frame) == [(seq, msg)]


@pytest.mark.parametrize("cls", MESSAGES.values(), ids=lambda c: c.NAME)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_random_messages_round_trip(cls: type[Message], data: st.DataObject) -> None:
    msg = data.draw(message_of(cls))
    seq = data.draw(st.integers(0, 2**32 - 1))
    assert decode(encode(msg, seq)) == (seq, msg)


def test_frame_header_layout() -> None:
    frame = encode(BeadStart(1, 2, 3, 4, 5.0, 6.0, 7, 8.0, 0.0, 0.0, 0.0, 0.0), 0x01020304)
    length, type_id, reserved, seq = struct.unpack_from("<HBBI", frame)
    assert (length, type_id, reserved, seq) == (len(frame), 0x13, 0, 0x01020304)
    assert frame[:8] == bytes([len(frame), 0, 0x13, 0, 4, 3, 2, 1])


def test_sizes_fit_rapid_and_are_as_documented() -> None:
    sizes = {c.NAME: frame_size_range(c) for c in MESSAGES.values()}
    assert sizes == {
        "HELLO": (14, 254), "POSE": (44, 44), "ROBOT_HEARTBEAT": (21, 21), "JOB_START": (21, 101),
        "JOB_END": (20, 20), "LAYER_START": (24, 24), "BEAD_START": (56, 56), "BEAD_END": (36, 36),
        "WELCOME": (12, 12), "REJECT": (10, 90), "DAEMON_HEARTBEAT": (12, 12), "HOLD": (11, 91),
        "RESUME": (8, 8), "BEAD_GO": (12, 12), "FAULT_TEXT": (12, 92)}
    assert all(hi <= MAX_FRAME for _, hi in sizes.values())
    assert all((c.TYPE >= 0x80) == (c.DIRECTION is Direction.DAEMON_TO_ROBOT) for c in MESSAGES.values())


def test_text_is_latin1_with_a_length_byte() -> None:
    frame = encode(JobStart(1, 2, 3, "Düse ~"), 0)
    assert frame[20:] == bytes([6]) + "Düse ~".encode("latin-1")
    assert decode(frame).message.name == "Düse ~"


def test_floats_are_float32_on_both_sides() -> None:
    pose = Pose(0, 0, 0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0)
    assert pose.x == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    assert decode(encode(pose, 0)).message == pose


def test_robot_time_keeps_microseconds() -> None:
    pose = Pose(4_000_000, 999_999, 0, 0, 0, 1, 0, 0, 0)  # 46 days after the link task started
    assert pose.robot_time == pytest.approx(4_000_000.999999, abs=1e-7)


# --- malformed input: each rule gives its code and says what is allowed -------------------------------------


def _raises(code: str, data: bytes, *, decoder: FrameDecoder | None = None, whole: bool = True) -> str:
    """The error text, from decode() and from a streaming decoder (which must agree on the code)."""
    texts = []
    if whole:
        with pytest.raises(ProtocolError) as info:
            decode(data)
        assert info.value.code == code, info.value
        texts.append(str(info.value))
    with pytest.raises(ProtocolError) as info:
        d = decoder or FrameDecoder()
        d.feed(data)
        d.eof()
    assert info.value.code == code, info.value
    texts.append(str(info.value))
    return texts[0]


def _with_header(frame: bytes, **changes: int) -> bytes:
    length, type_id, reserved, seq = struct.unpack_from("<HBBI", frame)
    fields = {"length": length, "type_id": type_id, "reserved": reserved, "seq": seq} | changes
    return struct.pack("<HBBI", *fields.values()) + frame[HEADER_SIZE:]


POSE = encode(Pose(1, 2, 3.0, 4.0, 5.0, 1.0, 0.0, 0.0, 0.0), 5)
HELLO = encode(Hello(PROTOCOL_VERSION, 0, "ctrl", "6.08", "T_ROB1"), 0)


def test_bad_length_below_the_header() -> None:
    text = _raises("bad_length", _with_header(POSE, length=5))
    assert "frame length 5" in text and "8..1024" in text


def test_bad_length_for_the_type() -> None:
    text = _raises("bad_length", _with_header(POSE, length=40)[:40])
    assert "POSE frames are 44 bytes; this one says 40" in text
    text = _raises("bad_length", _with_header(encode(Resume(), 0), length=12) + b"abcd")
    assert "RESUME frames are 8 bytes" in text


def test_length_over_the_limit() -> None:
    text = _raises("too_long", _with_header(POSE, length=2000), whole=False)
    assert "frame length 2000; allowed: at most 1024" in text


def test_unknown_type() -> None:
    text = _raises("unknown_type", _with_header(POSE, type_id=0x55))
    assert "message type 0x55" in text and "0x02 POSE" in text and "0x92 FAULT_TEXT" in text


def test_wrong_direction() -> None:
    welcome = encode(Welcome(PROTOCOL_VERSION, 1000), 0)
    text = _raises("wrong_direction", welcome, decoder=FrameDecoder(accept=Direction.ROBOT_TO_DAEMON),
                   whole=False)
    assert "WELCOME is daemon->robot" in text
    assert FrameDecoder(accept=Direction.DAEMON_TO_ROBOT).feed(welcome)


@pytest.mark.parametrize("length_change", [0, -5, +40], ids=["same size", "shorter", "longer"])
def test_bad_version_comes_before_the_size_check(length_change: int) -> None:
    """A HELLO of another version may have another layout: the version is read first, then the size."""
    body = struct.pack("<H", PROTOCOL_VERSION + 1) + HELLO[10:]
    body = body[: len(body) + length_change] if length_change < 0 else body + b"\0" * length_change
    frame = _with_header(HELLO[:8] + body, length=8 + len(body))[: 8 + len(body)]
    text = _raises("bad_version", frame)
    assert f"HELLO speaks protocol version {PROTOCOL_VERSION + 1}; this side speaks {PROTOCOL_VERSION}" \
        in text


def test_bad_version_in_welcome_and_hello_too_short_for_a_version() -> None:
    _raises("bad_version", encode(Welcome(PROTOCOL_VERSION, 1000), 0)[:8] + struct.pack("<HH", 9, 1000))
    _raises("bad_length", _with_header(HELLO, length=9)[:9])


def test_truncated_frame() -> None:
    text = _raises("truncated", POSE[:-1])
    assert "POSE frame says 44 bytes; only 43 given" in text or "stream ended 43 bytes into a frame" in text
    with pytest.raises(ProtocolError, match="at least a 8-byte header"):
        decode(POSE[:5])


def test_truncated_text() -> None:
    frame = encode(JobStart(1, 2, 3, "abc"), 0)
    bad = frame[:20] + bytes([10]) + frame[21:]  # says 10 bytes, 3 follow
    assert "JOB_START.name says 10 bytes; only 3 left" in _raises("truncated", bad)


def test_truncated_before_a_text_length_byte() -> None:
    """Found by the fuzzer: a HELLO shortened by one byte lost its last text's length byte."""
    frame = encode(Hello(PROTOCOL_VERSION, 0, "", "000", ""), 0)
    assert "HELLO.motion_task runs past the end of a 16-byte frame" in _raises(
        "truncated", _with_header(frame, length=16)[:16])


def test_trailing_bytes() -> None:
    with pytest.raises(ProtocolError, match="trailing_bytes: 2 bytes after a 44-byte POSE frame"):
        decode(POSE + b"xy")
    frame = encode(JobStart(1, 2, 3, "abc"), 0)
    bad = frame[:20] + bytes([1]) + frame[21:]  # says 1 byte, 3 follow
    assert "2 bytes after the last field of JOB_START" in _raises("trailing_bytes", bad)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e6], ids=["nan", "inf", "-inf", "1e6"])
def test_nan_and_out_of_range_floats(value: float) -> None:
    bad = POSE[:16] + struct.pack("<f", value) + POSE[20:]
    text = _raises("bad_field", bad)
    assert "POSE.x = " in text and "allowed: finite, -100000..100000 mm" in text
    with pytest.raises(ProtocolError, match="bad_field: POSE.x"):
        Pose(1, 2, value, 0, 0, 1, 0, 0, 0)


def test_bad_fields_name_field_and_rule() -> None:
    assert "POSE.t_us = 1000000; allowed: integer 0..999999 us" in _raises(
        "bad_field", POSE[:12] + struct.pack("<I", 1_000_000) + POSE[16:])
    assert "header byte 3 is 0x07; allowed: 0" in _raises("bad_field", _with_header(POSE, reserved=7))
    assert "POSE quaternion norm" in _raises("bad_field", POSE[:28] + struct.pack("<f", 0.5) + POSE[32:])
    assert "HELLO.flags = 4" in _raises("bad_field", HELLO[:10] + b"\x04" + HELLO[11:])
    hello = encode(Hello(PROTOCOL_VERSION, 0, "a" * 80, "", ""), 0)
    assert "HELLO.controller is 81 bytes; allowed: 0..80" in _raises(
        "bad_field", _with_header(hello[:11] + bytes([81]) + hello[12:] + b"x", length=len(hello) + 1))
    assert "REJECT.code = 9" in _raises("bad_field", encode(Reject(1, ""), 0)[:8] + b"\x09\x00")


def test_constructing_an_invalid_message_fails_the_same_way() -> None:
    with pytest.raises(ProtocolError, match=r"JOB_START.name: 81 bytes; allowed: 0..80 bytes"):
        JobStart(0, 0, 0, "x" * 81)
    with pytest.raises(ProtocolError, match="not ISO-8859-1"):
        Hold(1, "nozzle \u2192 clogged")
    with pytest.raises(ProtocolError, match="not an integer"):
        link.BeadEnd(0, 0, 0, True, 0.0, 0.0, 0.0)
    with pytest.raises(ProtocolError, match="BEAD_START.target_width = 0.0; allowed: finite, 0.01..1000 mm"):
        BeadStart(0, 0, 0, 1, 0.0, 1.0, 0, 1.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ProtocolError, match="bad_version"):
        Welcome(PROTOCOL_VERSION + 1, 1000)
    with pytest.raises(ProtocolError, match="bad_seq"):
        encode(Resume(), 2**32)
    with pytest.raises(ProtocolError, match=f"LAYER_START.event = {EVENT_WRAP}"):
        link.LayerStart(0, 0, EVENT_WRAP, 0)


def test_every_error_code_is_reachable() -> None:
    """The list of codes in protocol.py is the list the tests above exercise (and the doc lists)."""
    assert set(link.ERROR_CODES) == {"bad_length", "too_long", "unknown_type", "wrong_direction",
                                     "bad_version", "truncated", "trailing_bytes", "bad_field", "bad_seq"}


# --- streaming -----------------------------------------------------------------------------------------


def _stream(n: int = 40, seed: int = 3) -> tuple[bytes, list[Frame]]:
    rng = random.Random(seed)
    pool = samples()
    frames = [Frame(i, rng.choice(pool)) for i in range(n)]
    return b"".join(encode(m, s) for s, m in frames), frames


def test_byte_by_byte_and_random_chunks_give_the_same_frames() -> None:
    data, frames = _stream()
    decoder = FrameDecoder()
    got = [f for i in range(len(data)) for f in decoder.feed(data[i: i + 1])]
    assert got == frames and decoder.buffered == 0
    rng = random.Random(11)
    for _ in range(20):
        decoder, got, pos = FrameDecoder(), [], 0
        while pos < len(data):
            step = rng.randint(0, 300)
            got += decoder.feed(data[pos: pos + step])
            assert decoder.buffered < MAX_FRAME
            pos += step
        decoder.eof()
        assert got == frames


def test_an_error_keeps_the_good_frames_and_the_offset() -> None:
    data, frames = _stream(5)
    bad = _with_header(POSE, type_id=0x77)
    decoder = FrameDecoder()
    with pytest.raises(ProtocolError) as info:
        decoder.feed(data + bad + data)
    assert info.value.code == "unknown_type"
    assert info.value.decoded == frames and info.value.offset == len(data)
    assert f"(stream offset {len(data)})" in str(info.value)
    with pytest.raises(ProtocolError, match="unknown_type"):  # out of step: it stays failed
        decoder.feed(data)


def test_eof_mid_frame_is_truncated() -> None:
    decoder = FrameDecoder()
    assert decoder.feed(POSE[:30]) == [] and decoder.buffered == 30
    with pytest.raises(ProtocolError, match="truncated: stream ended 30 bytes into a frame"):
        decoder.eof()
    FrameDecoder().eof()  # a clean end is fine


def test_header_errors_come_before_the_body_arrives() -> None:
    """A garbage length or type fails at the 8th byte, not after waiting for up to 1 KiB."""
    with pytest.raises(ProtocolError, match="too_long"):
        FrameDecoder().feed(b"GET / HTTP/1.1\r\n"[:8])


# --- fuzzing: 4 x 2500 examples; only ProtocolError, never a hang, never more than one frame buffered ------


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(points, points[1:], strict=False)]


def _feed_all(chunks: list[bytes]) -> list[Frame]:
    decoder, out = FrameDecoder(), []
    try:
        for chunk in chunks:
            out += decoder.feed(chunk)
            assert decoder.buffered < MAX_FRAME
    except ProtocolError as err:
        assert err.code in link.ERROR_CODES and str(err)
        out += err.decoded
    return out


@pytest.mark.timeout(60)
@FUZZ
@given(st.binary(max_size=2048), st.lists(st.integers(0, 4096), max_size=12))
def test_fuzz_random_bytes(data: bytes, cuts: list[int]) -> None:
    for frame in _feed_all(_chunks(data, cuts)):
        assert isinstance(frame.message, Message)


MUTATIONS = st.sampled_from(["flip", "insert", "delete", "truncate", "length", "type"])


@pytest.mark.timeout(60)
@FUZZ
@given(st.lists(ANY_MESSAGE, min_size=1, max_size=6), st.lists(st.tuples(MUTATIONS, st.integers(0, 10**6),
                                                                         st.integers(0, 255)), max_size=4),
       st.lists(st.integers(0, 4096), max_size=8))
def test_fuzz_mutated_frames(msgs: list[Message], mutations: list, cuts: list[int]) -> None:
    data = bytearray(b"".join(encode(m, i) for i, m in enumerate(msgs)))
    for kind, where, value in mutations:
        i = where % (len(data) + 1)
        if kind == "flip" and i < len(data):
            data[i] ^= 1 << (value % 8)
        elif kind == "insert":
            data[i:i] = bytes([value])
        elif kind == "delete" and i < len(data):
            del data[i]
        elif kind == "truncate":
            del data[i:]
        elif kind == "length" and i + 1 < len(data):
            data[i: i + 2] = struct.pack("<H", value * 5)
        elif kind == "type" and i < len(data):
            data[i] = value
    decoded = _feed_all(_chunks(bytes(data), cuts))
    # whatever decoded is canonical: re-encoding gives back exactly the bytes it came from
    again = b"".join(encode(m, s) for s, m in decoded)
    assert again == bytes(data[: len(again)])


@pytest.mark.timeout(60)
@FUZZ
@given(st.lists(st.tuples(ANY_MESSAGE, st.integers(0, 2**32 - 1)), max_size=8),
       st.lists(st.integers(0, 4096), max_size=16))
def test_fuzz_valid_streams_decode_exactly(frames: list, cuts: list[int]) -> None:
    data = b"".join(encode(m, s) for m, s in frames)
    decoder, out = FrameDecoder(), []
    for chunk in _chunks(data, cuts):
        out += decoder.feed(chunk)
        assert decoder.buffered < MAX_FRAME
    decoder.eof()
    assert out == [(s, m) for m, s in frames]


@pytest.mark.timeout(60)
@FUZZ
@given(st.sampled_from(sorted(MESSAGES)), st.integers(0, MAX_FRAME + 8), st.binary(max_size=MAX_FRAME))
def test_fuzz_well_shaped_headers_random_bodies(type_id: int, length: int, body: bytes) -> None:
    """Headers that pass the first checks, so the fuzzing reaches every field decoder."""
    lo, hi = frame_size_range(MESSAGES[type_id])
    if length % 2:
        length = lo + length % (hi - lo + 1)  # half the cases exactly within the type's size range
    frame = struct.pack("<HBBI", length, type_id, 0, 1) + body[: max(0, length - HEADER_SIZE)]
    for seq, msg in _feed_all([frame]):
        assert encode(msg, seq) == frame[: len(encode(msg, seq))]


# --- helpers for peers ------------------------------------------------------------------------------------


def test_sequence_helpers() -> None:
    assert next_seq(2**32 - 1) == 0 and next_seq(5) == 6
    assert seq_distance(5, 5) == 0 and seq_distance(5, 8) == 3 and seq_distance(5, 4) == -1
    assert seq_distance(2**32 - 2, 1) == 3  # across the wrap
    assert seq_distance(EVENT_WRAP - 1, 0, modulus=EVENT_WRAP) == 1


def test_clip_text_always_gives_a_valid_text_field() -> None:
    assert clip_text("ok") == "ok"
    clipped = clip_text("nozzle \u2192 clogged\n" * 10)
    assert len(clipped) == MAX_TEXT and clipped.endswith("...") and "\n" not in clipped
    Hold(1, clipped)


# --- docs/protocol.md: tables and hex examples are what the code does --------------------------------------

_NAMESPACE = {name: getattr(link, name) for name in link.__all__}


def _doc_sections() -> dict[str, str]:
    text = DOC.read_text(encoding="utf-8")
    parts = re.split(r"^### ", text, flags=re.M)
    return {p.split()[0]: p for p in parts[1:]}


def _layout_rows(cls: type[Message]) -> list[tuple[str, str, str]]:
    """(offset, type, field) as the doc must show them: offsets after a text field count its length."""
    rows, fixed, variable = [], HEADER_SIZE, []
    for s in cls.FIELDS:
        offset = str(fixed) if not variable else f"{fixed}+" + "+".join(variable)
        rows.append((offset, s.wire.value, s.name))
        fixed += s.wire.size
        if s.wire is Wire.TEXT:
            variable.append(f"len({s.name})")
    return rows


@pytest.mark.parametrize("cls", MESSAGES.values(), ids=lambda c: c.NAME)
def test_doc_table_is_the_layout(cls: type[Message]) -> None:
    section = _doc_sections().get(cls.NAME)
    assert section is not None, f"docs/protocol.md has no '### {cls.NAME}' section"
    head = section.splitlines()[0]
    lo, hi = frame_size_range(cls)
    assert f"0x{cls.TYPE:02x}" in head and cls.DIRECTION.value.replace("->", " → ") in head, head
    assert (f"{lo} bytes" if lo == hi else f"{lo}..{hi} bytes") in head, head
    rows = [tuple(c.strip().strip("`") for c in line.split("|")[1:4])
            for line in section.splitlines() if re.match(r"\| *\d", line)]
    assert rows == _layout_rows(cls), f"the {cls.NAME} table in docs/protocol.md is not the layout"


def test_doc_examples_decode_to_what_the_doc_says() -> None:
    text = DOC.read_text(encoding="utf-8")
    pairs = re.findall(r"```hex\n(.*?)```\s*```python\n(.*?)```", text, flags=re.S)
    seen = set()
    for hex_text, python in pairs:
        frame = bytes.fromhex(" ".join(line.split("#")[0] for line in hex_text.splitlines()))
        expected = eval(python, dict(_NAMESPACE))  # noqa: S307 - our own doc
        assert decode(frame) == expected, f"docs/protocol.md example {python.strip()}"
        assert encode(expected.message, expected.seq) == frame
        seen.add(expected.message.NAME)
    assert seen == {c.NAME for c in MESSAGES.values()}, f"no example for {set(MESSAGES) - seen}"


def test_doc_states_the_limits_and_codes() -> None:
    text = DOC.read_text(encoding="utf-8")
    for fact in (f"version {PROTOCOL_VERSION}", f"{MAX_FRAME} bytes", f"{MAX_TEXT} bytes",
                 f"port {link.DEFAULT_PORT}", *(f"`{c}`" for c in link.ERROR_CODES)):
        assert fact in text, fact


@pytest.mark.parametrize(("t", "wire"), [
    (12.0, (12, 0)), (12.5, (12, 500_000)), (12.9999996, (12, 999_999)), (0.0000004, (0, 0)),
])
def test_robot_time_splits_into_the_wires_seconds_and_microseconds(t: float, wire) -> None:
    """A fraction that rounds up to a whole second stays in its second (999999 us): the
    simulated loop's twin wrapped it to 0 us, a message stamped a second in the past."""
    from cellctl.link.protocol import split_robot_time

    assert split_robot_time(t) == wire
