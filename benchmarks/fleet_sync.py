"""Issue 17's sync number: a run of 210 slices (the simulated nominal job) synced to
PostgreSQL in under 2 s, and a second sync sends nothing.

PostgreSQL is a throwaway cluster (tests/postgres.py: initdb in a temporary directory,
fsync off, as the tests use it); the run database is made by `cellctl simulate nominal`
(~35 s, real time). Timed: the whole `cellctl sync` (connect, the schema, every table).
Run: .venv/bin/python benchmarks/fleet_sync.py
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import psycopg  # noqa: E402
from _common import check, machine, summary  # noqa: E402
from postgres import Postgres, available  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.plant.fleet import open_source, sync  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402


def timed_sync(db: Path, dsn: str):
    start = time.perf_counter()
    src = open_source(db)
    with psycopg.connect(dsn, autocommit=True) as pg:
        report = sync(src, pg)
    src.close()
    return report, time.perf_counter() - start


def main() -> int:
    configure_logging("json", "error")
    print(f"== cellctl sync of a simulated run to PostgreSQL, {machine()}")
    if not available():
        print("  PostgreSQL is not installed (scripts/system-deps.sh): skipped")
        return 0
    pg = Postgres()
    pg.start()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            db = Path(tmp) / "runs.sqlite"
            asyncio.run(simulate(load_settings(None, ["logging.level=error"]), "nominal",
                                 db_path=db))
            first, t1 = timed_sync(db, pg.dsn)
            second, t2 = timed_sync(db, pg.dsn)
        print(f"  first sync: {first.as_dict()} in {t1:.3f} s")
        print(f"  second sync: {second.as_dict()} in {t2:.3f} s")
        check("a run of ~210 slices synced in under 2 s", first.slices >= 200 and t1 < 2.0,
              f"{first.slices} slices, {first.sent} rows in {t1:.3f} s")
        check("a second sync sends nothing", second.sent == 0, f"{second.sent} rows sent")
    finally:
        pg.stop()
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
