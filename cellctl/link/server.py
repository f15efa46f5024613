"""The daemon's side of the robot link: an asyncio TCP server the IRC5 calls into.

One robot session at a time. A caller not in `robot.allow` is refused (a fault). A new call
from the address of the open session supersedes it: the robot only calls when it has lost its
link, and waiting for the stale session to time out would delay the reconnect by seconds.
A call from another allowed address while a session is open is refused as BUSY. Every
malformed frame, flood, stall or version mismatch is a fault and closes the session cleanly;
the server keeps listening and the next good session works.

Poses go into the PoseBuffer, stamped with the PC time the bytes were read, and train the
ClockEstimator; job events go to `on_event`, in order with the poses.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from cellctl.aio import close_writer
from cellctl.config.schema import RobotSection
from cellctl.faults import FaultLog
from cellctl.link.allow import AllowList
from cellctl.link.clock import ClockEstimator, ClockEvent
from cellctl.link.codec import Frame, FrameDecoder, encode
from cellctl.link.pose_buffer import PoseBuffer, PoseSample
from cellctl.link.protocol import (
    EVENT_WRAP,
    PROTOCOL_VERSION,
    BeadGo,
    BeadStart,
    DaemonHeartbeat,
    Direction,
    FaultText,
    Hello,
    Hold,
    Message,
    Pose,
    ProtocolError,
    Reject,
    RejectCode,
    Resume,
    RobotHeartbeat,
    Welcome,
    clip_text,
    next_seq,
    seq_distance,
)
from cellctl.log import get_logger

log = get_logger("cellctl.link")

FLOOD_WINDOW_S = 0.5  # max_frame_rate_hz is held over any span this long
CLOSE_S = 1.0  # a session's socket is closed with this long for the peer to see it

# (seq, pc time read, pc time in the buffer, CPU seconds this thread spent in between)
Trace = Callable[[int, float, float, float], None]


@dataclass
class LinkMetrics:
    """What the status command and the store show about the link."""

    sessions: int = 0
    reconnects: int = 0
    refused: int = 0
    frames: int = 0
    poses: int = 0
    events: int = 0
    bytes: int = 0
    seq_gaps: int = 0
    lost_frames: int = 0
    duplicates: int = 0
    pose_gaps: int = 0
    connected: bool = False
    peer: str | None = None
    last_frame_pc: float | None = None
    pose_rate_hz: float = 0.0
    round_trip_ms: float | None = None
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=2000))  # recent read -> buffer, ms

    def snapshot(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "latency_ms"}
        return out | recent_latency(self.latency_ms)


def recent_latency(recent_ms: Iterable[float]) -> dict[str, float | None]:
    """A pose source's recent read-to-buffer latency, p50 and p99 in ms (None: no poses):
    what `cellctl status` and the daemon's last log line show for the link and for EGM."""
    lat = np.fromiter(recent_ms, dtype=float)
    if lat.size == 0:
        return {"latency_p50_ms": None, "latency_p99_ms": None}
    p50, p99 = np.percentile(lat, [50, 99])
    return {"latency_p50_ms": round(float(p50), 4), "latency_p99_ms": round(float(p99), 4)}


def pose_state(cfg: RobotSection, clock: ClockEstimator | None = None
               ) -> tuple[ClockEstimator, PoseBuffer]:
    """The clock estimate and pose buffer the link keeps, from `robot.*`: built here for the
    link and for whatever replays or simulates its inputs, so they all hold the same state."""
    clock = clock if clock is not None else ClockEstimator()
    return clock, PoseBuffer(capacity=max(int(cfg.history_s * 300), 256), clock=clock,
                             max_gap_s=cfg.gap_s)


class RobotLink:
    """Listens for the robot; owns the session, the pose buffer and the clock estimate."""

    def __init__(
        self,
        cfg: RobotSection,
        faults: FaultLog,
        *,
        buffer: PoseBuffer | None = None,
        clock: ClockEstimator | None = None,
        on_event: Callable[[Message], None] | None = None,
        on_frame: Callable[[float, Frame], None] | None = None,
        on_pose: Callable[[PoseSample], None] | None = None,
        on_session: Callable[[], None] | None = None,
        trace: Trace | None = None,
    ) -> None:
        self.cfg = cfg
        self.faults = faults
        # `is not None`: an empty PoseBuffer is falsy (it has a length), and `or` would drop it
        if buffer is None:
            clock, buffer = pose_state(cfg, clock)
        self.clock = clock if clock is not None else ClockEstimator()
        self.buffer = buffer
        self.on_event = on_event
        self.on_frame = on_frame
        self.on_pose = on_pose  # each sample as it went into the buffer (a recording's input)
        self.on_session = on_session  # a new session began (the buffer was told)
        self.trace = trace
        self.metrics = LinkMetrics()
        self._allowed = AllowList(cfg.allow)
        self._server: asyncio.Server | None = None
        self._session: _Session | None = None
        self._sessions_ever = 0
        # The robot waits after each BEAD_START for BEAD_GO. False: the link answers at once
        # (nobody here runs the flow); True: whoever does (the daemon's control loop, once
        # the flow is up) calls bead_go
        self.gates_bead_starts = False
        # Another pose source gives the poses while this says so (EGM, link/egm.py): this
        # link's poses then only train the clock
        self.poses_elsewhere: Callable[[], bool] | None = None

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, self.cfg.listen_host,
                                                  self.cfg.listen_port)
        log.info("robot_link_listening", host=self.cfg.listen_host, port=self.port)

    @property
    def port(self) -> int:
        assert self._server is not None, "start() first"
        return int(self._server.sockets[0].getsockname()[1])

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._session is not None:
            await self._session.close()
        self._session = None

    @property
    def serving(self) -> bool:
        """The listening socket is open (whether or not the robot is connected)."""
        return self._server is not None and self._server.is_serving()

    @property
    def connected(self) -> bool:
        return self._session is not None and self._session.welcomed

    # --- commands to the robot ------------------------------------------------------------------

    async def hold(self, fault_code: int, text: str) -> bool:
        return await self._send(Hold(fault_code, clip_text(text)))

    async def resume(self) -> bool:
        return await self._send(Resume())

    async def fault_text(self, fault_code: int, severity: int, text: str) -> bool:
        return await self._send(FaultText(fault_code, severity, clip_text(text)))

    def bead_go(self, bead_id: int) -> bool:
        """BEAD_GO now, from synchronous code (the control loop's step): written to the
        socket at once, a 12-byte frame. False when no robot is connected."""
        if not self.connected:
            return False
        assert self._session is not None
        return self._session.send_now(BeadGo(bead_id))

    async def _send(self, msg: Message) -> bool:
        """False when no robot is connected (the caller decides what that means)."""
        if not self.connected:
            return False
        assert self._session is not None
        return await self._session.send(msg)

    # --- sessions -------------------------------------------------------------------------------


    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        host = str(peer[0]) if peer else "?"
        if host not in self._allowed:
            self.metrics.refused += 1
            self.faults.raise_fault("LINK_REFUSED", f"connection from {host} (allowed: "
                                    f"{', '.join(self.cfg.allow)})", "connection closed")
            await close_writer(writer, CLOSE_S)
            return
        old = self._session
        if old is not None:
            if old.host != host:
                await _reject(writer, RejectCode.BUSY, f"robot {old.host} is connected")
                return
            self.faults.raise_fault("LINK_SUPERSEDED", f"new session from {host}",
                                    "previous session closed")
            await old.close()
        session = _Session(self, reader, writer, host)
        self._session = session
        self._sessions_ever += 1
        self.metrics.sessions += 1
        if self._sessions_ever > 1:
            self.metrics.reconnects += 1
        try:
            await session.run()
        finally:
            if self._session is session:
                self._session = None
                self.metrics.connected = False
                self.metrics.peer = None


class _Session:
    def __init__(self, link: RobotLink, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, host: str) -> None:
        self.link = link
        self.reader, self.writer, self.host = reader, writer, host
        self.decoder = FrameDecoder(accept=Direction.ROBOT_TO_DAEMON)
        self.tx_seq = 0
        self.rx_seq: int | None = None
        self.event_seq: int | None = None
        self.welcomed = False
        self._closed = False
        self._heartbeat: asyncio.Task | None = None
        self._hb_sent: dict[int, float] = {}
        self._window_start = time.monotonic()
        self._window_frames = 0
        self._recent: deque[tuple[float, int]] = deque()  # (read time, frames) in FLOOD_WINDOW_S
        self._recent_frames = 0
        self._last_robot_t: float | None = None
        self._cpu_read = 0.0
        self._clock_batch: list[tuple[float, float]] = []

    async def send(self, msg: Message) -> bool:
        if not self.send_now(msg):
            return False
        try:
            await self.writer.drain()
            return True
        except (ConnectionError, OSError):
            return False

    def send_now(self, msg: Message) -> bool:
        """Into the transport's buffer (it goes out at once unless the socket is full)."""
        if self._closed:
            return False
        try:
            self.writer.write(encode(msg, self.tx_seq))
        except (ConnectionError, OSError, RuntimeError):  # RuntimeError: a closed transport
            return False
        self.tx_seq = next_seq(self.tx_seq)
        return True

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._heartbeat is not None:
            self._heartbeat.cancel()
        await close_writer(self.writer, CLOSE_S)

    def _fault(self, code: str, detail: str, action: str = "session closed") -> None:
        self.link.faults.raise_fault(code, f"{detail} (robot {self.host})", action)

    async def run(self) -> None:
        cfg, m = self.link.cfg, self.link.metrics
        try:
            if not await self._handshake():
                return
            self._heartbeat = asyncio.create_task(self._beat(), name="robot-heartbeat")
            while not self._closed:
                try:
                    async with asyncio.timeout(cfg.receive_timeout_s):
                        data = await self.reader.read(65536)
                except TimeoutError:
                    self._fault("LINK_STALLED", f"nothing for {cfg.receive_timeout_s:g} s")
                    return
                t_read = time.monotonic()
                self._cpu_read = time.thread_time()
                if not data:
                    if self._closed:  # our own close (shutdown): not the robot's doing
                        return
                    try:
                        self.decoder.eof()
                    except ProtocolError as err:
                        self._fault("LINK_BAD_FRAME", f"{err}")
                        return
                    self._fault("LINK_LOST", "the robot closed the connection",
                                "waiting for the robot to call again")
                    return
                m.bytes += len(data)
                try:
                    frames = self.decoder.feed(data)
                except ProtocolError as err:
                    for frame in err.decoded:
                        self._dispatch(frame, t_read)
                    self._train_clock()
                    self._fault("LINK_BAD_FRAME", str(err))
                    return
                if self._flooding(len(frames), t_read):
                    return
                for frame in frames:
                    self._dispatch(frame, t_read)
                self._train_clock()
        except (ConnectionError, OSError) as err:
            if not self._closed:
                self._fault("LINK_LOST", f"connection error: {err}",
                            "waiting for the robot to call again")
        finally:
            await self.close()

    async def _handshake(self) -> bool:
        """HELLO within the timeout, in the daemon's protocol version; answer WELCOME."""
        cfg, m = self.link.cfg, self.link.metrics
        deadline = time.monotonic() + cfg.hello_timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                async with asyncio.timeout(max(left, 0.0)):
                    data = await self.reader.read(65536)
            except TimeoutError:
                self._fault("LINK_HANDSHAKE_TIMEOUT", f"no HELLO within {cfg.hello_timeout_s:g} s")
                return False
            if not data:
                self._fault("LINK_LOST", "closed before HELLO", "waiting for the robot to call again")
                return False
            t_read = time.monotonic()
            try:
                frames = self.decoder.feed(data)
            except ProtocolError as err:
                if err.code == "bad_version":
                    await self.send(Reject(int(RejectCode.VERSION), clip_text(str(err))))
                    self._fault("LINK_BAD_VERSION", str(err))
                else:
                    await self.send(Reject(int(RejectCode.PROTOCOL), clip_text(str(err))))
                    self._fault("LINK_BAD_FRAME", str(err))
                return False
            if not frames:
                continue
            first, rest = frames[0], frames[1:]
            if not isinstance(first.message, Hello):
                await self.send(Reject(int(RejectCode.PROTOCOL), "first frame must be HELLO"))
                self._fault("LINK_BAD_FRAME", f"first frame was {first.message.NAME}, not HELLO")
                return False
            hello = first.message
            self.rx_seq = next_seq(first.seq)
            heartbeat_ms = int(round(cfg.heartbeat_s * 1000))
            if not await self.send(Welcome(PROTOCOL_VERSION, heartbeat_ms)):
                return False
            self.welcomed = True
            m.connected, m.peer = True, self.host
            self.link.buffer.new_session()
            if self.link.on_session is not None:
                self.link.on_session()
            log.info("robot_connected", robot=self.host, controller=hello.controller,
                     robotware=hello.robotware, task=hello.motion_task, held=hello.held)
            if self.link.on_frame is not None:
                self.link.on_frame(t_read, first)
            for frame in rest:
                self._dispatch(frame, t_read)
            self._train_clock()
            return True

    def _flooding(self, n: int, now: float) -> bool:
        """More frames within the last FLOOD_WINDOW_S than max_frame_rate_hz allows, checked
        at every read: a burst is caught however the window's edges fall on it, and on a
        busy machine that reads it late (a check only at the window's end let a burst split
        across two windows, or one cut short by the session's end, pass)."""
        cfg = self.link.cfg
        self._window_frames += n
        span = now - self._window_start
        if span >= 0.5:  # the rate shown by `cellctl status`
            self.link.metrics.pose_rate_hz = self._window_frames / span
            self._window_start, self._window_frames = now, 0
        self._recent.append((now, n))
        self._recent_frames += n
        while self._recent[0][0] < now - FLOOD_WINDOW_S:
            self._recent_frames -= self._recent.popleft()[1]
        if self._recent_frames > cfg.max_frame_rate_hz * FLOOD_WINDOW_S:
            self._fault("LINK_FLOOD", f"{self._recent_frames} frames within {FLOOD_WINDOW_S:g} s "
                        f"(allowed <= {cfg.max_frame_rate_hz:g} frames/s)")
            return True
        return False

    def _dispatch(self, frame: Frame, t_read: float) -> None:
        link, m = self.link, self.link.metrics
        m.frames += 1
        m.last_frame_pc = t_read
        if link.on_frame is not None:
            link.on_frame(t_read, frame)
        assert self.rx_seq is not None
        gap = seq_distance(self.rx_seq, frame.seq)
        if gap < 0:
            m.duplicates += 1
            return  # a duplicate or a late frame: already past it
        if gap > 0:
            m.seq_gaps += 1
            m.lost_frames += gap
            self._fault("LINK_SEQUENCE_GAP", f"{gap} frame(s) missing before seq {frame.seq}",
                        "measurements near the gap flagged")
        self.rx_seq = next_seq(frame.seq)
        msg = frame.message
        if isinstance(msg, Pose):
            self._pose(msg, frame.seq, t_read)
        elif isinstance(msg, RobotHeartbeat):
            sent = self._hb_sent.pop(msg.echo_token, None)
            if sent is not None:
                m.round_trip_ms = (time.monotonic() - sent) * 1000.0
        elif msg.EVENT:
            self._event(msg)
        elif isinstance(msg, Hello):
            self._fault("LINK_BAD_FRAME", "HELLO in the middle of a session")

    def _pose(self, msg: Pose, seq: int, t_read: float) -> None:
        link, m = self.link, self.link.metrics
        robot_t = msg.robot_time
        if self._last_robot_t is not None and robot_t - self._last_robot_t > link.cfg.gap_s:
            m.pose_gaps += 1
        self._last_robot_t = robot_t
        # Into the buffer first: the clock estimate refits once per bin (a few hundred
        # microseconds) and nothing that stores the pose needs it.
        m.poses += 1
        self._clock_batch.append((robot_t, t_read))
        if link.poses_elsewhere is not None and link.poses_elsewhere():
            return
        sample = PoseSample(robot_t, t_read, np.array((msg.x, msg.y, msg.z)),
                            np.array((msg.q1, msg.q2, msg.q3, msg.q4)), seq)
        link.buffer.append(sample)
        if link.on_pose is not None:
            link.on_pose(sample)
        t_done = time.monotonic()
        m.latency_ms.append((t_done - t_read) * 1000.0)
        if link.trace is not None:
            link.trace(seq, t_read, t_done, time.thread_time() - self._cpu_read)

    def _train_clock(self) -> None:
        """Feed the clock estimate with the poses of one read, after they are all stored: its
        refit (once per 0.25 s bin) must not hold up poses that are waiting in the same read."""
        link = self.link
        for robot_t, t_read in self._clock_batch:
            if link.clock.update(robot_t, t_read) is ClockEvent.JUMP:
                jump = link.clock.last_jump
                self._fault("LINK_CLOCK_JUMP", f"robot clock moved by "
                            f"{jump.offset_change_s if jump else float('nan'):+.3f} s",
                            "pose history before the jump forgotten")
                if jump is not None:
                    link.buffer.forget_before(jump.pc_t)
        self._clock_batch.clear()

    def _event(self, msg: Message) -> None:
        link, m = self.link, self.link.metrics
        number = int(msg.event)  # type: ignore[attr-defined]
        if self.event_seq is not None:
            gap = seq_distance(self.event_seq, number, EVENT_WRAP)
            if gap < 0:
                m.duplicates += 1
                if isinstance(msg, BeadStart):  # sent again after a reconnect (>= 0.5 s of
                    # back-off: the flow is up): the robot still waits, its BEAD_GO was lost
                    self.send_now(BeadGo(msg.bead_id))
                return
        self.event_seq = (number + 1) % EVENT_WRAP
        m.events += 1
        log.info("robot_event", kind=msg.NAME, **{k: getattr(msg, k) for k in
                                                   ("bead_id", "layer", "name") if hasattr(msg, k)})
        if link.on_event is not None:
            link.on_event(msg)
        if isinstance(msg, BeadStart) and not link.gates_bead_starts:
            self.send_now(BeadGo(msg.bead_id))

    async def _beat(self) -> None:
        period = self.link.cfg.heartbeat_s
        token = 0
        while not self._closed:
            await asyncio.sleep(period)
            token = (token + 1) % 2**32
            self._hb_sent[token] = time.monotonic()
            if len(self._hb_sent) > 16:
                self._hb_sent.pop(next(iter(self._hb_sent)))
            if not await self.send(DaemonHeartbeat(token)):
                return


async def _reject(writer: asyncio.StreamWriter, code: RejectCode, reason: str) -> None:
    try:
        writer.write(encode(Reject(int(code), clip_text(reason)), 0))
        await writer.drain()
    except (ConnectionError, OSError):
        pass
    await close_writer(writer, CLOSE_S)
