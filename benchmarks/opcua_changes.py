"""Issue 17's OPC UA number: a client subscribed at 100 ms sees layer and bead changes within
200 ms.

A simulated nominal run with `opcua.enabled=true`; a real asyncua client in a process of its
own (as a plant's SCADA is) subscribes to the machine's `CellState/Job/Layer`, `Job/BeadId`
and `MachineryItemState/CurrentState` with a 100 ms publishing interval and a 0 ms sampling
interval, and stamps every notification as it arrives.

- **Latency** of a change: the client's arrival time minus the value's source timestamp,
  which the daemon sets in the callback where the robot's event reached it (plant/opcua.py);
  both clocks are this machine's wall clock.
- **Whole**: every bead the run database holds must be seen by the client, in order, and
  both layers; a change the client missed counts as a failure, not as a gap in the figures.
- The run's frame-to-valve p99 with the server on and a client subscribed is printed beside,
  with every process on both cores ("shared": the simulated cell's rendering, the client and
  the daemon time-share them); benchmarks/daemon_latency.py --set opcua.enabled=true, with
  the daemon on a core of its own as on a cell PC, is the measure of record for that target.
Run: .venv/bin/python benchmarks/opcua_changes.py [--runs 1]   (~45 s a run)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
from _common import check, machine, summary  # noqa: E402
from ports import free_port  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402

TARGET_MS = 200.0
PUBLISHING_MS = 100


def watch(url: str, cell: str, out: str, ready, stop,  # noqa: ANN001 (mp events)
          cpus: set[int] | None = None) -> None:
    """The SCADA's side: subscribe, stamp each notification, write them out at the stop.
    `cpus`: where it runs (benchmarks/daemon_latency.py keeps it off the daemon's core)."""
    import logging
    import os

    from asyncua import Client

    logging.getLogger("asyncua").setLevel(logging.ERROR)  # its disconnect chatter at the stop
    if cpus:
        os.sched_setaffinity(0, cpus)

    got: list[dict] = []

    class Handler:
        def datachange_notification(self, node, val, data) -> None:  # noqa: ANN001
            v = data.monitored_item.Value
            got.append({"node": node.nodeid.Identifier, "value": getattr(val, "Text", val),
                        "source": v.SourceTimestamp.timestamp() if v.SourceTimestamp else None,
                        "arrived": time.time()})

    async def main() -> None:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                async with Client(url, timeout=5) as client:
                    ns = await client.get_namespace_index("urn:cellctl:ua")
                    di = await client.get_namespace_index("http://opcfoundation.org/UA/DI/")
                    mns = await client.get_namespace_index(
                        "http://opcfoundation.org/UA/Machinery/")
                    m = await client.nodes.objects.get_child([f"{mns}:Machines", f"{ns}:{cell}"])
                    nodes = [await m.get_child([f"{ns}:CellState", f"{ns}:Job", f"{ns}:{n}"])
                             for n in ("Layer", "BeadId")]
                    nodes.append(await m.get_child([f"{di}:MachineryBuildingBlocks",
                                                    f"{mns}:MachineryItemState",
                                                    "0:CurrentState"]))
                    sub = await client.create_subscription(PUBLISHING_MS, Handler())
                    await sub.subscribe_data_change(nodes, sampling_interval=0)
                    ready.set()
                    while not stop.is_set():
                        await asyncio.sleep(0.05)
                    return
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)  # the daemon's server is not up yet

    asyncio.run(main())
    Path(out).write_text(json.dumps(got))


def one_run(tmp: Path) -> dict:
    port = free_port()
    url = f"opc.tcp://127.0.0.1:{port}/cellctl"
    settings = load_settings(None, ["logging.level=error", "opcua.enabled=true",
                                    f"opcua.endpoint={url}", "cell.name=bench-cell"])
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    out = tmp / "seen.json"
    client = ctx.Process(target=watch, args=(url, "bench-cell", str(out), ready, stop))
    client.start()
    db = tmp / "runs.sqlite"
    try:
        result = asyncio.run(simulate(settings, "nominal", db_path=db))
    finally:
        stop.set()
        client.join(30)
    subscribed = ready.is_set()
    seen = json.loads(out.read_text()) if out.exists() else []
    con = sqlite3.connect(db)
    beads = [b for (b,) in con.execute("SELECT bead_id FROM beads ORDER BY rowid")]
    layers = sorted({n for (n,) in con.execute("SELECT DISTINCT layer FROM beads")})
    con.close()

    def values(name: str) -> list:
        return [s for s in seen if str(s["node"]).endswith(name)]

    bead_changes = [s for s in values("Job.BeadId") if s["value"] is not None]
    layer_changes = [s for s in values("Job.Layer") if s["value"] is not None]
    # the first notification of each item is its value at subscription time, not a change
    changes = bead_changes[1:] + layer_changes[1:] + values("CurrentState")[1:]
    lat = np.array([(s["arrived"] - s["source"]) * 1e3 for s in changes if s["source"]])
    return {"subscribed": subscribed, "beads": beads, "layers": layers,
            "beads_seen": [s["value"] for s in bead_changes],
            "layers_seen": [s["value"] for s in layer_changes],
            "states": [s["value"] for s in values("CurrentState")],
            "lat": lat, "p99_ms": result.latency_p99_ms, "faults": result.faults}


def _dedupe(seq: list) -> list:
    return [v for i, v in enumerate(seq) if i == 0 or v != seq[i - 1]]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args(argv)
    configure_logging("json", "error")
    print(f"== OPC UA: a client at {PUBLISHING_MS} ms sees layer and bead changes, {machine()}")
    print("| run | beads stored | beads seen in order | layers seen | changes | latency p50 ms | "
          "p99 ms | max ms | states seen | frame-to-valve p99 ms, shared cores |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    for n in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            r = one_run(Path(tmp))
        rows.append(r)
        lat = r["lat"]
        p50, p99 = np.percentile(lat, [50, 99]) if lat.size else (float("nan"),) * 2
        print(f"| {n + 1} | {len(r['beads'])} | {_dedupe(r['beads_seen']) == r['beads']} | "
              f"{_dedupe(r['layers_seen'])} | {lat.size} | {p50:.1f} | {p99:.1f} | "
              f"{lat.max() if lat.size else float('nan'):.1f} | {_dedupe(r['states'])} | "
              f"{r['p99_ms']:.2f} |", flush=True)
    for n, r in enumerate(rows, 1):
        lat = r["lat"]
        check(f"run {n}: the client saw every bead and layer, in order",
              r["subscribed"] and _dedupe(r["beads_seen"]) == r["beads"] and
              _dedupe(r["layers_seen"]) == r["layers"] and len(r["beads"]) >= 10,
              f"beads {_dedupe(r['beads_seen'])} of {r['beads']}, layers "
              f"{_dedupe(r['layers_seen'])} of {r['layers']}")
        check(f"run {n}: every change within {TARGET_MS:g} ms of the daemon seeing it",
              lat.size > 0 and float(lat.max()) <= TARGET_MS,
              f"max {lat.max() if lat.size else float('nan'):.1f} ms over {lat.size} changes")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
