"""Robot-to-PC clock: convergence under one-sided jitter and skew, jumps, honest uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.link.clock import ClockEstimator, ClockEvent, ClockNotReady

RATE = 250.0
OFFSET = 81234.567  # time.monotonic of the PC when the robot's clock read 0
SKEW = 50e-6


def stream(rng: np.random.Generator, seconds: float, latency: str = "exp", scale: float = 2e-3,
           r0: float = 0.0, offset: float = OFFSET) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot stamps, PC arrivals, and the true PC time of each stamp."""
    r = r0 + np.arange(int(seconds * RATE)) / RATE
    lat = rng.exponential(scale, r.size) if latency == "exp" else rng.uniform(0.0, scale, r.size)
    true_pc = offset + r * (1.0 + SKEW)
    return r, true_pc + lat, true_pc


def feed(clock: ClockEstimator, r: np.ndarray, pc: np.ndarray, true_pc: np.ndarray):
    """Online errors (s), uncertainties and converged flags after each sample."""
    err, unc, conv = np.empty(r.size), np.empty(r.size), np.zeros(r.size, bool)
    for i in range(r.size):
        clock.update(float(r[i]), float(pc[i]))
        err[i] = clock.to_pc(float(r[i])) - true_pc[i]
        unc[i] = clock.uncertainty_s
        conv[i] = clock.converged
    return err, unc, conv


def test_not_ready_before_any_sample() -> None:
    clock = ClockEstimator()
    assert not clock.ready
    with pytest.raises(ClockNotReady):
        clock.to_pc(1.0)
    with pytest.raises(ClockNotReady):
        clock.to_robot(1.0)


@pytest.mark.parametrize("latency", ["exp", "uniform"])
def test_converges_within_1_ms_under_2_ms_one_sided_jitter(rng: np.random.Generator, latency: str) -> None:
    r, pc, true_pc = stream(rng, 20.0, latency)
    clock = ClockEstimator()
    err, _, conv = feed(clock, r, pc, true_pc)
    first = int(np.argmax(conv))
    assert conv.any() and r[first] <= 3.0, "converged within a few seconds"
    assert np.all(conv[first:])
    assert np.abs(err[first:]).max() < 1e-3
    assert np.abs(err[r >= 3.0]).max() < 0.2e-3
    est = clock.estimate()
    assert est.skew_ppm == pytest.approx(50.0, abs=5.0)
    assert est.offset_s == pytest.approx(OFFSET + r[-1] * SKEW, abs=0.2e-3)
    assert est.samples > 4000 and est.envelope_points >= 60 and est.jumps == 0


def test_to_robot_inverts_to_pc(rng: np.random.Generator) -> None:
    clock = ClockEstimator()
    feed(clock, *stream(rng, 5.0))
    for r in (0.0, 2.5, 5.0, 100.0):
        assert clock.to_robot(clock.to_pc(r)) == pytest.approx(r, abs=1e-9)


def test_uncertainty_is_honest(rng: np.random.Generator) -> None:
    """Over many windows and latency laws, the true error is within 3 sigma nearly always."""
    inside, total = 0, 0
    for latency, scale in (("exp", 2e-3), ("uniform", 2e-3), ("exp", 5e-3)):
        r, pc, true_pc = stream(rng, 12.0, latency, scale)
        err, unc, conv = feed(ClockEstimator(), r, pc, true_pc)
        probe = conv & (np.arange(r.size) % 25 == 0)  # every 0.1 s once converged
        inside += int(np.sum(np.abs(err[probe]) <= 3.0 * unc[probe]))
        total += int(probe.sum())
        assert np.median(unc[conv]) < 0.5e-3  # and useful: not honest by being huge
    assert inside / total >= 0.95


def test_latency_spike_is_not_a_jump(rng: np.random.Generator) -> None:
    r, pc, true_pc = stream(rng, 8.0)
    pc[1000] += 0.4  # one sample 400 ms late
    stall = slice(1500, 1600)  # a 400 ms stall, then the backlog arrives at once
    pc[stall] = np.maximum(pc[stall], pc[1600] - 1e-4)
    clock = ClockEstimator()
    err, _, _ = feed(clock, r, pc, true_pc)
    assert clock.jumps == 0 and clock.rejected > 0
    assert np.abs(err[r >= 3.0]).max() < 0.3e-3


@pytest.mark.parametrize("kind", ["restart", "forward"])
def test_clock_jump_detected_and_reconverged(rng: np.random.Generator, kind: str) -> None:
    """A robot restart (robot time back to 0) or a clock that skips ahead by 7 s."""
    r1, pc1, true1 = stream(rng, 10.0)
    if kind == "restart":  # the program starts again 1.5 s later, its clock from 0
        r2, pc2, true2 = stream(rng, 10.0, offset=true1[-1] + 1.5)
    else:  # the PC carries on 4 ms later; the robot's clock reads 7 s more
        r0 = r1[-1] + 1 / RATE + 7.0
        r2, pc2, true2 = stream(rng, 10.0, r0=r0, offset=true1[-1] + (1 / RATE - r0) * (1 + SKEW))
    clock = ClockEstimator()
    feed(clock, r1, pc1, true1)
    assert clock.converged
    events = [clock.update(float(a), float(b)) for a, b in zip(r2, pc2, strict=True)]
    assert events.count(ClockEvent.JUMP) == 1 and clock.jumps == 1
    jump_at = events.index(ClockEvent.JUMP)
    assert r2[jump_at] - r2[0] <= 0.3, "confirmed within the confirmation time"
    assert clock.last_jump is not None and clock.last_jump.robot_t_after == r2[0]
    assert clock.last_jump.pc_t == pc2[0]
    tail = r2 >= r2[0] + 4.0
    assert clock.converged
    assert abs(clock.to_pc(float(r2[-1])) - true2[-1]) < 0.2e-3
    err = np.array([clock.to_pc(float(a)) for a in r2[tail]]) - true2[tail]
    assert np.abs(err).max() < 1e-3


@pytest.mark.parametrize("pause_s", [5.0, 19.9, 19.8, 45.0])
def test_stream_pauses_keep_the_estimate(rng: np.random.Generator, pause_s: float) -> None:
    """The robot stops streaming (program stopped, cable pulled) and resumes: not a jump."""
    r1, pc1, true1 = stream(rng, 6.0)
    r2, pc2, true2 = stream(rng, 6.0, r0=r1[-1] + pause_s)
    clock = ClockEstimator()
    feed(clock, r1, pc1, true1)
    err, _, _ = feed(clock, r2, pc2, true2)
    assert clock.jumps == 0
    assert np.abs(err[r2 >= r2[0] + 1.0]).max() < 0.3e-3


def test_stale_and_repeated_stamps_are_rejected(rng: np.random.Generator) -> None:
    r, pc, true_pc = stream(rng, 3.0)
    clock = ClockEstimator()
    feed(clock, r, pc, true_pc)
    before = clock.estimate()
    assert clock.update(float(r[-1]), float(pc[-1]) + 0.002) is ClockEvent.REJECTED  # repeated
    assert clock.update(float(r[-100]), float(pc[-1]) + 0.003) is ClockEvent.REJECTED  # stale
    assert clock.update(float("nan"), 1.0) is ClockEvent.REJECTED
    assert clock.estimate().offset_s == before.offset_s
    assert clock.rejected == before.rejected + 3 and clock.jumps == 0
