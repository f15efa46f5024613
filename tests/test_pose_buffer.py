"""Pose buffer: exact interpolation, slerp, gaps, a bounded ring, clean admission, speed, path length."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.link.clock import ClockEstimator
from cellctl.link.pose_buffer import (
    Admission,
    MissReason,
    PoseBuffer,
    PoseMiss,
    PoseSample,
    slerp,
)

RATE = 250.0
DOWN = np.array([0.0, 0.0, 1.0, 0.0])


class FixedClock:
    """pc = robot + offset, exactly."""

    def __init__(self, offset: float) -> None:
        self.offset = offset

    def to_robot(self, pc_t: float) -> float:
        return pc_t - self.offset


def quat_z(deg: float) -> np.ndarray:
    h = np.radians(deg) / 2
    return np.array([np.cos(h), 0.0, 0.0, np.sin(h)])


def line(n: int, speed: float = 20.0, offset: float = 100.0, t0: float = 0.0,
         seq0: int = 0) -> list[PoseSample]:
    """Constant speed along x, tool down, 250 Hz."""
    out = []
    for i in range(n):
        t = t0 + i / RATE
        out.append(PoseSample(t, t + offset + 1e-3, np.array([speed * t, 5.0, 2.5]), DOWN, seq0 + i))
    return out


def filled(samples: list[PoseSample], **kw) -> PoseBuffer:
    buf = PoseBuffer(**kw)
    for s in samples:
        assert buf.append(s) is Admission.ACCEPTED
    return buf


def test_interpolation_is_exact_on_linear_motion() -> None:
    buf = filled(line(100), clock=FixedClock(100.0))
    for t in (0.0, 0.0013, 0.1, 0.2222, 98.9 / RATE):
        pose = buf.pose_at(100.0 + t)
        assert pose is not None
        assert pose.robot_t == pytest.approx(t)
        np.testing.assert_allclose(pose.position, [20.0 * t, 5.0, 2.5], atol=1e-12)
        np.testing.assert_allclose(pose.orientation, DOWN, atol=1e-12)
        assert pose.pc_t == 100.0 + t and pose.bracket_s == pytest.approx(1 / RATE)


def test_slerp_halfway_and_short_arc() -> None:
    q = slerp(quat_z(0), quat_z(90), 0.5)
    np.testing.assert_allclose(q, quat_z(45), atol=1e-12)
    np.testing.assert_allclose(slerp(quat_z(10), quat_z(70), 0.25), quat_z(25), atol=1e-12)
    # -q is the same rotation: interpolate the short way, not through 180 degrees
    np.testing.assert_allclose(slerp(quat_z(0), -quat_z(90), 0.5), quat_z(45), atol=1e-12)
    np.testing.assert_allclose(slerp(quat_z(30), quat_z(30.001), 0.5), quat_z(30.0005), atol=1e-9)


def test_orientation_interpolated_by_slerp_in_the_buffer() -> None:
    buf = PoseBuffer()
    buf.append(PoseSample(0.0, 0.0, np.zeros(3), quat_z(0), 0))
    buf.append(PoseSample(0.004, 0.004, np.ones(3), 2.0 * quat_z(90), 1))  # not unit: normalised
    pose = buf.pose_at_robot(0.001)
    assert pose is not None
    np.testing.assert_allclose(pose.orientation, quat_z(22.5), atol=1e-12)
    np.testing.assert_allclose(pose.position, [0.25, 0.25, 0.25])


def test_outside_and_gaps_are_reported() -> None:
    samples = line(50) + line(50, t0=1.0, seq0=50)  # 0..0.196 s, then 1.0..1.196 s
    buf = filled(samples, clock=FixedClock(100.0), max_gap_s=0.05)
    cases = {100.0 - 0.01: MissReason.BEFORE, 100.5: MissReason.GAP, 102.0: MissReason.AFTER}
    for pc, reason in cases.items():
        assert buf.pose_at(pc) is None
        assert buf.last_miss is not None and buf.last_miss.reason is reason
        assert isinstance(buf.locate(pc), PoseMiss)
    assert buf.pose_at(100.5) is None and "gap" in str(buf.last_miss)
    assert buf.pose_at(101.1) is not None and buf.last_miss is None
    assert buf.speed_at(100.5) is None
    assert buf.path_length_between(100.1, 101.1) is None  # across the gap
    assert PoseBuffer().pose_at_robot(0.0) is None


def test_lookups_by_pc_time_need_a_clock() -> None:
    buf = filled(line(10))
    assert buf.pose_at(100.01) is None and buf.last_miss.reason is MissReason.CLOCK
    buf = filled(line(10), clock=ClockEstimator())  # a clock that has seen nothing yet
    assert buf.pose_at(100.01) is None and buf.last_miss.reason is MissReason.CLOCK


def test_capacity_is_bounded_and_the_ring_keeps_the_newest() -> None:
    buf = PoseBuffer(capacity=64)
    arrays = [buf._t, buf._pos, buf._quat, buf._seq, buf._pc]
    sizes = [a.nbytes for a in arrays]
    for s in line(1000):
        buf.append(s)
    assert len(buf) == 64 and buf.accepted == 1000
    assert [a.nbytes for a in [buf._t, buf._pos, buf._quat, buf._seq, buf._pc]] == sizes
    assert all(a is b for a, b in zip(arrays, [buf._t, buf._pos, buf._quat, buf._seq, buf._pc], strict=True))
    assert buf.span == pytest.approx((936 / RATE, 999 / RATE))
    assert buf.latest().seq == 999
    pose = buf.pose_at_robot(950.5 / RATE)  # across the ring's physical wrap, exact
    np.testing.assert_allclose(pose.position, [20 * 950.5 / RATE, 5.0, 2.5], atol=1e-9)
    assert buf.pose_at_robot(935 / RATE) is None and buf.last_miss.reason is MissReason.BEFORE


def test_duplicates_and_out_of_order_are_counted_and_dropped() -> None:
    samples = line(20)
    buf = filled(samples[:10])
    before = (buf.span, len(buf))
    assert buf.append(samples[9]) is Admission.DUPLICATE  # the last one again
    assert buf.append(samples[4]) is Admission.DUPLICATE  # an older one again (a resend)
    assert buf.append(samples[3]) is Admission.DUPLICATE
    late = PoseSample(samples[5].robot_t + 1e-4, 0.0, np.zeros(3), DOWN, 5)  # same seq, other time
    assert buf.append(late) is Admission.OUT_OF_ORDER
    older = PoseSample(0.01, 0.0, np.zeros(3), DOWN, 30)  # seq ahead, robot time behind
    assert buf.append(older) is Admission.OUT_OF_ORDER
    stuck = PoseSample(samples[9].robot_t, 0.0, np.zeros(3), DOWN, 31)  # robot time repeated
    assert buf.append(stuck) is Admission.OUT_OF_ORDER
    assert (buf.duplicates, buf.out_of_order) == (3, 3)
    assert (buf.span, len(buf)) == before
    for s in samples[10:]:
        assert buf.append(s) is Admission.ACCEPTED
    assert len(buf) == 20 and buf.restarts == 0
    np.testing.assert_allclose(buf.pose_at_robot(0.05).position, [1.0, 5.0, 2.5])


def test_restarted_robot_program_starts_a_new_run() -> None:
    buf = filled(line(100, t0=30.0, seq0=7000))
    new = line(10, speed=-10.0)  # robot clock and sequence from 0 again
    verdicts = [buf.append(s) for s in new]
    assert verdicts[:4] == [Admission.OUT_OF_ORDER] * 4 and verdicts[4] is Admission.RESTART
    assert verdicts[5:] == [Admission.ACCEPTED] * 5
    assert buf.restarts == 1 and buf.out_of_order == 0 and len(buf) == 10
    assert buf.span == pytest.approx((0.0, 9 / RATE))


def test_reconnect_restarts_the_sequence_but_keeps_the_samples() -> None:
    """The link's frame counter starts at 0 with each HELLO; the robot's clock carries on."""
    buf = filled(line(100, seq0=7000))
    later = line(10, t0=100 / RATE, seq0=0)
    verdicts = [buf.append(s) for s in later]
    assert verdicts[:4] == [Admission.OUT_OF_ORDER] * 4 and verdicts[4] is Admission.RESYNC
    assert (buf.resyncs, buf.restarts, buf.out_of_order, len(buf)) == (1, 0, 0, 110)
    assert buf.pose_at_robot(99.5 / RATE) is not None  # across the reconnect
    # told of the HELLO, the buffer takes the new session at once
    buf = filled(line(100, seq0=7000))
    buf.new_session()
    assert [buf.append(s) for s in later] == [Admission.ACCEPTED] * 10
    assert buf.append(later[3]) is Admission.DUPLICATE


def test_forget_before_drops_the_old_time_base() -> None:
    buf = filled(line(100))
    assert buf.forget_before(100.0 + 60 / RATE) == 60
    assert len(buf) == 40 and buf.span[0] == pytest.approx(60 / RATE)


def test_speed_within_1_percent_on_constant_speed_with_noise(rng: np.random.Generator) -> None:
    buf = PoseBuffer(clock=FixedClock(100.0))
    direction = np.array([0.6, 0.8, 0.0])
    for i in range(500):
        t = i / RATE
        stamp_jitter = rng.normal(0, 0.1e-3)  # position read a little off the stamp
        pos = 25.0 * (t + stamp_jitter) * direction + rng.normal(0, 0.003, 3) + [10, 20, 2.5]
        buf.append(PoseSample(t, t + 100.0, np.round(pos, 2), DOWN, i))  # 0.01 mm as sent
    for t in np.linspace(0.0, 499 / RATE, 100):  # from the oldest sample to the newest
        assert buf.speed_at(100.0 + t) == pytest.approx(25.0, rel=0.01)


def test_speed_tracks_a_trapezoidal_ramp() -> None:
    a, v, ramp = 1000.0, 40.0, 0.04  # 0 -> 40 mm/s in 40 ms, cruise, brake from 0.5 s

    def s_of(t: float) -> float:
        if t < ramp:
            return 0.5 * a * t * t
        if t < 0.5:
            return 0.5 * a * ramp**2 + v * (t - ramp)
        u = min(t - 0.5, ramp)
        return 0.5 * a * ramp**2 + v * (0.5 - ramp) + v * u - 0.5 * a * u * u

    def v_of(t: float) -> float:
        return a * t if t < ramp else v if t < 0.5 else max(v - a * (t - 0.5), 0.0)

    buf = PoseBuffer()
    for i in range(-50, 201):  # at rest for 0.2 s before and after
        t = i / RATE
        buf.append(PoseSample(t, t, np.array([s_of(max(t, 0.0)), 0.0, 0.0]), DOWN, i))
    window = buf.speed_window_s
    for t in np.arange(0.0, 0.6, 0.002):
        kink = min(abs(t - k) for k in (0.0, ramp, 0.5, 0.5 + ramp))
        got = buf.speed_at_robot(t)
        tol = 1e-6 * v if kink > window / 2 else a * window / 8  # exact off the kinks, rounded on them
        assert got == pytest.approx(v_of(t), abs=tol), t


def test_path_length_between() -> None:
    buf = filled(line(250), clock=FixedClock(100.0))
    assert buf.path_length_between(100.1, 100.6) == pytest.approx(10.0, rel=1e-12)
    assert buf.path_length_between(100.6, 100.1) == pytest.approx(10.0, rel=1e-12)
    assert buf.path_length_between(100.1001, 100.1002) == pytest.approx(0.002, rel=1e-6)
    assert buf.path_length_between_robot(0.5, 2.0) is None
    # a corner: the path, not the chord
    corner = PoseBuffer()
    for i, p in enumerate(([0, 0, 0], [3, 0, 0], [3, 4, 0])):
        corner.append(PoseSample(i * 0.004, i * 0.004, np.array(p, float), DOWN, i))
    assert corner.path_length_between_robot(0.0, 0.008) == pytest.approx(7.0)


def test_pose_at_through_a_live_clock(rng: np.random.Generator) -> None:
    """The wiring the server uses: the clock learns from the stream, the buffer answers by PC time."""
    clock = ClockEstimator()
    buf = PoseBuffer(clock=clock)
    offset = 5000.0
    for i in range(1500):
        t = i / RATE
        pc = offset + t + rng.exponential(2e-3)
        clock.update(t, pc)
        buf.append(PoseSample(t, pc, np.array([20.0 * t, 0.0, 0.0]), DOWN, i))
    pose = buf.pose_at(offset + 5.0)
    assert pose is not None
    assert pose.position[0] == pytest.approx(100.0, abs=20.0 * 0.2e-3)  # 0.2 ms of clock error
