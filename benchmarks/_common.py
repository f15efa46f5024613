"""Helpers shared by the benchmark scripts: target checks and a one-core timer."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import numpy as np

RESULTS: list[tuple[str, bool, str]] = []


def check(name: str, ok: bool, detail: str) -> bool:
    RESULTS.append((name, ok, detail))
    print(f"  [{'PASS' if ok else 'FAIL'}] {name}: {detail}")
    return ok


def pin_one_core() -> str:
    """Run on one core (the last), as the targets are stated for one core; `unpin()` after."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        _SAVED.append(set(cpus))
        os.sched_setaffinity(0, {cpus[-1]})
        return f"pinned to cpu {cpus[-1]} of {len(cpus)}"
    except (AttributeError, OSError):
        return "not pinned"


def unpin() -> None:
    if _SAVED:
        os.sched_setaffinity(0, _SAVED.pop())


_SAVED: list[set[int]] = []


def machine() -> str:
    cpu = "unknown cpu"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def hiccups(seconds: float = 3.0, over_ms: float = 1.0) -> tuple[float, float, float]:
    """The machine's noise floor: a tight loop that only reads the clock, and the times it was
    held up by more than `over_ms` (by the hypervisor or the kernel, as nothing else runs in
    it). Returns (hiccups per second, the longest in ms, the share of time lost)."""
    end = time.perf_counter() + seconds
    last, count, longest, lost = time.perf_counter(), 0, 0.0, 0.0
    while last < end:
        now = time.perf_counter()
        gap = now - last
        if gap > over_ms / 1000.0:
            count, longest, lost = count + 1, max(longest, gap), lost + gap
        last = now
    return count / seconds, longest * 1000.0, lost / seconds


def timings_us(fn: Callable[[], object], calls: int, warmup: int = 20) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out * 1e6


def numpy_op_us() -> float:
    """Cost of one small numpy operation here (median of many): a yardstick that lets the
    timings be compared across machines as a ratio."""
    a = np.random.default_rng(0).random(64)
    samples = []
    for _ in range(30):
        t0 = time.perf_counter()
        for _ in range(200):
            a * 2.0
        samples.append((time.perf_counter() - t0) / 200 * 1e6)
    return float(np.median(samples))


def summary() -> int:
    failed = [n for n, ok, _ in RESULTS if not ok]
    print()
    print(f"{len(RESULTS) - len(failed)} of {len(RESULTS)} targets met"
          + (f"; missed: {', '.join(failed)}" if failed else ""))
    RESULTS.clear()
    return 1 if failed else 0
