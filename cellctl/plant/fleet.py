"""A fleet's runs in one PostgreSQL (issue 17; docs/plant.md): `cellctl sync` pushes a cell's
runs, beads, slices, corrections and faults from its SQLite run database, which stays the
source of truth.

- **Idempotent.** Append-only tables (slices, corrections, faults) go by SQLite rowid: a
  watermark per cell and table (`cellctl_sync`) is moved in the same transaction as the rows
  it covers, so a second sync sends nothing and a sync cut off by the network resumes after
  the last batch that committed. Runs and beads change after they are written (a run ends, a
  bead gets its end time): they are compared with what PostgreSQL holds and only a changed
  row is sent. Every insert is an upsert on the natural key, so a row sent twice (a slice
  rewritten in SQLite gets a new rowid) is stored once.
- **Keyed on the cell.** Every row carries `cell` (the run's `cell.name`): a fleet's cells
  must have distinct names.
- **Time first.** Slices, corrections and faults are keyed on wall-clock time (`time`,
  timestamptz: a run's monotonic `t` plus its offset). Where the TimescaleDB extension can be
  had the three become hypertables on it; otherwise plain tables with an index on time.
- **Bounded work.** Batches of BATCH rows, each its own transaction.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

BATCH = 5000
TIMED = ("slices", "corrections", "faults")

SCHEMA = """
CREATE TABLE IF NOT EXISTS cellctl_runs (
    cell TEXT NOT NULL, run_id INTEGER NOT NULL, started TIMESTAMPTZ, ended TIMESTAMPTZ,
    state TEXT, note TEXT, settings JSONB, PRIMARY KEY (cell, run_id));
CREATE TABLE IF NOT EXISTS cellctl_beads (
    cell TEXT NOT NULL, run_id INTEGER NOT NULL, bead_id INTEGER NOT NULL, layer INTEGER,
    target_width_mm DOUBLE PRECISION, target_height_mm DOUBLE PRECISION,
    nominal_flow DOUBLE PRECISION, t_start TIMESTAMPTZ, t_end TIMESTAMPTZ,
    PRIMARY KEY (cell, run_id, bead_id));
CREATE TABLE IF NOT EXISTS cellctl_slices (
    time TIMESTAMPTZ NOT NULL, cell TEXT NOT NULL, run_id INTEGER NOT NULL,
    bead_id INTEGER NOT NULL, layer INTEGER, idx INTEGER NOT NULL, s_mm DOUBLE PRECISION,
    x_mm DOUBLE PRECISION, y_mm DOUBLE PRECISION, z_mm DOUBLE PRECISION,
    width_mm DOUBLE PRECISION, height_mm DOUBLE PRECISION, area_mm2 DOUBLE PRECISION,
    own_area_mm2 DOUBLE PRECISION, centre_mm DOUBLE PRECISION, fill TEXT, ok BOOLEAN,
    reason TEXT, flow_cmd DOUBLE PRECISION, latency_ms DOUBLE PRECISION,
    actuator_latency_ms DOUBLE PRECISION, speed_mm_s DOUBLE PRECISION,
    behind_mm DOUBLE PRECISION, top_z_mm DOUBLE PRECISION, turn_deg DOUBLE PRECISION,
    frame INTEGER, PRIMARY KEY (cell, run_id, bead_id, idx, time));
CREATE TABLE IF NOT EXISTS cellctl_corrections (
    time TIMESTAMPTZ NOT NULL, cell TEXT NOT NULL, run_id INTEGER NOT NULL,
    seq BIGINT NOT NULL, cause TEXT, value DOUBLE PRECISION, detail TEXT,
    PRIMARY KEY (cell, run_id, seq, time));
CREATE TABLE IF NOT EXISTS cellctl_faults (
    time TIMESTAMPTZ NOT NULL, cell TEXT NOT NULL, run_id INTEGER NOT NULL,
    seq BIGINT NOT NULL, code TEXT, severity TEXT, message TEXT, detail TEXT, action TEXT,
    repeats INTEGER, PRIMARY KEY (cell, run_id, seq, time));
CREATE TABLE IF NOT EXISTS cellctl_sync (
    cell TEXT NOT NULL, table_name TEXT NOT NULL, last_rowid BIGINT NOT NULL,
    PRIMARY KEY (cell, table_name));
"""

# SQLite column -> PostgreSQL column, per append-only table (`time` is made from `t`)
COLUMNS = {
    "slices": ("run_id", "bead_id", "layer", "idx", "s_mm", "x_mm", "y_mm", "z_mm",
               "width_mm", "height_mm", "area_mm2", "own_area_mm2", "centre_mm", "fill", "ok",
               "reason", "flow_cmd", "latency_ms", "actuator_latency_ms", "speed_mm_s",
               "behind_mm", "top_z_mm", "turn_deg", "frame"),
    "corrections": ("run_id", "cause", "value", "detail"),
    "faults": ("run_id", "code", "severity", "message", "detail", "action", "repeats"),
}
KEYS = {"slices": ("cell", "run_id", "bead_id", "idx", "time"),
        "corrections": ("cell", "run_id", "seq", "time"),
        "faults": ("cell", "run_id", "seq", "time")}


class SyncError(Exception):
    """The sync cannot go on: named with what to check (the data sent so far is kept)."""


@dataclass
class SyncReport:
    runs: int = 0
    beads: int = 0
    slices: int = 0
    corrections: int = 0
    faults: int = 0
    hypertables: bool = False

    @property
    def sent(self) -> int:
        return self.runs + self.beads + self.slices + self.corrections + self.faults

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "sent": self.sent}


def _wall(t: float | None, offset: float | None) -> datetime | None:
    if t is None:
        return None
    return datetime.fromtimestamp(t + (offset or 0.0), UTC)


def open_source(path: Path) -> sqlite3.Connection:
    """The cell's run database, read only (the daemon may be writing it)."""
    if not path.is_file():
        raise SyncError(f"{path}: no run database there (store.path)")
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
    con.row_factory = sqlite3.Row
    try:
        con.execute("SELECT 1 FROM runs LIMIT 1")
    except sqlite3.DatabaseError as exc:
        raise SyncError(f"{path}: not a cellctl run database ({exc})") from None
    return con


def prepare(pg) -> bool:
    """The fleet's tables (created if missing); True where they are TimescaleDB hypertables."""
    with pg.transaction():
        pg.execute(SCHEMA)
    hyper = False
    available = pg.execute(
        "SELECT 1 FROM pg_available_extensions WHERE name = 'timescaledb'").fetchone()
    if available:
        with pg.transaction():
            pg.execute("CREATE EXTENSION IF NOT EXISTS timescaledb")
            for table in TIMED:
                pg.execute("SELECT create_hypertable(%s, 'time', if_not_exists => TRUE, "
                           "migrate_data => TRUE)", (f"cellctl_{table}",))
        hyper = True
    else:
        with pg.transaction():
            for table in TIMED:
                pg.execute(f"CREATE INDEX IF NOT EXISTS cellctl_{table}_time ON "
                           f"cellctl_{table} (time)")
    return hyper


def sync(src: sqlite3.Connection, pg) -> SyncReport:
    """Everything of `src` that PostgreSQL (`pg`, a psycopg connection) lacks."""
    report = SyncReport(hypertables=prepare(pg))
    runs = src.execute("SELECT * FROM runs ORDER BY id").fetchall()
    for cell in sorted({r["cell"] for r in runs}):
        mine = [r for r in runs if r["cell"] == cell]
        report.runs += _sync_runs(pg, cell, mine)
        report.beads += _sync_beads(src, pg, cell)
        for table in TIMED:
            setattr(report, table, getattr(report, table) + _sync_appended(src, pg, cell, table))
    return report


def _sync_runs(pg, cell: str, runs: list[sqlite3.Row]) -> int:
    held = {r[0]: (r[1], r[2]) for r in pg.execute(
        "SELECT run_id, state, ended FROM cellctl_runs WHERE cell = %s", (cell,))}
    rows = []
    for r in runs:
        ended = _wall(r["ended"], 0.0)
        if held.get(r["id"]) != (r["state"], ended):
            rows.append((cell, r["id"], _wall(r["started"], 0.0), ended, r["state"], r["note"],
                         r["settings"]))
    if rows:
        with pg.transaction(), pg.cursor() as cur:
            cur.executemany(
                "INSERT INTO cellctl_runs (cell, run_id, started, ended, state, note, settings) "
                "VALUES (%s, %s, %s, %s, %s, %s, %s::jsonb) ON CONFLICT (cell, run_id) DO "
                "UPDATE SET ended = EXCLUDED.ended, state = EXCLUDED.state", rows)
    return len(rows)


def _sync_beads(src: sqlite3.Connection, pg, cell: str) -> int:
    held = {(r[0], r[1]): r[2] for r in pg.execute(
        "SELECT run_id, bead_id, t_end FROM cellctl_beads WHERE cell = %s", (cell,))}
    rows = []
    for b in src.execute("SELECT b.*, r.mono_offset_s AS offset_ FROM beads b JOIN runs r ON "
                         "r.id = b.run_id WHERE r.cell = ?", (cell,)):
        t_end = _wall(b["t_end"], b["offset_"])
        key = (b["run_id"], b["bead_id"])
        if key not in held or held[key] != t_end:
            rows.append((cell, b["run_id"], b["bead_id"], b["layer"], b["target_width_mm"],
                         b["target_height_mm"], b["nominal_flow"],
                         _wall(b["t_start"], b["offset_"]), t_end))
    if rows:
        with pg.transaction(), pg.cursor() as cur:
            cur.executemany(
                "INSERT INTO cellctl_beads (cell, run_id, bead_id, layer, target_width_mm, "
                "target_height_mm, nominal_flow, t_start, t_end) VALUES (%s, %s, %s, %s, %s, "
                "%s, %s, %s, %s) ON CONFLICT (cell, run_id, bead_id) DO UPDATE SET "
                "t_end = EXCLUDED.t_end, t_start = EXCLUDED.t_start", rows)
    return len(rows)


def _batches(src: sqlite3.Connection, cell: str, table: str, after: int
             ) -> Iterator[list[sqlite3.Row]]:
    while True:
        rows = src.execute(
            f"SELECT x.rowid AS rowid_, x.*, r.mono_offset_s AS offset_ FROM {table} x JOIN "
            f"runs r ON r.id = x.run_id WHERE r.cell = ? AND x.rowid > ? ORDER BY x.rowid "
            f"LIMIT ?", (cell, after, BATCH)).fetchall()
        if not rows:
            return
        yield rows
        after = rows[-1]["rowid_"]


def _sync_appended(src: sqlite3.Connection, pg, cell: str, table: str) -> int:
    mark = pg.execute("SELECT last_rowid FROM cellctl_sync WHERE cell = %s AND table_name = %s",
                      (cell, table)).fetchone()
    cols = COLUMNS[table]
    seq = table != "slices"  # corrections and faults have no key of their own: their rowid
    names = ["time", "cell", *cols, *(["seq"] if seq else [])]
    keys = KEYS[table]
    update = ", ".join(f"{c} = EXCLUDED.{c}" for c in names if c not in keys)
    sql = (f"INSERT INTO cellctl_{table} ({', '.join(names)}) VALUES "
           f"({', '.join(['%s'] * len(names))}) ON CONFLICT ({', '.join(keys)}) DO UPDATE SET "
           f"{update}")
    sent = 0
    for rows in _batches(src, cell, table, mark[0] if mark else 0):
        values = []
        for r in rows:
            row = [_wall(r["t"], r["offset_"]), cell,
                   *(bool(r[c]) if c == "ok" else r[c] for c in cols)]
            values.append((*row, r["rowid_"]) if seq else tuple(row))
        with pg.transaction(), pg.cursor() as cur:
            cur.executemany(sql, values)
            cur.execute("INSERT INTO cellctl_sync (cell, table_name, last_rowid) VALUES "
                        "(%s, %s, %s) ON CONFLICT (cell, table_name) DO UPDATE SET "
                        "last_rowid = EXCLUDED.last_rowid", (cell, table, rows[-1]["rowid_"]))
        sent += len(rows)
    return sent
