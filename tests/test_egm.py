"""EGM position streaming (issue 16): the EgmRobot definitions, the receiver's handling of every
kind of bad datagram, the mapping of the controller's stamps onto the socket link's clock, the
fallback to the socket's poses when the stream goes stale, and the fake IRC5's stream through
a real daemon."""

from __future__ import annotations

import asyncio
import contextlib
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.config import load_settings
from cellctl.faults import FaultLog
from cellctl.link.clock import ClockEstimator
from cellctl.link.egm import EgmReceiver
from cellctl.link.egm_messages import (
    MSGTYPE_CORRECTION,
    EgmDecodeError,
    EgmRobot,
    decode_robot,
    encode_robot,
)
from cellctl.link.motion import plan_job
from cellctl.link.pose_buffer import PoseBuffer
from cellctl.service.daemon import CellDaemon
from cellctl.sim.scenarios import cell_job
from devices.fake_egm import FakeEgmConfig
from devices.fake_irc5 import FakeIRC5, FakeRobotConfig

CONTROLLER = ("127.0.0.1", 40000)
Q = (1.0, 0.0, 0.0, 0.0)


def _datagram(seq: int, t: float, x: float = 0.0, **kw) -> bytes:
    return encode_robot(seq, int(t * 1000), (x, 2.0, 3.0), Q, t, **kw)


# --- the message definitions --------------------------------------------------------------


def test_a_datagram_round_trips_with_the_controllers_stamp_and_pose():
    fb = decode_robot(encode_robot(7, 123456, (1.5, -2.0, 300.25), (0.0, 1.0, 0.0, 0.0),
                                   1.7e9 + 0.123456))
    assert (fb.seqno, fb.tm_ms) == (7, 123456)
    assert fb.robot_t == pytest.approx(1.7e9 + 0.123456, abs=1e-6)
    assert fb.position_mm == (1.5, -2.0, 300.25) and fb.quat_wxyz == (0.0, 1.0, 0.0, 0.0)


def test_the_field_numbers_are_abbs():
    """Hand-encoded wire bytes (tag = field << 3 | wire type) decode to the fields ABB's
    egm.proto numbers: header 1 {seqno 1, tm 2, mtype 3}, feedBack 2 {cartesian 2 {pos 1,
    orient 2}, time 4 {sec 1, usec 2}}."""
    import struct

    def ld(field: int, body: bytes) -> bytes:
        return bytes([field << 3 | 2, len(body)]) + body

    def dbl(field: int, v: float) -> bytes:
        return bytes([field << 3 | 1]) + struct.pack("<d", v)

    header = bytes([1 << 3, 9, 2 << 3, 100, 3 << 3, 2])  # seqno 9, tm 100, mtype DATA
    pos = dbl(1, 10.0) + dbl(2, 20.0) + dbl(3, 30.0)
    orient = dbl(1, 1.0) + dbl(2, 0.0) + dbl(3, 0.0) + dbl(4, 0.0)
    clock = bytes([1 << 3, 5, 2 << 3, 0x90, 0x4E])  # sec 5, usec 10000 (varint)
    feedback = ld(2, ld(1, pos) + ld(2, orient)) + ld(4, clock)
    fb = decode_robot(ld(1, header) + ld(2, feedback))
    assert (fb.seqno, fb.tm_ms, fb.position_mm) == (9, 100, (10.0, 20.0, 30.0))
    assert fb.robot_t == pytest.approx(5.01)


def test_fields_cellctl_does_not_define_are_skipped():
    """A real controller sends motor state, MCI state, utilization, ...: not defined here."""
    extra = bytes([4 << 3 | 2, 2, 1 << 3, 1]) + bytes([10 << 3 | 1]) + b"\x00" * 8
    assert decode_robot(_datagram(1, 5.0) + extra).seqno == 1


@pytest.mark.parametrize(("data", "code"), [
    (b"\xff\xff\xff", "malformed"),
    (b"", "no_header"),
    (_datagram(1, 5.0, mtype=MSGTYPE_CORRECTION), "wrong_type"),
    (b"\x00" * 5000, "too_long"),
    (_datagram(1, 5.0, x=float("nan")), "bad_field"),
    (_datagram(1, 5.0, x=1e9), "bad_field"),
])
def test_each_bad_datagram_gets_its_named_error(data, code):
    with pytest.raises(EgmDecodeError) as err:
        decode_robot(data)
    assert err.value.code == code and str(err.value)


def test_a_joint_only_stream_is_refused_naming_egmactpose():
    msg = EgmRobot()
    msg.header.seqno, msg.header.mtype = 1, 2
    msg.feedBack.joints.joints.extend([0.0] * 6)
    with pytest.raises(EgmDecodeError, match="EGMActPose") as err:
        decode_robot(msg.SerializeToString())
    assert err.value.code == "no_pose"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_only_ever_raise_the_named_error(data):
    with contextlib.suppress(EgmDecodeError):
        decode_robot(data)


# --- the receiver, on a clock the test controls -------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _receiver(**egm: object) -> tuple[EgmReceiver, _Clock, FaultLog]:
    cfg = load_settings(None, [f"robot.egm.{k}={v}" for k, v in egm.items()]).robot.egm
    clock, faults = _Clock(), FaultLog()
    link_clock = ClockEstimator()
    buffer = PoseBuffer(capacity=4096, clock=link_clock, max_gap_s=0.05)
    rx = EgmReceiver(cfg, faults, buffer, link_clock, now=clock)
    return rx, clock, faults


def _stream(rx: EgmReceiver, clock: _Clock, n: int, *, seq0: int = 0, egm_t0: float = 5000.0,
            link_offset: float = -60.0) -> None:
    """n datagrams 4 ms apart; the socket link's clock trained on the same instants (robot
    ClkRead time = PC time + link_offset; the EGM clock egm_t0 at the first datagram)."""
    pc0 = clock.t
    for i in range(n):
        clock.t = pc0 + 0.004 * i
        rx.link_clock.update(clock.t + link_offset, clock.t)
        rx.datagram_received(_datagram(seq0 + i, egm_t0 + 0.004 * i, x=float(i)), CONTROLLER)
    clock.t = pc0 + 0.004 * n


def test_poses_are_stored_on_the_socket_links_clock_once_both_clocks_are_ready():
    rx, clock, _ = _receiver()
    rx.datagram_received(_datagram(0, 4999.0), CONTROLLER)  # the link has no clock yet
    assert rx.metrics.unmapped == 1 and not rx.live() and rx.buffer.latest() is None
    _stream(rx, clock, 500, seq0=1)
    m = rx.metrics
    assert m.poses == 500 and rx.live()
    last = rx.buffer.latest()
    # the last datagram was stamped at PC t = clock.t - 0.004: on the link's clock, -60 s
    assert last.robot_t == pytest.approx(clock.t - 0.004 - 60.0, abs=1e-4)
    assert last.position[0] == 499.0


def test_a_gap_is_counted_and_faulted_and_a_duplicate_or_late_datagram_dropped():
    rx, clock, faults = _receiver()
    _stream(rx, clock, 400)
    before = rx.metrics.poses
    _stream(rx, clock, 5, seq0=405, egm_t0=5000.0 + 0.004 * 405)  # 400..404 lost
    assert (rx.metrics.seq_gaps, rx.metrics.lost) == (1, 5)
    assert faults.counts["EGM_SEQUENCE_GAP"] == 1
    rx.datagram_received(_datagram(407, 5000.0 + 0.004 * 407), CONTROLLER)  # a duplicate
    rx.datagram_received(_datagram(401, 5000.0 + 0.004 * 401), CONTROLLER)  # late
    assert rx.metrics.duplicates == 2 and rx.metrics.poses == before + 5


def test_a_restarted_stream_is_taken_up_not_dropped_as_old():
    rx, clock, _ = _receiver()
    _stream(rx, clock, 400, seq0=100000)
    n = rx.metrics.poses
    _stream(rx, clock, 50, seq0=0, egm_t0=5000.0 + 0.004 * 400)
    assert rx.metrics.poses == n + 50 and rx.metrics.duplicates == 0


def test_a_corrupted_sequence_number_does_not_shut_out_the_good_stream_after_it():
    """The order is the controller's stamps': a seqno leapt ahead (a corrupted datagram that
    still decodes) must not make the next good datagrams look old."""
    rx, clock, _ = _receiver()
    _stream(rx, clock, 400)
    n = rx.metrics.poses
    rx.datagram_received(_datagram(400 + 50, 5000.0 + 0.004 * 400), CONTROLLER)
    _stream(rx, clock, 20, seq0=401, egm_t0=5000.0 + 0.004 * 401)
    assert rx.metrics.poses == n + 21 and rx.metrics.duplicates == 0


def test_an_unknown_sender_and_bad_datagrams_are_counted_faulted_and_change_nothing():
    rx, clock, faults = _receiver()
    _stream(rx, clock, 400)
    n, newest = rx.metrics.poses, rx.buffer.latest()
    rx.datagram_received(_datagram(400, 5001.6), ("10.0.0.99", 6510))
    rx.datagram_received(b"\x08\x01garbage", CONTROLLER)
    rx.datagram_received(_datagram(400, 5001.6, mtype=MSGTYPE_CORRECTION), CONTROLLER)
    rx.datagram_received(os.urandom(300), CONTROLLER)
    assert rx.metrics.refused == 1 and faults.counts["EGM_REFUSED"] == 1
    assert rx.metrics.bad.get("wrong_type") == 1 and sum(rx.metrics.bad.values()) == 3
    assert faults.counts["EGM_BAD_DATAGRAM"] == 3
    assert rx.metrics.poses == n and rx.buffer.latest().seq == newest.seq
    _stream(rx, clock, 3, seq0=400, egm_t0=5001.6)  # the next good datagrams are used
    assert rx.metrics.poses == n + 3


def test_a_wild_stamp_is_not_believed():
    rx, clock, _ = _receiver()
    _stream(rx, clock, 400)
    n = rx.metrics.poses
    rx.datagram_received(_datagram(400, 5000.0 + 3600.0), CONTROLLER)  # an hour ahead
    assert rx.metrics.poses == n and rx.metrics.bad.get("implausible_time") == 1


def test_a_silent_stream_goes_stale_with_a_fault_and_comes_back_live():
    rx, clock, faults = _receiver(stale_s=0.1)
    rx.job_active = True
    _stream(rx, clock, 400)
    assert rx.live() and not rx.check_stale(clock.t + 0.09)
    assert rx.check_stale(clock.t + 0.11) and not rx.live()
    assert faults.counts["EGM_STALE"] == 1 and rx.metrics.stale_events == 1
    assert not rx.check_stale(clock.t + 1.0)  # once per silence
    clock.t += 0.2
    _stream(rx, clock, 3, seq0=400, egm_t0=5000.0 + 0.004 * 400 + 0.2)
    assert rx.live()


def test_a_stream_that_ends_after_the_job_is_not_a_fault():
    rx, clock, faults = _receiver(stale_s=0.1)
    _stream(rx, clock, 400)  # job_active False: JOB_END came (EGMStreamStop)
    assert rx.check_stale(clock.t + 0.2) and not rx.live()
    assert "EGM_STALE" not in faults.counts and rx.metrics.stale_events == 0


# --- the fake IRC5's stream through the daemon --------------------------------------------


async def test_the_daemon_takes_its_poses_from_egm_and_falls_back_to_the_socket_when_it_stalls(
        tmp_path):
    settings = load_settings(None, ["logging.level=error", "robot.egm.enabled=true",
                                    "robot.egm.port=0", "robot.egm.stale_s=0.1",
                                    f"store.path={tmp_path / 'runs.sqlite'}"])
    daemon = CellDaemon(settings, camera=None, actuator=None, store=None, robot_port=0)
    sources: list[tuple[str, int]] = []  # (who stored it, PC stamp order) of each pose
    await daemon.start()
    try:
        assert daemon.egm is not None
        daemon.egm.on_pose = lambda s: sources.append(("egm", s.seq))
        daemon.link.on_pose = lambda s: sources.append(("socket", s.seq))
        traj = plan_job(cell_job())
        robot = FakeIRC5(traj, FakeRobotConfig(
            port=daemon.link.port, time_scale=8.0, go_wait_s=0.0,
            egm=FakeEgmConfig(port=daemon.egm.port, faults=("stall",), fault_at=0.5)))
        await asyncio.wait_for(robot.run(), 60.0)
        status = daemon.status()
    finally:
        await daemon.shutdown()
    assert robot.egm is not None and robot.egm.report.faults == ["stall"]
    who = [w for w, _ in sources]
    # socket poses until both clocks were ready, then EGM; the stall: a fault and the
    # socket's poses; then EGM again
    first_egm = who.index("egm")
    assert set(who[:first_egm]) == {"socket"}
    runs_ = [w for i, w in enumerate(who) if i == 0 or who[i - 1] != w]
    assert runs_[:4] == ["socket", "egm", "socket", "egm"], runs_[:6]
    assert daemon.faults.counts.get("EGM_STALE", 0) >= 1  # the stall, inside the job
    egm = status["egm"]
    assert egm["poses"] > 0 and egm["bad"] == {} and egm["refused"] == 0
    assert {"rate_hz", "seq_gaps", "latency_p99_ms", "age_s"} <= set(egm)
    assert np.isfinite(egm["latency_p99_ms"])


def test_status_shows_the_egm_source_beside_the_link():
    from cellctl.commands.status import render

    text = render({"link": {"connected": True, "peer": "192.168.125.1"}, "pose_source": "egm",
                   "egm": {"live": True, "rate_hz": 249.8, "poses": 1200, "age_s": 0.003,
                           "seq_gaps": 0, "bad": {}}})
    line = next(x for x in text.splitlines() if x.lstrip().startswith("egm"))
    assert "live: gives the poses" in line and "249.8 Hz" in line and "seq_gaps=0" in line
    assert "pose_source" in text


@pytest.mark.parametrize(("args", "message"), [
    (["--egm", "nonsense"], "--egm 'nonsense': expected HOST:PORT"),
    (["--egm-fault", "drop"], "--egm-fault needs --egm HOST:PORT"),
    (["--egm", "127.0.0.1:6510", "--egm-rate", "0"], "--egm-rate 0: allowed 1 to 2000"),
])
def test_fake_robot_refuses_a_bad_egm_option_naming_it(args, message, capsys):
    from cellctl.cli import main

    assert main(["fake", "robot", "--job", "config/jobs/two_layers_straight.yaml", *args]) == 2
    assert message in capsys.readouterr().err


async def test_each_fault_of_the_fake_stream_is_seen_by_the_daemon_for_what_it_is(tmp_path):
    settings = load_settings(None, ["logging.level=error", "robot.egm.enabled=true",
                                    f"store.path={tmp_path / 'runs.sqlite'}"])
    daemon = CellDaemon(settings, camera=None, actuator=None, store=None, robot_port=0)
    await daemon.start()
    try:
        assert daemon.egm is not None
        faults = ("drop", "duplicate", "out-of-order", "garbage", "wrong-type", "clock-jump")
        robot = FakeIRC5(plan_job(cell_job()), FakeRobotConfig(
            port=daemon.link.port, time_scale=4.0, go_wait_s=0.0,
            egm=FakeEgmConfig(port=daemon.egm.port, faults=faults, fault_at=0.75)))  # the EGM
        # clock has converged by then (a jump before that is a fresh start, not a jump)
        await asyncio.wait_for(robot.run(), 60.0)
        m = daemon.egm.metrics
    finally:
        await daemon.shutdown()
    assert robot.egm is not None and robot.egm.report.faults == list(faults)
    assert m.lost >= 10 and m.seq_gaps >= 1  # drop: 10 numbered, never sent
    assert m.duplicates >= 2  # duplicate, and the held-back one of out-of-order
    assert m.bad.get("malformed", 0) >= 1 and m.bad.get("wrong_type") == 1
    assert m.clock_jumps == 1 and daemon.faults.counts.get("EGM_CLOCK_JUMP") == 1
    assert m.poses > 500 and m.refused == 0
