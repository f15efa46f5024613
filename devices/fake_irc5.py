"""A fake ABB IRC5 that speaks exactly the bytes the RAPID modules send (cellctl.link's one
protocol definition), as a TCP client, the way CellctlLink.sys does: it calls the daemon,
says HELLO, streams POSE at a fixed rate stamped with its own (offset, drifting) clock, sends
job events in order between poses, answers heartbeats, honours HOLD at bead starts, and
reconnects with a back-off when the link breaks.

Faults on demand (`FAULTS`): drop the link, stall, send garbage, reorder or duplicate a frame,
jump the clock (as a program restart does), flood, speak another protocol version.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from dataclasses import dataclass, field

from cellctl.aio import cancel_and_wait, close_writer
from cellctl.link.codec import FrameDecoder, encode
from cellctl.link.motion import MotionEvent, Trajectory
from cellctl.link.protocol import (
    FLAG_HELD,
    FLAG_JOB_ACTIVE,
    PROTOCOL_VERSION,
    BeadGo,
    DaemonHeartbeat,
    Direction,
    Hello,
    Hold,
    Message,
    Pose,
    ProtocolError,
    Reject,
    Resume,
    RobotHeartbeat,
    Welcome,
    next_seq,
    split_robot_time,
)
from devices.fake_egm import FakeEgmConfig, FakeEgmStream

FAULTS = ("drop", "stall", "garbage", "out-of-order", "duplicate", "clock-jump", "flood",
          "bad-version")


@dataclass
class FakeRobotConfig:
    host: str = "127.0.0.1"
    port: int = 5115
    rate_hz: float = 250.0
    jitter_s: float = 0.0  # each frame leaves up to this long after it was stamped (uniform)
    clock_offset_s: float = 1234.5  # robot clock = PC clock * (1 + skew) - offset, at start
    skew_ppm: float = 30.0
    time_scale: float = 1.0  # > 1 runs the job faster than real time (tests)
    faults: tuple[str, ...] = ()
    fault_at: float = 0.4  # fraction of the job at which a fault strikes
    linger_s: float = 0.2  # keep streaming at rest after the job before closing
    # after the job, keep the link open and stream the rest pose until cancelled, as the
    # shipped CellctlLink task does between jobs (the simulated cell); else hang up
    stay_connected: bool = False
    # after a session that broke, the link task waits this long before calling again, as
    # CellctlLink.sys does (its back-off starts at 0.5 s)
    reconnect_delay_s: float = 0.5
    controller: str = "FAKE-IRC5"
    seed: int = 0
    # after each BEAD_START the program waits for BEAD_GO this long at most, standing on the
    # bead's first point (CellctlBeadStart's GO_WAIT_S); 0: it does not wait
    go_wait_s: float = 1.0
    # the controller's EGM position stream beside the socket link (devices/fake_egm.py)
    egm: FakeEgmConfig | None = None


@dataclass
class FakeReport:
    poses: int = 0
    events: int = 0
    sessions: int = 0
    rejected: list[str] = field(default_factory=list)
    reconnect_ms: list[float] = field(default_factory=list)  # connect() called -> WELCOME read
    holds: int = 0
    go_waits_s: list[float] = field(default_factory=list)  # BEAD_START to BEAD_GO, each bead
    go_timeouts: int = 0  # beads started without BEAD_GO, after go_wait_s
    stamps: list[tuple[int, float, float]] = field(default_factory=list)  # (seq, robot t, pc sent)
    truth: list[tuple[float, float]] = field(default_factory=list)  # (robot t, pc stamped)


class FakeIRC5:
    def __init__(self, trajectory: Trajectory, cfg: FakeRobotConfig, *, keep_stamps: bool = False):
        unknown = set(cfg.faults) - set(FAULTS)
        if unknown:
            raise ValueError(f"unknown fault(s) {', '.join(sorted(unknown))}; allowed: "
                             f"{', '.join(FAULTS)}")
        self.traj, self.cfg = trajectory, cfg
        self.keep_stamps = keep_stamps
        self.report = FakeReport()
        self._rng = random.Random(cfg.seed)
        self._held = False
        self._resumed = asyncio.Event()
        self._clock_jump = 0.0
        self._t0 = 0.0
        # (bead id, PC time, program time) of the wait going on
        self._wait: tuple[int, float, float] | None = None
        self._waits: list[tuple[float, float]] = []  # (program time, PC s) of each wait over
        self.job_done = asyncio.Event()  # the job ran through (and its linger)
        self.egm: FakeEgmStream | None = None  # the EGM stream, once run() started it

    # --- the robot's clock -------------------------------------------------------------------

    def robot_time(self, pc_t: float) -> float:
        return (pc_t - self._t0) * (1.0 + self.cfg.skew_ppm * 1e-6) + self.cfg.clock_offset_s \
            + self._clock_jump

    def job_time(self, pc_t: float) -> float:
        """The job's clock, waits included (program_time stands still in them): the time the
        cell's physics run on, a valve's lag and a hose's delay going on while the robot
        waits."""
        return (pc_t - self._t0) * self.cfg.time_scale + float(self.traj.t[0])

    def program_time(self, pc_t: float) -> float:
        """Where in the job the program is, in trajectory time: it stands still while it waits
        for BEAD_GO."""
        waited = sum(w for _, w in self._waits)
        if self._wait is not None:
            waited += max(pc_t - self._wait[1], 0.0)
        return (pc_t - self._t0 - waited) * self.cfg.time_scale + float(self.traj.t[0])

    def pc_time(self, program_t: float) -> float:
        """When (PC clock) the program is (or was) at trajectory time `program_t`: program_time's
        inverse, counting the waits that ended before it got there."""
        waited = sum(w for at, w in self._waits if at < program_t)
        return self._t0 + waited + (program_t - float(self.traj.t[0])) / self.cfg.time_scale

    def _wait_for_go(self, bead_id: int, pc_t: float, program_t: float) -> None:
        """The program stands at `program_t` (the bead's start) from `pc_t` on."""
        if self.cfg.go_wait_s > 0:
            self._wait = (bead_id, pc_t, program_t)

    def _go(self, pc_t: float, bead_id: int | None) -> None:
        """BEAD_GO for `bead_id` (None: the wait timed out): the program moves on."""
        if self._wait is None or (bead_id is not None and bead_id != self._wait[0]):
            return
        waited = max(pc_t - self._wait[1], 0.0)
        self._waits.append((self._wait[2], waited))  # the event's own time: not counted
        # for itself by pc_time (a float's rounding of program_time(pc) once was)
        self._wait = None
        if bead_id is None:
            self.report.go_timeouts += 1
        else:
            self.report.go_waits_s.append(waited)

    # --- sessions ------------------------------------------------------------------------------

    async def run(self) -> FakeReport:
        """Run the job once through, reconnecting as needed; return what happened."""
        self._t0 = time.monotonic()
        if self.cfg.egm is None:
            return await self._run_link()
        self.egm = FakeEgmStream(self.cfg.egm, keep_stamps=self.keep_stamps)
        egm = asyncio.create_task(self.egm.run(self), name="fake-egm")
        try:
            return await self._run_link()
        finally:
            await cancel_and_wait(egm)

    async def _run_link(self) -> FakeReport:
        events = list(self.traj.events)
        pending_faults = list(self.cfg.faults)
        backoff = 0.05
        done = False
        while not done:
            t_call = time.monotonic()
            try:
                reader, writer = await asyncio.open_connection(self.cfg.host, self.cfg.port)
            except OSError:
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, 1.0)
                continue
            session = _Session(self, reader, writer)
            try:
                welcomed = await session.hello("bad-version" in pending_faults)
                if "bad-version" in pending_faults:
                    pending_faults.remove("bad-version")
                if not welcomed:
                    await session.close()
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, 1.0)
                    continue
                self.report.sessions += 1
                if self.report.sessions > 1:
                    self.report.reconnect_ms.append((time.monotonic() - t_call) * 1000.0)
                backoff = 0.05
                done = await session.stream(events, pending_faults)
            except (ConnectionError, OSError):
                pass
            finally:
                await session.close()
            if not done:
                await asyncio.sleep(self.cfg.reconnect_delay_s)
        return self.report


class _Session:
    def __init__(self, robot: FakeIRC5, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter) -> None:
        self.robot, self.reader, self.writer = robot, reader, writer
        self.seq = 0
        self.event_no = 0
        self.decoder = FrameDecoder(accept=Direction.DAEMON_TO_ROBOT)
        self._rx: asyncio.Task | None = None
        self._lost = False
        self._stalled = False

    async def close(self) -> None:
        if self._rx is not None:
            self._rx.cancel()
        await close_writer(self.writer, 1.0)

    def _frame(self, msg: Message) -> bytes:
        data = encode(msg, self.seq)
        self.seq = next_seq(self.seq)
        return data

    async def hello(self, bad_version: bool) -> bool:
        flags = FLAG_HELD if self.robot._held else 0
        hello = Hello(PROTOCOL_VERSION, flags, self.robot.cfg.controller, "6.13.00", "T_ROB1")
        data = self._frame(hello)
        if bad_version:  # HELLO's version field sits right after the 8-byte header
            data = data[:8] + (PROTOCOL_VERSION + 1).to_bytes(2, "little") + data[10:]
        self.writer.write(data)
        await self.writer.drain()
        while True:
            async with asyncio.timeout(5.0):
                chunk = await self.reader.read(4096)
            if not chunk:
                return False
            for frame in self.decoder.feed(chunk):
                if isinstance(frame.message, Welcome):
                    self._rx = asyncio.create_task(self._receive())
                    return True
                if isinstance(frame.message, Reject):
                    self.robot.report.rejected.append(frame.message.reason)
                    return False

    async def _receive(self) -> None:
        try:
            while True:
                chunk = await self.reader.read(4096)
                if not chunk:
                    self._lost = True
                    return
                for frame in self.decoder.feed(chunk):
                    msg = frame.message
                    if isinstance(msg, DaemonHeartbeat) and not self._stalled:
                        t = self.robot.robot_time(time.monotonic())
                        flags = (FLAG_HELD if self.robot._held else 0) | FLAG_JOB_ACTIVE
                        self.writer.write(self._frame(RobotHeartbeat(int(t), int((t % 1) * 1e6),
                                                                     msg.token, flags)))
                    elif isinstance(msg, Hold):
                        self.robot._held = True
                        self.robot._resumed.clear()
                        self.robot.report.holds += 1
                    elif isinstance(msg, Resume):
                        self.robot._held = False
                        self.robot._resumed.set()
                    elif isinstance(msg, BeadGo):
                        self.robot._go(time.monotonic(), msg.bead_id)
        except (ConnectionError, OSError, ProtocolError, asyncio.CancelledError):
            self._lost = True

    def _stamp(self, pc_t: float) -> tuple[int, int, float]:
        t = self.robot.robot_time(pc_t)
        return (*split_robot_time(t), t)

    def _event_message(self, ev: MotionEvent, t_s: int, t_us: int) -> Message:
        n = self.event_no
        self.event_no += 1
        return self.robot.traj.event_message(ev, t_s, t_us, n,
                                             time_scale=self.robot.cfg.time_scale)

    async def stream(self, events: list[MotionEvent], faults: list[str]) -> bool:
        """Stream poses (and due events) until the job is done (True) or the link breaks."""
        robot, cfg, traj = self.robot, self.robot.cfg, self.robot.traj
        period = 1.0 / cfg.rate_hz
        t_end = float(traj.t[-1])
        fault_time = float(traj.t[0]) + cfg.fault_at * (t_end - float(traj.t[0]))
        next_tick = time.monotonic()
        last_pc_t = -math.inf  # the previous tick's stamp
        while True:
            now = time.monotonic()
            if now < next_tick:
                await asyncio.sleep(next_tick - now)
            next_tick += period
            if self._lost:
                return False
            # Network jitter, exactly and without sleeping (an event-loop sleep is only good to
            # a millisecond): this frame was stamped a random while before it leaves now.
            pc_t = time.monotonic() - (self.robot._rng.uniform(0.0, cfg.jitter_s)
                                       if cfg.jitter_s > 0 else 0.0)
            prog = robot.program_time(pc_t)
            if faults and prog >= fault_time:
                fault = faults.pop(0)
                if await self._inject(fault):
                    return False
            t_s, t_us, t_robot = self._stamp(pc_t)
            frames = []
            wait = robot._wait
            if wait is not None and pc_t - wait[1] >= cfg.go_wait_s:
                robot._go(wait[1] + cfg.go_wait_s, None)  # no BEAD_GO: it goes anyway
                prog = robot.program_time(pc_t)
            while robot._wait is None and events and events[0].t <= prog:
                ev = events[0]
                if ev.kind == "bead_start" and robot._held:
                    break  # a hold is honoured at the next bead start
                events.pop(0)
                # stamped when it happened, not when this tick carries it. (RAPID's link task
                # stamps an event at the first cycle that sees it, up to a cycle late or more
                # when that task is held up; the position the event carries, read by the motion
                # task at the point, keeps the bead's arc length where it is either way.) An
                # event due before the last tick was held back (a hold): stamped now.
                ev_pc = robot.pc_time(ev.t)
                at = ev_pc if ev_pc > last_pc_t else pc_t
                ev_s, ev_us, _ = self._stamp(at)
                frames.append(self._event_message(ev, ev_s, ev_us))
                robot.report.events += 1
                if ev.kind == "bead_start":  # it stands on the first point until BEAD_GO
                    robot._wait_for_go(ev.bead.id, at, ev.t)  # type: ignore[union-attr]
                    prog = robot.program_time(pc_t)
            last_pc_t = pc_t
            pos = traj.position_at(min(prog, t_end))
            frames.append(Pose(t_s, t_us, *map(float, pos), *map(float, traj.orientation[0])))
            self.writer.write(b"".join(self._frame(m) for m in frames))
            sent = time.monotonic()
            robot.report.poses += 1
            if robot.keep_stamps:
                robot.report.stamps.append((self.seq - 1, t_robot, sent))
                robot.report.truth.append((t_robot, pc_t))
            await self.writer.drain()
            if not events and prog >= t_end + cfg.linger_s * cfg.time_scale:
                robot.job_done.set()
                if not cfg.stay_connected:
                    return True

    async def _inject(self, fault: str) -> bool:
        """Apply a fault; True when it ends the session (the robot will call again)."""
        w = self.writer
        if fault == "drop":
            return True
        if fault == "stall":  # the whole background task hangs: no poses, no heartbeat answers
            self._stalled = True
            await asyncio.sleep(2.0)
            self._stalled = False
            return False
        if fault == "garbage":
            w.write(bytes(self.robot._rng.randrange(256) for _ in range(64)))
            return False
        if fault in ("out-of-order", "duplicate"):
            t_s, t_us, _ = self._stamp(time.monotonic())
            pose = Pose(t_s, t_us, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
            a = encode(pose, self.seq)
            b = encode(pose, next_seq(self.seq))
            self.seq = next_seq(next_seq(self.seq))
            w.write(b + a if fault == "out-of-order" else a + a + b)
            return False
        if fault == "clock-jump":
            self.robot._clock_jump = -self.robot.robot_time(time.monotonic()) + 0.5
            return False
        if fault == "flood":
            t_s, t_us, _ = self._stamp(time.monotonic())
            pose = Pose(t_s, t_us, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
            for _ in range(20000):
                w.write(self._frame(pose))
            await w.drain()
            return False
        return False
