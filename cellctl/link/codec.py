"""Bytes <-> messages for the robot link: whole-frame `encode`/`decode` and a streaming `FrameDecoder`.

Pure Python (struct), no I/O: the asyncio server and the fake robot feed it what the socket gave them.
Every rule broken raises ProtocolError with a code; the decoder never buffers more than one frame.
"""

from __future__ import annotations

import functools
import struct
from typing import NamedTuple

from cellctl.link.protocol import (
    HEADER_SIZE,
    MAX_FRAME,
    MAX_TEXT,
    MESSAGES,
    PROTOCOL_VERSION,
    SEQ_MOD,
    Direction,
    Message,
    ProtocolError,
    Wire,
    frame_size_range,
)

_HEADER = struct.Struct("<HBBI")  # length (whole frame), type, reserved (0), sequence
_VERSION = struct.Struct("<H")


class Frame(NamedTuple):
    """One decoded frame: its sequence number (per direction) and its message."""

    seq: int
    message: Message


def encode(msg: Message, seq: int) -> bytes:
    """The whole frame for `msg` with sequence number `seq` (0..2**32-1)."""
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < SEQ_MOD:
        raise ProtocolError("bad_seq", f"sequence number {seq!r}; allowed: integer 0..{SEQ_MOD - 1}")
    parts = []
    for spec in msg.FIELDS:
        value = getattr(msg, spec.name)
        if spec.wire is Wire.TEXT:
            raw = value.encode("latin-1")
            parts.append(bytes([len(raw)]) + raw)
        else:
            parts.append(struct.pack("<" + spec.wire.struct_code, value))
    body = b"".join(parts)
    return _HEADER.pack(HEADER_SIZE + len(body), msg.TYPE, 0, seq) + body


def decode(frame: bytes) -> Frame:
    """Exactly one whole frame; fewer bytes are `truncated`, more are `trailing_bytes`."""
    if len(frame) < HEADER_SIZE:
        raise ProtocolError("truncated", f"{len(frame)} bytes; a frame has at least a "
                            f"{HEADER_SIZE}-byte header")
    length, cls = _check_header(frame, None)
    if len(frame) < length:
        raise ProtocolError("truncated", f"{cls.NAME} frame says {length} bytes; only {len(frame)} given")
    if len(frame) > length:
        raise ProtocolError("trailing_bytes", f"{len(frame) - length} bytes after a {length}-byte "
                            f"{cls.NAME} frame")
    return _decode_frame(memoryview(frame), cls)


class FrameDecoder:
    """Turns a byte stream into frames, whatever the chunking; holds at most one partial frame.

    `accept` restricts the direction (the daemon accepts robot->daemon types only) so a peer that
    speaks the wrong side of the protocol fails fast with `wrong_direction`.
    """

    def __init__(self, accept: Direction | None = None) -> None:
        self._accept = accept
        self._buf = bytearray()
        self._consumed = 0  # stream offset of self._buf[0]
        self._error: ProtocolError | None = None

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame (always < MAX_FRAME)."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        """Every frame completed by `data`; raises ProtocolError (and stays failed) on a malformed one."""
        if self._error is not None:
            raise self._error
        self._buf += data
        view = memoryview(self._buf)
        out: list[Frame] = []
        pos = 0
        try:
            while len(view) - pos >= HEADER_SIZE:
                try:
                    length, cls = _check_header(view[pos:], self._accept)
                except ProtocolError as err:
                    raise _at(err, self._consumed + pos) from None
                if len(view) - pos < length:
                    break
                try:
                    out.append(_decode_frame(view[pos: pos + length], cls))
                except ProtocolError as err:
                    raise _at(err, self._consumed + pos) from None
                pos += length
        except ProtocolError as err:
            err.decoded = out
            self._error = err
            view.release()
            self._buf = bytearray()
            raise
        view.release()
        del self._buf[:pos]
        self._consumed += pos
        return out

    def eof(self) -> None:
        """The peer closed: a partial frame left over is `truncated`."""
        if self._error is None and self._buf:
            self._error = ProtocolError("truncated", f"stream ended {len(self._buf)} bytes into a frame",
                                        offset=self._consumed)
            raise self._error


def _at(err: ProtocolError, offset: int) -> ProtocolError:
    return ProtocolError(err.code, err.detail, offset=offset)


def _check_header(data: bytes | memoryview, accept: Direction | None) -> tuple[int, type[Message]]:
    """Length and class from the 8-byte header, rejecting all it can before the body arrives."""
    length, type_id, reserved, _seq = _HEADER.unpack_from(data)
    if length > MAX_FRAME:
        raise ProtocolError("too_long", f"frame length {length}; allowed: at most {MAX_FRAME} bytes")
    if length < HEADER_SIZE:
        raise ProtocolError("bad_length", f"frame length {length}; allowed: {HEADER_SIZE}..{MAX_FRAME} "
                            "(the length counts the whole frame, header included)")
    cls = MESSAGES.get(type_id)
    if cls is None:
        known = ", ".join(f"0x{t:02x} {c.NAME}" for t, c in sorted(MESSAGES.items()))
        raise ProtocolError("unknown_type", f"message type 0x{type_id:02x}; known: {known}")
    if accept is not None and cls.DIRECTION is not accept:
        raise ProtocolError("wrong_direction", f"0x{type_id:02x} {cls.NAME} is {cls.DIRECTION.value}; this "
                            f"end accepts {accept.value} messages only")
    if reserved:
        raise ProtocolError("bad_field", f"header byte 3 is 0x{reserved:02x}; allowed: 0 (reserved)")
    lo, hi = frame_size_range(cls)
    versioned = bool(cls.FIELDS) and cls.FIELDS[0].version
    if versioned and length >= HEADER_SIZE + _VERSION.size:
        return length, cls  # the version is checked first, then the size (another version may differ)
    if not lo <= length <= hi:
        sizes = f"{lo} bytes" if lo == hi else f"{lo}..{hi} bytes"
        raise ProtocolError("bad_length", f"{cls.NAME} frames are {sizes}; this one says {length}")
    return length, cls


def _decode_frame(frame: memoryview, cls: type[Message]) -> Frame:
    """A whole frame of a known class, its size already within the type's bounds (unless versioned)."""
    length = len(frame)
    seq = _HEADER.unpack_from(frame)[3]
    fields = cls.FIELDS
    if fields and fields[0].version:
        (version,) = _VERSION.unpack_from(frame, HEADER_SIZE)
        if version != PROTOCOL_VERSION:
            raise ProtocolError("bad_version", f"{cls.NAME} speaks protocol version {version}; this side "
                                f"speaks {PROTOCOL_VERSION}")
        lo, hi = frame_size_range(cls)
        if not lo <= length <= hi:
            sizes = f"{lo} bytes" if lo == hi else f"{lo}..{hi} bytes"
            raise ProtocolError("bad_length", f"{cls.NAME} frames are {sizes}; this one says {length}")
    fixed = _fixed_body(cls)
    if fixed is not None:  # no text: one struct for the whole body (the size was checked)
        return Frame(seq, cls(*fixed.unpack_from(frame, HEADER_SIZE)))
    values = []
    pos = HEADER_SIZE
    for spec in fields:
        if pos + spec.wire.size > length:
            raise ProtocolError("truncated", f"{cls.NAME}.{spec.name} runs past the end of a "
                                f"{length}-byte frame")
        if spec.wire is Wire.TEXT:
            n = frame[pos]
            pos += 1
            if n > MAX_TEXT:
                raise ProtocolError("bad_field", f"{cls.NAME}.{spec.name} is {n} bytes; "
                                    f"allowed: 0..{MAX_TEXT}")
            if pos + n > length:
                raise ProtocolError("truncated", f"{cls.NAME}.{spec.name} says {n} bytes; only "
                                    f"{length - pos} left in the frame")
            values.append(bytes(frame[pos: pos + n]).decode("latin-1"))
            pos += n
        else:
            values.append(struct.unpack_from("<" + spec.wire.struct_code, frame, pos)[0])
            pos += spec.wire.size
    if pos != length:
        raise ProtocolError("trailing_bytes", f"{length - pos} bytes after the last field of {cls.NAME}")
    return Frame(seq, cls(*values))


@functools.cache
def _fixed_body(cls: type[Message]) -> struct.Struct | None:
    if any(spec.wire is Wire.TEXT for spec in cls.FIELDS):
        return None
    return struct.Struct("<" + "".join(spec.wire.struct_code for spec in cls.FIELDS))
