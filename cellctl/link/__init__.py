"""The robot link: the wire protocol between the RAPID modules on the IRC5 and the daemon.

The robot is the TCP client (rapid/CellctlLink.sys); the daemon listens. `protocol.py` (limits, type
ids, message layouts) and `codec.py` (bytes <-> messages) are the one definition of the bytes;
docs/protocol.md describes them byte by byte and rapid/CellctlProto.sys is generated from them. The
asyncio server and the fake IRC5 build on the API below (re-exported here) and do their own I/O:

    from cellctl.link import FrameDecoder, Direction, Welcome, encode, PROTOCOL_VERSION

    decoder = FrameDecoder(accept=Direction.ROBOT_TO_DAEMON)   # the daemon's side
    for seq, msg in decoder.feed(chunk):                       # any chunking; returns whole frames
        ...
    writer.write(encode(Welcome(PROTOCOL_VERSION, 1000), seq=0))  # a whole frame

Messages are frozen dataclasses, one per type (robot->daemon: Hello, Pose, RobotHeartbeat, JobStart,
JobEnd, LayerStart, BeadStart, BeadEnd; daemon->robot: Welcome, Reject, DaemonHeartbeat, Hold, Resume,
BeadGo, FaultText). Constructing one validates every field (bounds, finite floats, text <= 80
ISO-8859-1 bytes) and rounds floats to float32, so `decode(encode(m, s)) == (s, m)` for every message
that exists.

- `encode(msg, seq) -> bytes`: the whole frame; `seq` is the sender's u32 counter for this direction
  (starts at 0 with HELLO / WELCOME, +1 per frame, wraps; `next_seq`).
- `decode(frame) -> Frame`: exactly one frame.
- `FrameDecoder(accept=None).feed(data) -> list[Frame]`: a `Frame` is a `(seq, message)` named tuple.
  It holds at most one partial frame (`buffered < MAX_FRAME`); `eof()` raises if the peer closed
  mid-frame. On a malformed frame it raises ProtocolError and stays failed: close the connection.
- `ProtocolError(ValueError)`: `.code` is one of ERROR_CODES ("bad_length", "too_long",
  "unknown_type", "wrong_direction", "bad_version", "truncated", "trailing_bytes", "bad_field",
  "bad_seq"); the text names what was wrong and what is allowed; `.decoded` has the good frames of the
  same feed() before the bad one; `.offset` is the bad frame's stream offset.
- `seq_distance(expected, got)`: 0 in order, > 0 frames missing, < 0 duplicate/out of order (also for
  event numbers with `modulus=EVENT_WRAP`).
- `clip_text(s)`: any string made into a valid text field (for REJECT / HOLD / FAULT_TEXT).
- Constants: PROTOCOL_VERSION, MAX_FRAME, HEADER_SIZE, MAX_TEXT, DEFAULT_PORT, DEFAULT_HEARTBEAT_MS,
  FLAG_HELD, FLAG_JOB_ACTIVE; enums Severity, RejectCode, Direction; `MESSAGES` maps type id -> class.

A session: the robot sends HELLO (a version mismatch raises `bad_version` in the decoder: answer
REJECT(RejectCode.VERSION, clip_text(str(err))) and close); the daemon answers WELCOME; then the robot
streams POSE at ~250 Hz with job events in order between them, and answers every DAEMON_HEARTBEAT at
once with a ROBOT_HEARTBEAT echoing its token. HOLD / RESUME / FAULT_TEXT go to the robot at any time.
"""

from cellctl.link.codec import Frame, FrameDecoder, decode, encode
from cellctl.link.protocol import (
    DEFAULT_HEARTBEAT_MS,
    DEFAULT_PORT,
    ERROR_CODES,
    EVENT_WRAP,
    FLAG_HELD,
    FLAG_JOB_ACTIVE,
    HEADER_SIZE,
    MAX_FRAME,
    MAX_TEXT,
    MESSAGES,
    PROTOCOL_VERSION,
    BeadEnd,
    BeadGo,
    BeadStart,
    DaemonHeartbeat,
    Direction,
    FaultText,
    Hello,
    Hold,
    JobEnd,
    JobStart,
    LayerStart,
    Message,
    Pose,
    ProtocolError,
    Reject,
    RejectCode,
    Resume,
    RobotHeartbeat,
    Severity,
    Welcome,
    clip_text,
    next_seq,
    seq_distance,
)

__all__ = [
    "DEFAULT_HEARTBEAT_MS", "DEFAULT_PORT", "ERROR_CODES", "EVENT_WRAP", "FLAG_HELD", "FLAG_JOB_ACTIVE",
    "HEADER_SIZE", "MAX_FRAME", "MAX_TEXT", "MESSAGES", "PROTOCOL_VERSION",
    "BeadEnd", "BeadGo", "BeadStart", "DaemonHeartbeat", "Direction", "FaultText", "Frame", "FrameDecoder",
    "Hello", "Hold", "JobEnd", "JobStart", "LayerStart", "Message", "Pose", "ProtocolError", "Reject",
    "RejectCode", "Resume", "RobotHeartbeat", "Severity", "Welcome",
    "clip_text", "decode", "encode", "next_seq", "seq_distance",
]
