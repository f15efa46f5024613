"""The daemon's robot link against the fake IRC5 and against hostile peers, over real sockets."""

from __future__ import annotations

import asyncio
import contextlib
import random
import time

import numpy as np
import pytest

from cellctl.config import load_settings
from cellctl.faults import FaultLog
from cellctl.link.codec import FrameDecoder, encode
from cellctl.link.jobs import load_job
from cellctl.link.motion import plan_job
from cellctl.link.protocol import (
    PROTOCOL_VERSION,
    Direction,
    Hello,
    Pose,
    Reject,
    RejectCode,
    Welcome,
)
from cellctl.link.server import RobotLink
from devices.fake_irc5 import FakeIRC5, FakeRobotConfig

JOB = "config/jobs/corners_and_curve.yaml"


@pytest.fixture(scope="module")
def trajectory():
    return plan_job(load_job(JOB), rate_hz=250)


def _settings(*overrides: str):
    return load_settings(None, ["robot.listen_port=0", *overrides])


async def _link(*overrides: str, **kw) -> tuple[RobotLink, FaultLog]:
    faults = FaultLog(repeat_s=0.0)
    link = RobotLink(_settings(*overrides).robot, faults, **kw)
    await link.start()
    return link, faults


def _codes(faults: FaultLog) -> list[str]:
    return [f.code for f in faults.recent]


async def _fake(link: RobotLink, trajectory, **cfg) -> FakeIRC5:
    fake = FakeIRC5(trajectory, FakeRobotConfig(port=link.port, time_scale=cfg.pop("time_scale", 25.0),
                                                linger_s=0.05, **cfg), keep_stamps=True)
    await asyncio.wait_for(fake.run(), 30.0)
    await asyncio.sleep(0.05)
    return fake


@pytest.fixture(autouse=True)
async def no_leaked_tasks():
    """Fail a test that leaves tasks running (a session, a heartbeat) after it ends."""
    yield
    await asyncio.sleep(0.05)
    left = [t for t in asyncio.all_tasks() if t is not asyncio.current_task() and not t.done()]
    assert not left, f"tasks left behind: {left}"


async def test_a_session_streams_poses_and_events_in_order(trajectory):
    events = []
    link, faults = await _link(on_event=events.append)
    fake = await _fake(link, trajectory)
    m = link.metrics
    assert m.poses == fake.report.poses and m.events == fake.report.events > 0
    assert m.seq_gaps == 0 and m.duplicates == 0
    kinds = [e.NAME for e in events]
    assert kinds[0] == "JOB_START" and kinds[-1] == "JOB_END"
    assert kinds.count("BEAD_START") == kinds.count("BEAD_END") == 2
    times = [e.robot_time for e in events]
    assert times == sorted(times)
    assert _codes(faults) == ["LINK_LOST"]  # the fake hangs up at the end of its job
    # where was the tool: at a PC time between the last two poses that are not a hole (on a
    # busy machine the very last ticks may be one, and the buffer rightly answers "no pose"
    # there: the query 1 ms before the last pose failed under stress-ng), the buffer answers
    # with the pose between them
    t, pos = link.buffer.samples_after_robot(-np.inf)
    i = int(np.flatnonzero(np.diff(t) < 0.5 * link.buffer.max_gap_s)[-1])
    hit = link.buffer.pose_at(link.clock.to_pc(0.5 * (t[i] + t[i + 1])))
    assert hit is not None
    np.testing.assert_allclose(hit.position, 0.5 * (pos[i] + pos[i + 1]), atol=0.5)
    await link.close()


async def test_a_caller_not_allowed_is_refused(trajectory):
    link, faults = await _link("robot.allow=[10.1.2.3]")
    reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
    assert await asyncio.wait_for(reader.read(), 2.0) == b""  # closed at once, nothing said
    writer.close()
    await asyncio.sleep(0.05)
    assert _codes(faults) == ["LINK_REFUSED"] and link.metrics.refused == 1
    assert "10.1.2.3" in faults.recent[0].detail and "127.0.0.1" in faults.recent[0].detail
    await link.close()


async def test_another_version_is_rejected_then_the_right_one_served(trajectory):
    link, faults = await _link()
    fake = await _fake(link, trajectory, faults=("bad-version",))
    assert fake.report.rejected and "version" in fake.report.rejected[0]
    assert "LINK_BAD_VERSION" in _codes(faults)
    assert fake.report.sessions == 1 and link.metrics.poses == fake.report.poses
    await link.close()


@pytest.mark.parametrize("fault, code", [("garbage", "LINK_BAD_FRAME"),
                                         ("clock-jump", "LINK_CLOCK_JUMP")])
async def test_faults_are_reported_and_the_link_recovers(trajectory, fault, code):
    link, faults = await _link()
    fake = await _fake(link, trajectory, faults=(fault,))
    assert code in _codes(faults)
    assert link.metrics.poses >= 0.9 * fake.report.poses
    await link.close()


async def test_duplicates_and_reordering_are_counted_not_stored(trajectory):
    link, faults = await _link()
    await _fake(link, trajectory, faults=("duplicate", "out-of-order"))
    assert link.metrics.duplicates >= 2
    assert "LINK_SEQUENCE_GAP" in _codes(faults)  # the reordered frame arrives as a gap first
    await link.close()


async def test_a_dropped_link_reconnects_fast(trajectory):
    link, faults = await _link()
    fake = await _fake(link, trajectory, faults=("drop",))
    assert fake.report.sessions == 2 and link.metrics.reconnects == 1
    assert fake.report.reconnect_ms and fake.report.reconnect_ms[0] < 100.0
    await link.close()


async def test_a_robot_that_stays_connected_after_its_job_is_not_lost_at_shutdown(trajectory):
    """The shipped CellctlLink task keeps the link open between jobs; the daemon's own close
    at shutdown is not the robot hanging up, so it raises no LINK_LOST."""
    link, faults = await _link()
    fake = FakeIRC5(trajectory, FakeRobotConfig(port=link.port, time_scale=25.0, linger_s=0.05,
                                                stay_connected=True))
    run = asyncio.create_task(fake.run())
    try:
        await asyncio.wait_for(fake.job_done.wait(), 30.0)
        await asyncio.sleep(0.1)  # the rest pose keeps streaming
        assert link.connected and not run.done() and fake.report.sessions == 1
        await link.close()
        await asyncio.sleep(0.1)
        assert "LINK_LOST" not in _codes(faults), _codes(faults)
    finally:
        run.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await run


async def test_stall_closes_the_session(trajectory):
    link, faults = await _link("robot.receive_timeout_s=0.3")
    await _fake(link, trajectory, faults=("stall",))
    assert "LINK_STALLED" in _codes(faults)
    await link.close()


async def test_flood_closes_the_session(trajectory):
    link, faults = await _link("robot.max_frame_rate_hz=2000")
    await _fake(link, trajectory, faults=("flood",))
    assert "LINK_FLOOD" in _codes(faults)
    await link.close()


async def test_silent_caller_times_out():
    link, faults = await _link("robot.hello_timeout_s=0.2")
    reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
    t0 = time.monotonic()
    # closed by the server, for the cause named: the hello timeout (not before it; the bound
    # above is generous, so a machine ten times slower still passes)
    assert await asyncio.wait_for(reader.read(), 10.0) == b""
    assert time.monotonic() - t0 >= 0.2
    writer.close()
    assert _codes(faults) == ["LINK_HANDSHAKE_TIMEOUT"]
    await link.close()


async def test_first_frame_must_be_hello():
    link, faults = await _link()
    reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
    writer.write(encode(Pose(1, 0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), 0))
    data = await asyncio.wait_for(reader.read(), 2.0)
    (frame,) = FrameDecoder(accept=Direction.DAEMON_TO_ROBOT).feed(data)
    assert isinstance(frame.message, Reject) and frame.message.code == RejectCode.PROTOCOL
    writer.close()
    assert _codes(faults) == ["LINK_BAD_FRAME"]
    await link.close()


async def test_second_robot_is_busy_and_same_robot_supersedes():
    link, faults = await _link("robot.allow=[127.0.0.0/8]")

    async def hello(local: str):
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port, local_addr=(local, 0))
        writer.write(encode(Hello(PROTOCOL_VERSION, 0, "c", "r", "T_ROB1"), 0))
        data = await asyncio.wait_for(reader.read(64), 2.0)
        return reader, writer, FrameDecoder(accept=Direction.DAEMON_TO_ROBOT).feed(data)[0].message

    r1, w1, m1 = await hello("127.0.0.1")
    assert isinstance(m1, Welcome)
    r2, w2, m2 = await hello("127.0.0.2")
    assert isinstance(m2, Reject) and m2.code == RejectCode.BUSY
    r3, w3, m3 = await hello("127.0.0.1")
    assert isinstance(m3, Welcome)
    assert await asyncio.wait_for(r1.read(), 2.0) is not None  # the old session was closed
    assert "LINK_SUPERSEDED" in _codes(faults)
    for w in (w1, w2, w3):
        w.close()
    await link.close()


async def test_events_are_stamped_when_they_happened_not_when_a_tick_carries_them(trajectory):
    # At 25x a 4 ms tick carries 100 ms of program: a tick's stamp would put a BEAD_START up to
    # 4 ms (of robot time) after the tool left the bead's first point, and the daemon would
    # start the bead's arc length that far into it (a late tick once lost a bead's last mark).
    events = []
    link, _ = await _link(on_event=events.append)
    fake = await _fake(link, trajectory)
    planned = [fake.robot_time(fake.pc_time(ev.t)) for ev in trajectory.events]
    got = [e.robot_time for e in events]
    assert len(got) == len(planned)
    assert np.max(np.abs(np.subtract(got, planned))) < 2e-6  # the stamp's microsecond
    await link.close()


async def test_hold_is_honoured_at_the_next_bead_and_resume_releases(trajectory):
    events = []
    link, faults = await _link(on_event=events.append)
    fake = FakeIRC5(trajectory, FakeRobotConfig(port=link.port, time_scale=25.0, linger_s=0.05))
    task = asyncio.create_task(fake.run())
    while not link.connected:
        await asyncio.sleep(0.01)
    assert await link.hold(7, "nozzle check")
    await asyncio.sleep(0.5)
    starts_while_held = sum(e.NAME == "BEAD_START" for e in events)
    await asyncio.sleep(0.3)
    assert sum(e.NAME == "BEAD_START" for e in events) == starts_while_held
    assert await link.resume()
    await asyncio.wait_for(task, 30.0)
    assert fake.report.holds == 1
    assert sum(e.NAME == "BEAD_START" for e in events) == 2
    await link.close()


async def test_hostile_streams_never_stop_the_server(trajectory):
    """Random and mutated frames over many connections: every one ends in a fault or a clean
    close, the server keeps serving, and a good session still works afterwards."""
    link, faults = await _link()
    rng = random.Random(7)
    good = [encode(Hello(PROTOCOL_VERSION, 0, "c", "r", "T_ROB1"), 0)] + [
        encode(Pose(5, i * 4000, 1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0), i + 1) for i in range(40)]
    sent = 0
    for n in range(250):
        frames = [bytearray(f) for f in good]
        for f in frames[1 if n % 3 else 0:]:
            if rng.random() < 0.3:
                for _ in range(rng.randint(1, 4)):
                    f[rng.randrange(len(f))] = rng.randrange(256)
        if n % 7 == 0:
            frames.append(bytearray(rng.randbytes(rng.randint(1, 3000))))
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
        writer.write(b"".join(frames))
        sent += len(frames)
        with contextlib.suppress(ConnectionError, OSError):
            await asyncio.wait_for(writer.drain(), 1.0)
        writer.close()
    assert sent >= 10000
    await asyncio.sleep(0.3)
    assert link._session is None or link._session.welcomed
    assert {"LINK_BAD_FRAME"} <= set(_codes(faults))
    fake = await _fake(link, trajectory)
    assert fake.report.sessions == 1 and link.metrics.poses > 0
    await link.close()


async def test_a_link_that_runs_no_valve_answers_every_bead_start_at_once(trajectory):
    """The robot waits after each BEAD_START for BEAD_GO: a link nobody gates (no control
    loop) sends it as the event arrives, so the job is not held up."""
    link, _ = await _link()
    fake = await _fake(link, trajectory)
    assert len(fake.report.go_waits_s) == 2 and fake.report.go_timeouts == 0
    assert max(fake.report.go_waits_s) < 0.5  # a round trip, not the robot's 1 s timeout
    await link.close()


async def test_a_robot_that_gets_no_go_waits_standing_on_the_start_then_goes_anyway(trajectory):
    """The daemon said it gates (its control loop answers) and never does: each bead waits
    go_wait_s, the tool still on the bead's first point, then starts, and the events after
    are stamped when they happened, the wait included."""
    events, poses = [], []
    link, _ = await _link(on_event=events.append, on_pose=poses.append)
    link.gates_bead_starts = True
    fake = await _fake(link, trajectory, time_scale=5.0, go_wait_s=0.3)
    assert fake.report.go_timeouts == 2 and not fake.report.go_waits_s
    starts = [e for e in events if e.NAME == "BEAD_START"]
    for start in starts:
        waiting = [p for p in poses if start.robot_time <= p.robot_t <= start.robot_time + 0.25]
        assert len(waiting) > 10, "the pose stream goes on while the robot waits"
        np.testing.assert_allclose([p.position for p in waiting],
                                   [start.position_mm] * len(waiting), atol=1e-3)
    ends = [e for e in events if e.NAME == "BEAD_END"]
    planned = [fake.robot_time(fake.pc_time(ev.t)) for ev in trajectory.events
               if ev.kind == "bead_end"]
    np.testing.assert_allclose([e.robot_time for e in ends], planned, atol=2e-6)
    await link.close()


async def test_a_bead_start_sent_again_after_a_reconnect_is_answered_again() -> None:
    """The robot's ring sends an event again when its send failed half-way; the daemon drops
    the repeat by its number, but the robot waits for BEAD_GO again: it gets one."""
    from cellctl.link.protocol import BeadGo, BeadStart

    link, _ = await _link()
    link.gates_bead_starts = True  # the first answer is the control loop's (none here)
    reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
    start = BeadStart(1, 0, 5, 7, 6.0, 2.0, 0, 1.0, 25.0, 0.0, 0.0, 2.0)
    frames = [Hello(PROTOCOL_VERSION, 0, "c", "r", "T_ROB1"), start, start]
    writer.write(b"".join(encode(m, i) for i, m in enumerate(frames)))
    decoder, got = FrameDecoder(accept=Direction.DAEMON_TO_ROBOT), []
    while not any(isinstance(m, BeadGo) for m in got):
        got += [f.message for f in decoder.feed(await asyncio.wait_for(reader.read(64), 2.0))]
    assert [m for m in got if isinstance(m, BeadGo)] == [BeadGo(7)]
    assert link.metrics.duplicates == 1
    writer.close()
    await link.close()
