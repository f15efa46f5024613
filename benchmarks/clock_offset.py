"""Robot-to-PC clock offset under one-sided latency jitter: error, convergence, honesty, jumps.

The fake robot's pose stream at 250 Hz for 60 s, the robot's clock 50 ppm slow, each arrival
delayed by a one-sided latency (exponential or uniform, 2 ms and 5 ms scale). The error is online:
after each sample, `to_pc(robot_t)` of that sample against the true PC time of the stamp.
Targets (issue 3): within 1 ms of truth under 2 ms of jitter once converged, converged within
3 s, 3-sigma uncertainty covering the error >= 95 % of the time, a robot restart re-converged
within 3 s.  Run: .venv/bin/python benchmarks/clock_offset.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import check, summary  # noqa: E402

from cellctl.link.clock import ClockEstimator  # noqa: E402

RATE = 250.0
SKEW = 50e-6
SECONDS = 60.0
SEEDS = 5


def stream(rng: np.random.Generator, law: str, scale: float, restart_at: float | None = None):
    """Robot stamps, arrivals and the true PC time of each stamp; optionally a restart midway."""
    n = int(SECONDS * RATE)
    pc_clock = np.arange(n) / RATE  # PC-side instants of the robot's sampling
    r = pc_clock / (1.0 + SKEW)
    true_pc = 7200.0 + pc_clock
    if restart_at is not None:  # the program restarts, its clock from 0; the PC's is 1 s further on
        after = pc_clock >= restart_at
        r[after] = (pc_clock[after] - restart_at) / (1.0 + SKEW)
        true_pc[after] += 1.0
    lat = rng.exponential(scale, n) if law == "exponential" else rng.uniform(0.0, scale, n)
    return r, true_pc + lat, true_pc


def run(r: np.ndarray, pc: np.ndarray, true_pc: np.ndarray):
    clock = ClockEstimator()
    err, unc, conv = np.empty(r.size), np.empty(r.size), np.zeros(r.size, bool)
    jumps = np.zeros(r.size, int)
    cost = 0.0
    for i in range(r.size):
        t0 = time.perf_counter()
        clock.update(r[i], pc[i])
        cost += time.perf_counter() - t0
        err[i] = clock.to_pc(r[i]) - true_pc[i]
        unc[i] = clock.uncertainty_s
        conv[i] = clock.converged
        jumps[i] = clock.jumps
    return clock, err, unc, conv & (jumps == jumps[-1]), cost / r.size


def scenario(law: str, scale: float) -> dict[str, float]:
    rms, worst, p99, t_conv, t_1ms, cover, cover1, skew, cost = ([] for _ in range(9))
    for seed in range(SEEDS):
        rng = np.random.default_rng(seed)
        r, pc, true_pc = stream(rng, law, scale)
        clock, err, unc, conv, us = run(r, pc, true_pc)  # conv: in the final time base
        first = int(np.argmax(conv)) if conv.any() else r.size - 1
        tail = np.abs(err[first:])
        rms.append(float(np.sqrt(np.mean(tail**2))))
        worst.append(float(tail.max()))
        p99.append(float(np.percentile(tail, 99)))
        t_conv.append(float(r[first]))
        outside = np.flatnonzero(np.abs(err) >= 1e-3)
        t_1ms.append(float(r[outside[-1] + 1]) if outside.size else 0.0)
        cover.append(float(np.mean(tail <= 3.0 * unc[first:])))
        cover1.append(float(np.mean(tail <= unc[first:])))
        skew.append(clock.skew_ppm)
        cost.append(us)
    out = {"rms_ms": 1e3 * float(np.sqrt(np.mean(np.square(rms)))), "max_ms": 1e3 * max(worst),
           "p99_ms": 1e3 * float(np.max(p99)), "converge_s": max(t_conv), "within_1ms_s": max(t_1ms),
           "cover": min(cover), "cover1": float(np.mean(cover1)),
           "skew_ppm": float(np.mean(skew)), "skew_err_ppm": float(np.max(np.abs(np.array(skew) - 50))),
           "update_us": 1e6 * float(np.median(cost))}
    print(f"  {law:>11} {scale * 1e3:.0f} ms: RMS {out['rms_ms']:.3f} ms, p99 {out['p99_ms']:.3f} ms, "
          f"max {out['max_ms']:.3f} ms after convergence; error < 1 ms for good from "
          f"{out['within_1ms_s']:.3f} s, flagged converged at {out['converge_s']:.2f} s; "
          f"|error| <= 1 sigma {out['cover1'] * 100:.0f} %, <= 3 sigma {out['cover'] * 100:.1f} %; "
          f"skew {out['skew_ppm']:.1f} ppm (worst {out['skew_err_ppm']:.1f} off); "
          f"{out['update_us']:.1f} us/update")
    return out


def restart(scale: float = 2e-3, at: float = 30.0) -> tuple[float, float, int]:
    """Seconds from the restart until converged again and the max error after that."""
    rng = np.random.default_rng(99)
    r, pc, true_pc = stream(rng, "exponential", scale, restart_at=at)
    clock, err, _, conv, _ = run(r, pc, true_pc)
    pc_clock = np.arange(r.size) / RATE
    after = pc_clock >= at
    again = np.flatnonzero(after & conv)
    first = int(again[0]) if again.size else r.size - 1
    return float(pc_clock[first] - at), 1e3 * float(np.abs(err[first:]).max()), clock.jumps


def main() -> int:
    print(f"== clock offset: {RATE:.0f} Hz, {SECONDS:.0f} s, skew {SKEW * 1e6:.0f} ppm, "
          f"{SEEDS} seeds per case (worst seed shown for max, convergence and coverage)")
    results = {(law, s): scenario(law, s) for s in (2e-3, 5e-3) for law in ("exponential", "uniform")}
    two = [results[(law, 2e-3)] for law in ("exponential", "uniform")]
    five = [results[(law, 5e-3)] for law in ("exponential", "uniform")]
    check("within 1 ms of truth under 2 ms jitter", max(o["max_ms"] for o in two) < 1.0,
          f"max {max(o['max_ms'] for o in two):.3f} ms after convergence")
    check("within 1 ms of truth under 5 ms jitter", max(o["max_ms"] for o in five) < 1.0,
          f"max {max(o['max_ms'] for o in five):.3f} ms after convergence")
    check("converged within 3 s", max(o["converge_s"] for o in results.values()) <= 3.0,
          f"{max(o['converge_s'] for o in results.values()):.2f} s at worst")
    check("uncertainty honest: |error| <= 3 sigma >= 95 % of samples",
          min(o["cover"] for o in results.values()) >= 0.95,
          f"{min(o['cover'] for o in results.values()) * 100:.1f} % at worst")
    check("skew within 5 ppm after 60 s", max(o["skew_err_ppm"] for o in results.values()) <= 5.0,
          f"{max(o['skew_err_ppm'] for o in results.values()):.2f} ppm off at worst")
    took, worst, jumps = restart()
    print(f"  robot restart at 30 s (clock back to 0): {jumps} jump detected, converged again after "
          f"{took:.2f} s, max error then {worst:.3f} ms")
    check("restart detected and re-converged within 3 s", jumps == 1 and took <= 3.0 and worst < 1.0,
          f"{jumps} jump, {took:.2f} s, then max {worst:.3f} ms")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
