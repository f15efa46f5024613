"""End-to-end latency in the daemon: from a frame's arrival on the PC to the end of the
actuator write that the slice it measured caused, per slice, as the daemon stores it
(`slices.actuator_latency_ms`).

The simulated cell (`cellctl simulate nominal`): the daemon's link, capture, profiler,
control loop and Modbus driver in their loop, in this process; the fake IRC5, the fake valve
(a pymodbus server on loopback), the process and the fake camera in a process of their own
(cellctl/sim/cell_process.py), the camera's rendering in a third at idle priority
(`camera.fake.render_priority: idle`).

As on a cell PC: there the robot, the valve and the camera are other machines and the daemon
has the PC. Here the simulation needs about 1.3 of this machine's 2 cores (the rendering,
~7 ms a frame at 90 fps, is most of it), so the daemon is given CPU 0 and the simulated
cell the others (`simulate(peer_cpus=...)`); that is the target's layout. The same job with
every process free to use every core is printed too ("shared"), for the record: there the
daemon's latency measures its time-sharing with the simulation.

With `--set asbuilt.enabled=true` the as-built map is fused too, its worker process on the
simulated cell's CPUs (on a cell PC: a core of its own). With `--set opcua.enabled=true`
the OPC UA server runs in the daemon (its thread shares the daemon's CPU) and a client, in a
process on the simulated cell's CPUs, is subscribed at 100 ms through every run.
Target: p99 <= 10 ms. Also printed: the part before profiling (arrival to the frame being
taken: the pose wait and the queue), where the rest goes per run (the frame's slices
measured and handed on, the control step's write request sent, its answer in:
Feedback.latency_stages), and the machine's noise floor.
Run: .venv/bin/python benchmarks/daemon_latency.py [--runs N] [--shared-runs N] [--set K=V]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import multiprocessing as mp
import os
import sqlite3
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
from _common import check, hiccups, machine, summary  # noqa: E402
from opcua_changes import watch  # noqa: E402
from ports import free_port  # noqa: E402

from cellctl.config import Settings, load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402

SETS: list[str] = []  # --set: e.g. asbuilt.enabled=true (the map's fusion on)


STAGES: list[dict[str, dict[str, float]]] = []  # each run's Feedback.latency_stages


def _run(db: Path, scenario: str, peer_cpus: set[int] | None) -> tuple[np.ndarray, np.ndarray]:
    opcua = [f"opcua.endpoint=opc.tcp://127.0.0.1:{free_port()}/cellctl"] \
        if "opcua.enabled=true" in SETS else []
    settings = load_settings(None, ["logging.level=error", "camera.fake.render_priority=idle",
                                    *SETS, *opcua, *([f"asbuilt.worker_cpus={sorted(peer_cpus)}"]
                                                     if peer_cpus else [])])
    gc.collect()
    with _scada(settings, peer_cpus, db.parent):
        result = asyncio.run(simulate(settings, scenario, db_path=db, peer_cpus=peer_cpus))
    STAGES.append(result.latency_stages_ms)
    con = sqlite3.connect(db)
    try:
        rows = np.array(con.execute(
            "SELECT latency_ms, actuator_latency_ms FROM slices WHERE run_id = ? AND "
            "actuator_latency_ms IS NOT NULL", (result.run_id,)).fetchall(), dtype=float)
    finally:
        con.close()
    return rows[:, 0], rows[:, 1]


@contextlib.contextmanager
def _scada(settings: Settings, cpus: set[int] | None, tmp: Path) -> Iterator[None]:
    """With opcua on: a plant's client subscribed at 100 ms through the run, in a process of
    its own on the simulated cell's CPUs (benchmarks/opcua_changes.py's)."""
    if not settings.opcua.enabled:
        yield
        return
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    client = ctx.Process(target=watch, args=(settings.opcua.endpoint, settings.cell.name,
                                             str(tmp / "scada.json"), ready, stop, cpus))
    client.start()
    try:
        yield
    finally:
        stop.set()
        client.join(30)
        print(f"    OPC UA client subscribed: {ready.is_set()}")


def _line(name: str, ms: np.ndarray) -> str:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return (f"  {name}: p50 {p50:.2f} ms, p90 {p90:.2f} ms, p99 {p99:.2f} ms, "
            f"max {ms.max():.1f} ms ({ms.size} slices)")


def _layout() -> tuple[set[int], set[int]] | None:
    """The daemon's CPU and the simulated cell's: the first CPU, and the rest."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None
    return ({cpus[0]}, set(cpus[1:])) if len(cpus) >= 2 else None


def _runs(label: str, n: int, scenario: str, peer_cpus: set[int] | None,
          tmp: Path) -> tuple[np.ndarray, np.ndarray, list[float]]:
    before, total, per_run = [], [], []
    for i in range(n):
        b, t = _run(tmp / f"{label}{i}.sqlite", scenario, peer_cpus)
        before.append(b)
        total.append(t)
        per_run.append(float(np.percentile(t, 99)))
        print(_line(f"{label} run {i + 1} to the write", t))
        print("    where it goes (ms from arrival, p50 / p90 / p99): " + "; ".join(
            f"{stage} {v['p50']:.2f} / {v['p90']:.2f} / {v['p99']:.2f}"
            for stage, v in STAGES[-1].items()))
    return np.concatenate(before), np.concatenate(total), per_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2,
                        help="simulated jobs with the daemon on a core of its own (~25 s each)")
    parser.add_argument("--shared-runs", type=int, default=1,
                        help="simulated jobs with every process on every core (for the record)")
    parser.add_argument("--scenario", default="nominal")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting for the simulated runs, e.g. asbuilt.enabled=true (the "
                        "as-built fusion's worker then runs on the simulated cell's CPUs)")
    args = parser.parse_args(argv)
    SETS[:] = args.set
    configure_logging("json", "error")
    print(f"== daemon latency, frame arrival to actuator write, {machine()}")
    rate, longest, lost = hiccups()
    print(f"  machine noise floor: a clock-reading loop is held up > 1 ms {rate:.1f} times/s "
          f"(longest {longest:.1f} ms, {lost * 100:.1f} % of the time lost)")
    layout = _layout()
    with tempfile.TemporaryDirectory() as tmp:
        if args.shared_runs:
            _, t, per_run = _runs("shared", args.shared_runs, args.scenario, None, Path(tmp))
            print(_line("shared, all runs, arrival to the end of the write", t))
        if layout is None:
            print("  one CPU only: the daemon cannot have a core of its own; the cell layout "
                  "is the shared one")
            daemon_cpus, peer_cpus = None, None
        else:
            daemon_cpus, peer_cpus = layout
            saved = os.sched_getaffinity(0)
            os.sched_setaffinity(0, daemon_cpus)  # this thread; the daemon's threads inherit it
            print(f"  cell layout: the daemon on CPU {sorted(daemon_cpus)}, the simulated cell "
                  f"on CPU {sorted(peer_cpus)}")
        try:
            b, t, per_run = _runs("cell", args.runs, args.scenario, peer_cpus, Path(tmp))
        finally:
            if daemon_cpus is not None:
                os.sched_setaffinity(0, saved)
    print(_line("cell layout, all runs, arrival to the frame being taken", b))
    print(_line("cell layout, all runs, arrival to the end of the write", t))
    p99 = float(np.percentile(t, 99))
    check("frame arrival to actuator write p99 <= 10 ms", p99 <= 10.0,
          f"p99 {p99:.2f} ms over {t.size} slices (per run: "
          f"{', '.join(f'{x:.1f}' for x in per_run)} ms)")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
