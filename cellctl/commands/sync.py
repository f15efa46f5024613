"""`cellctl sync`: push this cell's runs (runs, beads, slices, corrections, faults) from its
run database to the fleet's PostgreSQL (`--postgres DSN` or `fleet.postgres`), once, or
every `fleet.every_s` with --follow until SIGINT/SIGTERM. Idempotent and resumable: a second
sync sends nothing, and one cut off goes on where the last committed batch ended
(cellctl/plant/fleet.py, docs/plant.md). The run database stays the source of truth."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

from cellctl.aio import wait_set
from cellctl.config import Settings
from cellctl.log import get_logger

log = get_logger("cellctl.sync")


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("sync", parents=[parent], help="push the runs to the fleet's PostgreSQL",
                       description=__doc__)
    p.add_argument("--postgres", metavar="DSN", default=None,
                   help="libpq connection string or URI (default: fleet.postgres)")
    p.add_argument("--db", metavar="PATH", default=None,
                   help="the run database (default: store.path)")
    p.add_argument("--follow", action="store_true",
                   help="sync again every fleet.every_s until SIGINT/SIGTERM")
    p.add_argument("--json", action="store_true", help="one JSON object per sync")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    dsn = args.postgres or settings.fleet.postgres
    if not dsn:
        print("cellctl: no PostgreSQL given: --postgres DSN or fleet.postgres", file=sys.stderr)
        return 2
    db = Path(args.db or settings.store.path)
    if not args.follow:
        return _once(dsn, db, args.json)
    return asyncio.run(_follow(dsn, db, args.json, settings.fleet.every_s))


def _once(dsn: str, db: Path, as_json: bool) -> int:
    import psycopg

    from cellctl.plant.fleet import SyncError, open_source, sync

    start = time.perf_counter()
    try:
        src = open_source(db)
    except SyncError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 1
    try:
        with psycopg.connect(dsn, autocommit=True, connect_timeout=10) as pg:
            report = sync(src, pg)
    except psycopg.Error as exc:
        print(f"cellctl: PostgreSQL {_safe(dsn)}: {str(exc).strip()}; what was sent in "
              f"committed batches is kept, and the next sync goes on from there",
              file=sys.stderr)
        return 1
    finally:
        src.close()
    out = {**report.as_dict(), "db": str(db), "seconds": round(time.perf_counter() - start, 3)}
    print(json.dumps(out) if as_json else
          f"synced {db} to {_safe(dsn)}: {report.runs} runs, {report.beads} beads, "
          f"{report.slices} slices, {report.corrections} corrections, {report.faults} faults "
          f"in {out['seconds']:.2f} s" + (" (hypertables)" if report.hypertables else ""))
    return 0


async def _follow(dsn: str, db: Path, as_json: bool, every_s: float) -> int:
    from cellctl.service.signals import stop_on_signals

    stop = asyncio.Event()
    with stop_on_signals(stop):
        while not stop.is_set():
            code = await asyncio.to_thread(_once, dsn, db, as_json)
            if code != 0:
                log.warning("sync_failed", retry_in_s=every_s)
            await wait_set(stop, every_s)
    return 0


def _safe(dsn: str) -> str:
    """The DSN without a password in it, for messages."""
    import re

    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", re.sub(r"password=\S+", "password=***",
                                                             dsn))
