"""Issue 17's MQTT number: a simulated nominal run with `mqtt.enabled=true` delivers every
slice once, in order, to a subscriber on `.../slices`, even with the broker restarted mid-run;
anything lost is counted and faulted.

The broker is a real mosquitto (tests/mosquitto.py: persistence on, as a plant's broker), the
subscriber a real client with a persistent QoS 1 session (a historian's). Mid-run the broker
is stopped for `--down-s` and started again. Scored against the run database, the cell's
source of truth: every stored slice must arrive; arriving twice is allowed by QoS 1 (at least
once) and is counted; a subscriber keys slices on (run_id, bead_id, idx). Also printed: the
run's frame-to-valve p99 with the publisher on (benchmarks/daemon_latency.py is the measure
of record for that target) and the publisher's faults.
Run: .venv/bin/python benchmarks/mqtt_delivery.py [--down-s 2] [--runs 1]   (~40 s a run)
"""

from __future__ import annotations

import argparse
import asyncio
import sqlite3
import sys
import tempfile
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _common import check, machine, summary  # noqa: E402
from mosquitto import Broker, Subscriber  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402

RESTART_AT_S = 12.0  # into the job (25 s): layer 0's last beads


def one_run(tmp: Path, down_s: float) -> dict:
    broker = Broker(tmp)
    broker.start()
    sub = Subscriber(broker.port, "bench/cell/#", client_id=f"historian-{tmp.name}")
    db = tmp / "runs.sqlite"
    settings = load_settings(None, [
        "logging.level=error", "mqtt.enabled=true", "mqtt.host=127.0.0.1",
        f"mqtt.port={broker.port}", "mqtt.prefix=bench/cell", "mqtt.reconnect_s=0.2"])

    def restart() -> None:
        broker.stop()
        threading.Event().wait(down_s)
        broker.start()

    timer = threading.Timer(RESTART_AT_S, restart)
    timer.start()
    try:
        result = asyncio.run(simulate(settings, "nominal", db_path=db))
    finally:
        timer.cancel()
        timer.join()
    con = sqlite3.connect(db)
    stored = [(r, b, i) for r, b, i in con.execute(
        "SELECT run_id, bead_id, idx FROM slices ORDER BY rowid")]
    con.close()
    got = sub.wait_for("/slices", len(stored), timeout_s=30.0)
    sub.close()
    broker.stop()
    keys = [(m["run_id"], m["bead_id"], m["idx"]) for m in got]
    first: list[tuple] = []
    seen: set[tuple] = set()
    for k in keys:
        if k not in seen:
            seen.add(k)
            first.append(k)
    return {"stored": len(stored), "received": len(keys), "unique": len(first),
            "missing": len(set(stored) - seen), "in_order": first == stored,
            "duplicates": len(keys) - len(first), "faults": result.faults,
            "latency_p99_ms": result.latency_p99_ms}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--down-s", type=float, default=2.0, help="how long the broker is away")
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args(argv)
    configure_logging("json", "error")
    print(f"== MQTT delivery through a broker restart, {machine()}")
    print("| run | slices stored | received | unique | missing | in order | duplicates | "
          "MQTT_DOWN | MQTT_DROPPED | frame-to-valve p99 ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for n in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            r = one_run(Path(tmp), args.down_s)
        rows.append(r)
        f = r["faults"]
        print(f"| {n + 1} | {r['stored']} | {r['received']} | {r['unique']} | {r['missing']} | "
              f"{r['in_order']} | {r['duplicates']} | {f.get('MQTT_DOWN', 0)} | "
              f"{f.get('MQTT_DROPPED', 0)} | {r['latency_p99_ms']:.2f} |", flush=True)
    for n, r in enumerate(rows, 1):
        check(f"run {n}: every stored slice reached the subscriber, in order, with the "
              f"broker away {args.down_s:g} s mid-run",
              r["missing"] == 0 and r["in_order"] and r["stored"] > 150,
              f"{r['unique']} of {r['stored']} slices, {r['duplicates']} arrived twice, "
              f"{r['faults'].get('MQTT_DROPPED', 0)} dropped")
        check(f"run {n}: the broker's loss was faulted", r["faults"].get("MQTT_DOWN", 0) >= 1,
              f"MQTT_DOWN x{r['faults'].get('MQTT_DOWN', 0)}")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
