"""The daemon's EGM receiver: the controller's measured pose at 250 Hz over UDP (issue 16).

A second pose source beside the socket link (server.py). The controller stamps each EgmRobot
with its own clock (`feedBack.time`, else the header's ms `tm`), which is not the clock the
RAPID link task stamps its poses and job events with (ClkRead). The job events stay on the
socket, so every pose in the buffer must be on the socket's robot clock. The receiver keeps
its own ClockEstimator (EGM stamp -> PC time, fitted on every datagram as the link's is) and
maps each EGM stamp through PC time into the link's robot time. Both maps are smoothed line
fits, so the controller's 4 ms cadence survives exactly and only the offset carries the two
fits' error (well under a millisecond once they have converged).

While the EGM stream is live (a pose stored within `robot.egm.stale_s`), the socket link's
poses only train its clock: EGM gives the poses. A stale stream is a fault, and the socket's
poses go into the buffer again until EGM is back. Nothing a datagram holds can crash the
receiver: a sender not in `robot.egm.allow`, a malformed or truncated message, the wrong
header type, a sequence gap, a duplicate or a late datagram are counted (and faulted, folded
by the fault log) and dropped.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.aio import cancel_and_wait
from cellctl.config.schema import EgmSection
from cellctl.faults import FaultLog
from cellctl.link.allow import AllowList
from cellctl.link.clock import ClockEstimator, ClockEvent
from cellctl.link.egm_messages import EgmDecodeError, EgmFeedback, decode_robot
from cellctl.link.pose_buffer import PoseBuffer, PoseSample
from cellctl.link.protocol import seq_distance
from cellctl.link.server import recent_latency
from cellctl.log import get_logger

log = get_logger("cellctl.link.egm")

RATE_WINDOW_S = 0.5  # the rate `cellctl status` shows is over this long
MAX_SKIP = 100_000  # a forward skip beyond this is a restarted stream, not datagrams lost
MAX_STAMP_OFF_S = 0.05  # a stamp this far off the controller clock's line is not believed
MAX_AGE_S = 1.0  # a pose stamped further than this from now (mapped) is not believed


@dataclass
class EgmMetrics:
    """What `cellctl status` shows under `egm`."""

    datagrams: int = 0
    poses: int = 0  # stored in the pose buffer
    bytes: int = 0
    unmapped: int = 0  # good, but no clock to map them yet (link or EGM clock not ready)
    refused: int = 0  # from a sender not in robot.egm.allow
    bad: dict[str, int] = field(default_factory=dict)  # by EgmDecodeError code
    seq_gaps: int = 0
    lost: int = 0
    duplicates: int = 0  # a sequence number seen already, or older: dropped
    clock_jumps: int = 0
    stale_events: int = 0
    live: bool = False
    peer: str | None = None
    rate_hz: float = 0.0
    last_pose_pc: float | None = None
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=2000))

    def snapshot(self, now: float | None = None) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k not in ("latency_ms", "bad")}
        out["bad"] = dict(self.bad)
        now = time.monotonic() if now is None else now
        out["age_s"] = None if self.last_pose_pc is None else round(now - self.last_pose_pc, 4)
        return out | recent_latency(self.latency_ms)


class EgmReceiver(asyncio.DatagramProtocol):
    """Listens on `robot.egm.port`; feeds `buffer` with poses on `link_clock`'s robot time."""

    def __init__(self, cfg: EgmSection, faults: FaultLog, buffer: PoseBuffer,
                 link_clock: ClockEstimator, *,
                 on_pose: Callable[[PoseSample], None] | None = None,
                 now: Callable[[], float] = time.monotonic,
                 trace: Callable[[int, float, float], None] | None = None) -> None:
        self.cfg = cfg
        self.trace = trace  # (seqno, PC time read, PC time in the buffer) of each pose stored
        self._now = now  # the PC clock a datagram is read on (a test's own clock)
        self.on_pose = on_pose  # each sample as it went into the buffer (a recording's input)
        self.faults = faults
        self.buffer = buffer
        self.link_clock = link_clock
        self.clock = ClockEstimator()  # EGM stamp -> PC time
        self.metrics = EgmMetrics()
        self._allowed = AllowList(cfg.allow)
        self._transport: asyncio.DatagramTransport | None = None
        self._watch: asyncio.Task[None] | None = None
        self._last_seq: int | None = None
        self._last_t: float | None = None  # the newest stored pose's stamp (EGM clock)
        # the first stamp's whole seconds: a line fit on 1.7e9 s loses its microseconds
        self._epoch: float | None = None
        # CellctlEgm.sys streams from JOB_START to JOB_END: silence outside a job is the
        # stream's end, not a fault (the daemon sets this from the job events)
        self.job_active = False
        self._window_start = now()
        self._window_poses = 0

    # --- lifecycle ------------------------------------------------------------------------

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: self, local_addr=(self.cfg.listen_host, self.cfg.port))
        self._watch = asyncio.create_task(self._watch_stale(), name="egm-stale-watch")
        log.info("egm_listening", host=self.cfg.listen_host, port=self.port)

    @property
    def port(self) -> int:
        assert self._transport is not None, "start() first"
        return int(self._transport.get_extra_info("sockname")[1])

    async def close(self) -> None:
        if self._watch is not None:
            await cancel_and_wait(self._watch)
        if self._transport is not None:
            self._transport.close()
        self._transport = self._watch = None

    def live(self) -> bool:
        """EGM gives the poses (the socket link's only train its clock)."""
        return self.metrics.live

    # --- datagrams ------------------------------------------------------------------------

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        t_read = self._now()
        m = self.metrics
        m.datagrams += 1
        m.bytes += len(data)
        host = str(addr[0])
        if host not in self._allowed:
            m.refused += 1
            self.faults.raise_fault("EGM_REFUSED", f"datagram from {host}:{addr[1]} (allowed: "
                                    f"{', '.join(self.cfg.allow)})", "datagram dropped")
            return
        try:
            fb = decode_robot(data)
        except EgmDecodeError as exc:
            m.bad[exc.code] = m.bad.get(exc.code, 0) + 1
            self.faults.raise_fault("EGM_BAD_DATAGRAM", f"from {host}: {exc} ({len(data)} "
                                    f"bytes)", "datagram dropped")
            return
        m.peer = host
        self._store(fb, t_read)

    def error_received(self, exc: Exception) -> None:  # an ICMP error on the socket: go on
        log.warning("egm_socket_error", error=f"{type(exc).__name__}: {exc}")

    def _count_sequence(self, seqno: int) -> None:
        """Count (and fault) the datagrams a forward skip of the sequence numbers lost. The
        order is decided by the controller's stamps, not by these: a sequence number that goes
        back with a newer stamp is a restarted stream (EGMReset), or follows one corrupted."""
        m = self.metrics
        if self._last_seq is not None:
            gap = seq_distance((self._last_seq + 1) & 0xFFFFFFFF, seqno)
            if 0 < gap <= MAX_SKIP:
                m.seq_gaps += 1
                m.lost += gap
                self.faults.raise_fault("EGM_SEQUENCE_GAP", f"{gap} datagram(s) missing before "
                                        f"seqno {seqno}", "poses around the gap interpolated")
        self._last_seq = seqno

    def _store(self, fb: EgmFeedback, t_read: float) -> None:
        m = self.metrics
        if self._epoch is None:  # feedBack.time counts from 1970: fit near zero instead
            self._epoch = float(int(fb.robot_t))
        egm_t = fb.robot_t - self._epoch
        event = self.clock.update(egm_t, t_read)
        if event is ClockEvent.JUMP:
            m.clock_jumps += 1
            self._last_t = None
            jump = self.clock.last_jump
            self.faults.raise_fault("EGM_CLOCK_JUMP", f"controller clock moved by "
                                    f"{jump.offset_change_s if jump else float('nan'):+.3f} s",
                                    "EGM timing re-learnt")
        elif (event is ClockEvent.REJECTED and self.clock.ready
              and abs(self.clock.to_pc(egm_t) - t_read) > MAX_STAMP_OFF_S):
            m.bad["implausible_time"] = m.bad.get("implausible_time", 0) + 1
            return  # a stamp off the controller's clock line (or the first of a jump)
        if self._last_t is not None and egm_t <= self._last_t:
            m.duplicates += 1  # a duplicate, or later than a newer one
            return
        self._count_sequence(fb.seqno)
        self._last_t = egm_t
        if not (self.clock.ready and self.link_clock.ready):
            m.unmapped += 1
            return
        robot_t = self.link_clock.to_robot(self.clock.to_pc(egm_t))
        if abs(robot_t - self.link_clock.to_robot(t_read)) > MAX_AGE_S:  # a wild stamp
            m.bad["implausible_time"] = m.bad.get("implausible_time", 0) + 1
            return
        sample = PoseSample(robot_t, t_read, np.array(fb.position_mm), np.array(fb.quat_wxyz),
                            fb.seqno)
        self.buffer.append(sample)
        if self.on_pose is not None:
            self.on_pose(sample)
        m.poses += 1
        m.last_pose_pc = t_read
        if not m.live:
            m.live = True
            log.info("egm_live", peer=m.peer)
        t_done = self._now()
        m.latency_ms.append((t_done - t_read) * 1000.0)
        if self.trace is not None:
            self.trace(fb.seqno, t_read, t_done)
        self._window_poses += 1
        span = t_read - self._window_start
        if span >= RATE_WINDOW_S:
            m.rate_hz = self._window_poses / span
            self._window_start, self._window_poses = t_read, 0

    # --- staleness ------------------------------------------------------------------------

    def check_stale(self, now: float) -> bool:
        """At `now` (PC monotonic): a live stream silent for stale_s is no longer live, and the
        socket's poses are used again; within a job that is a fault (stale), after it the
        stream's end. True when it just went."""
        m = self.metrics
        if not m.live or m.last_pose_pc is None or now - m.last_pose_pc <= self.cfg.stale_s:
            return False
        m.live = False
        m.rate_hz = 0.0
        if not self.job_active:
            log.info("egm_stopped", silent_s=round(now - m.last_pose_pc, 3))
            return True
        m.stale_events += 1
        self.faults.raise_fault("EGM_STALE", f"no EGM pose for {now - m.last_pose_pc:.3f} s "
                                f"(robot.egm.stale_s {self.cfg.stale_s:g})",
                                "poses from the socket link")
        return True

    async def _watch_stale(self) -> None:
        period = max(self.cfg.stale_s / 4.0, 0.005)
        while True:
            await asyncio.sleep(period)
            self.check_stale(self._now())
