"""End-to-end latency in the daemon: from a frame's arrival on the PC to the end of the
actuator write that the slice it measured caused, per slice, as the daemon stores it
(`slices.actuator_latency_ms`).

The simulated cell (`cellctl simulate nominal`): the daemon's link, capture, profiler,
control loop and Modbus driver in their loop; the fake IRC5, the fake valve (a pymodbus
server on loopback) and the process on a thread of their own, as other machines; the fake
camera rendering on its thread. The fake camera costs what a RealSense does not: ~7 ms of
rendering per frame, most of one of this machine's two cores at 90 fps, and the GIL with it.
So the figure is an upper bound for the daemon on a real cell.

Target: p99 <= 10 ms. Also printed: the part before profiling (arrival to the frame being
taken: the pose wait and the queue), and the machine's noise floor.
Run: .venv/bin/python benchmarks/daemon_latency.py [--runs N]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import sqlite3
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, hiccups, machine, summary  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402


def _run(db: Path, scenario: str) -> tuple[np.ndarray, np.ndarray]:
    settings = load_settings(None, ["logging.level=error"])
    gc.collect()
    result = asyncio.run(simulate(settings, scenario, db_path=db))
    con = sqlite3.connect(db)
    try:
        rows = np.array(con.execute(
            "SELECT latency_ms, actuator_latency_ms FROM slices WHERE run_id = ? AND "
            "actuator_latency_ms IS NOT NULL", (result.run_id,)).fetchall(), dtype=float)
    finally:
        con.close()
    return rows[:, 0], rows[:, 1]


def _line(name: str, ms: np.ndarray) -> str:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return (f"  {name}: p50 {p50:.2f} ms, p90 {p90:.2f} ms, p99 {p99:.2f} ms, "
            f"max {ms.max():.1f} ms ({ms.size} slices)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2, help="simulated jobs (~25 s each)")
    parser.add_argument("--scenario", default="nominal")
    args = parser.parse_args(argv)
    configure_logging("json", "error")
    print(f"== daemon latency, frame arrival to actuator write, {machine()}")
    rate, longest, lost = hiccups()
    print(f"  machine noise floor: a clock-reading loop is held up > 1 ms {rate:.1f} times/s "
          f"(longest {longest:.1f} ms, {lost * 100:.1f} % of the time lost)")
    before, total, per_run = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            b, t = _run(Path(tmp) / f"run{i}.sqlite", args.scenario)
            before.append(b)
            total.append(t)
            per_run.append(float(np.percentile(t, 99)))
            print(_line(f"run {i + 1} to the write", t))
    b, t = np.concatenate(before), np.concatenate(total)
    print(_line("all runs, arrival to the frame being taken", b))
    print(_line("all runs, arrival to the end of the write", t))
    p99 = float(np.percentile(t, 99))
    check("frame arrival to actuator write p99 <= 10 ms", p99 <= 10.0,
          f"p99 {p99:.2f} ms over {t.size} slices (per run: "
          f"{', '.join(f'{x:.1f}' for x in per_run)} ms)")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
