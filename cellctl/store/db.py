"""The run store: one SQLite database per cell, everything the daemon measured and did.

Why SQLite in WAL mode: one writer (the daemon) and any number of readers (`cellctl runs`,
`cellctl export`, a report) at once; each transaction is atomic and durable on its own, so
committing every slice before the next is taken costs one WAL append (23 µs median, 0.1 ms
p99 here with `synchronous=NORMAL`, 2,000 slices). After a `kill -9` the database opens at its last commit
and passes `PRAGMA integrity_check`.

`synchronous=NORMAL` in WAL mode can lose the last transactions on a power cut (the OS had
them, the disk not yet), never on a process kill. `store.durable: true` sets FULL, at a
few ms per commit, for cells where a power cut must not lose a slice either.

Schema versions are `PRAGMA user_version`; `MIGRATIONS[i]` takes version i to i + 1, so an
old database is brought up to date when opened. The schema is documented in docs/store.md.
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

SLICE_COLUMNS = (
    "run_id", "bead_id", "layer", "idx", "s_mm", "t", "x_mm", "y_mm", "z_mm", "width_mm",
    "height_mm", "area_mm2", "centre_mm", "fill", "ok", "reason", "flow_cmd", "latency_ms",
    "speed_mm_s", "behind_mm", "top_z_mm", "turn_deg", "frame", "actuator_latency_ms",
    "own_area_mm2",
)

LAID_COLUMNS = ("run_id", "bead_id", "layer", "s_mm", "width_mm", "height_mm", "area_mm2")

MIGRATIONS: tuple[str, ...] = (
    # 0 -> 1: the first schema
    """
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        started REAL NOT NULL,           -- wall clock, s since the epoch
        ended REAL,
        state TEXT NOT NULL CHECK (state IN ('running', 'finished', 'interrupted')),
        cell TEXT NOT NULL,
        settings TEXT NOT NULL,          -- the settings in force, JSON
        note TEXT
    );
    CREATE TABLE jobs (
        id INTEGER PRIMARY KEY, run_id INTEGER NOT NULL REFERENCES runs(id),
        name TEXT, t_start REAL, t_end REAL
    );
    CREATE TABLE beads (
        run_id INTEGER NOT NULL REFERENCES runs(id), bead_id INTEGER NOT NULL,
        layer INTEGER NOT NULL, target_width_mm REAL, target_height_mm REAL,
        nominal_flow REAL, t_start REAL, t_end REAL,
        PRIMARY KEY (run_id, bead_id)
    );
    CREATE TABLE slices (
        run_id INTEGER NOT NULL REFERENCES runs(id),
        bead_id INTEGER NOT NULL, layer INTEGER NOT NULL, idx INTEGER NOT NULL,
        s_mm REAL NOT NULL,              -- arc length along the bead
        t REAL NOT NULL,                 -- PC time of the frame's exposure (monotonic)
        x_mm REAL, y_mm REAL, z_mm REAL, -- world position of the slice (the nozzle path)
        width_mm REAL, height_mm REAL, area_mm2 REAL, centre_mm REAL,
        fill TEXT, ok INTEGER NOT NULL, reason TEXT,
        flow_cmd REAL,                   -- the setpoint when the slice was measured
        latency_ms REAL,                 -- frame arrival to the slice's record
        speed_mm_s REAL, behind_mm REAL, top_z_mm REAL, turn_deg REAL, frame INTEGER,
        PRIMARY KEY (run_id, bead_id, idx)
    );
    CREATE TABLE gaps (
        run_id INTEGER NOT NULL REFERENCES runs(id), bead_id INTEGER NOT NULL,
        layer INTEGER, first_idx INTEGER, last_idx INTEGER, s_from_mm REAL, s_to_mm REAL,
        reason TEXT
    );
    CREATE TABLE events (
        run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, kind TEXT NOT NULL,
        detail TEXT
    );
    CREATE TABLE corrections (
        run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, cause TEXT NOT NULL,
        value REAL, detail TEXT
    );
    CREATE TABLE faults (
        run_id INTEGER NOT NULL REFERENCES runs(id), t REAL NOT NULL, code TEXT NOT NULL,
        severity TEXT NOT NULL, message TEXT NOT NULL, detail TEXT, action TEXT,
        repeats INTEGER NOT NULL DEFAULT 0
    );
    CREATE INDEX slices_by_time ON slices (run_id, t);
    CREATE INDEX faults_by_time ON faults (run_id, t);
    """,
    # 1 -> 2: every `t` is the PC's monotonic clock; a run knows its offset to the wall clock
    # (wall = t + mono_offset_s), and a slice the latency to the actuator write it caused
    """
    ALTER TABLE runs ADD COLUMN mono_offset_s REAL;
    ALTER TABLE slices ADD COLUMN actuator_latency_ms REAL;
    """,
    # 2 -> 3: the layers of each job, as the robot announced them; a slice's own section
    # beside a neighbour (capture/surface.py)
    """
    ALTER TABLE slices ADD COLUMN own_area_mm2 REAL;
    CREATE TABLE layers (
        run_id INTEGER NOT NULL REFERENCES runs(id), job_id INTEGER REFERENCES jobs(id),
        layer INTEGER NOT NULL, t_start REAL NOT NULL, t_end REAL
    );
    CREATE INDEX layers_by_run ON layers (run_id, layer);
    """,
    # 3 -> 4: what a simulated run's process really laid along each bead (the truth the
    # measured slices can be compared with); a real run has no rows
    """
    CREATE TABLE laid (
        run_id INTEGER NOT NULL REFERENCES runs(id), bead_id INTEGER NOT NULL,
        layer INTEGER NOT NULL,
        s_mm REAL NOT NULL,              -- arc length along the bead, as slices.s_mm
        width_mm REAL, height_mm REAL, area_mm2 REAL,
        PRIMARY KEY (run_id, bead_id, s_mm)
    );
    """,
    # 4 -> 5: the as-built part, one height map per layer (cellctl/asbuilt), as npz bytes
    """
    CREATE TABLE layer_maps (
        run_id INTEGER NOT NULL REFERENCES runs(id), layer INTEGER NOT NULL,
        x0_mm REAL NOT NULL, y0_mm REAL NOT NULL, cell_mm REAL NOT NULL,
        nx INTEGER NOT NULL, ny INTEGER NOT NULL,
        cells_seen INTEGER NOT NULL,
        npz BLOB NOT NULL,               -- LayerGrid.save's layer-N.npz
        PRIMARY KEY (run_id, layer)
    );
    """,
)


class StoreError(Exception):
    """The database cannot be used: named with its path and what to do."""


def connect(path: str | Path, *, durable: bool = False) -> sqlite3.Connection:
    """Open (creating and migrating as needed) the cell's database."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    except (OSError, sqlite3.Error) as exc:
        raise StoreError(f"{path}: cannot open the run database ({exc}); check the directory "
                         f"exists and the daemon's user may write it (store.path)") from None
    db.row_factory = sqlite3.Row
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
        db.execute("PRAGMA foreign_keys=ON")
        db.execute("PRAGMA busy_timeout=5000")
        _migrate(db, path)
    except sqlite3.DatabaseError as exc:
        db.close()
        raise StoreError(f"{path}: not a usable run database ({exc}); move it aside and the "
                         f"daemon starts a new one") from None
    return db


def _migrate(db: sqlite3.Connection, path: Path) -> None:
    version = db.execute("PRAGMA user_version").fetchone()[0]
    if version > len(MIGRATIONS):
        raise StoreError(f"{path}: schema version {version} is newer than this cellctl's "
                         f"({len(MIGRATIONS)}); use the cellctl that wrote it")
    for v in range(version, len(MIGRATIONS)):
        db.executescript("BEGIN;" + MIGRATIONS[v] + f"; PRAGMA user_version={v + 1}; COMMIT;")


@contextlib.contextmanager
def transaction(db: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """The statements inside, committed together or not at all. The connection is in
    autocommit mode (`isolation_level=None`), where `with db:` opens no transaction: each
    statement committed on its own, and a batch of slices could land in part."""
    db.execute("BEGIN")
    try:
        yield db
    except BaseException:
        db.execute("ROLLBACK")
        raise
    db.execute("COMMIT")


class RunStore:
    """One run's writer. Every `add_*` commits before it returns. Thread-safe: the loop
    writes slices while a device thread may raise a fault (CAMERA_TIMEOUT), and one
    connection's transactions must not interleave."""

    def __init__(self, path: str | Path, *, cell: str, settings: dict[str, Any],
                 durable: bool = False, note: str | None = None) -> None:
        self.path = Path(path)
        self.db = connect(self.path, durable=durable)
        now = time.time()
        self.mono_offset_s = now - time.monotonic()
        # a run still 'running' was interrupted (the daemon was killed): say so
        self.interrupted = [r["id"] for r in self.db.execute(
            "SELECT id FROM runs WHERE state = 'running'")]
        with transaction(self.db):
            self.db.execute("UPDATE runs SET state = 'interrupted', ended = COALESCE(ended, ?) "
                            "WHERE state = 'running'", (now,))
            cur = self.db.execute(
                "INSERT INTO runs (started, state, cell, settings, note, mono_offset_s) VALUES "
                "(?, 'running', ?, ?, ?, ?)", (now, cell, json.dumps(settings), note,
                                              self.mono_offset_s))
        self.run_id = int(cur.lastrowid)
        self._lock = threading.Lock()
        self.slices = 0
        self.job_id: int | None = None  # the job in progress (JOB_START .. JOB_END)
        self.flow_cmd: float | None = None  # the setpoint in force, stored with each slice
        self._pending: list[dict[str, Any]] = []  # slices added with defer=True, not committed
        # called with each batch of slice rows once committed (the plant's MQTT publisher):
        # what leaves the cell is what the store holds
        self.on_commit: Callable[[list[dict[str, Any]]], None] | None = None

    def add_slice(self, record: dict[str, Any], *, defer: bool = False) -> None:
        """Commit a slice; with `defer`, only queue it for `commit_pending`. The daemon
        defers so the commit overlaps the actuator write the slice caused instead of delaying
        it, and commits before it takes the next frame. Anything that refers to a slice
        (`set_actuator_latency`) commits what is queued first."""
        row = {c: record.get(c) for c in SLICE_COLUMNS}
        row.update(run_id=self.run_id, idx=record["index"], ok=int(bool(record["ok"])),
                   flow_cmd=record.get("flow_cmd", self.flow_cmd))
        with self._lock:
            self._pending.append(row)
            rows = [] if defer else self._commit_pending_locked()
        self._committed(rows)

    def commit_pending(self) -> None:
        """Commit the slices queued by `add_slice(..., defer=True)`."""
        with self._lock:
            rows = self._commit_pending_locked()
        self._committed(rows)

    def _commit_pending_locked(self) -> list[dict[str, Any]]:
        """The queued slices committed; the rows, for `_committed` once the lock is let go."""
        if not self._pending:
            return []
        with transaction(self.db):
            self.db.executemany(f"INSERT OR REPLACE INTO slices ({', '.join(SLICE_COLUMNS)}) "
                                f"VALUES ({', '.join(':' + c for c in SLICE_COLUMNS)})",
                                self._pending)
        self.slices += len(self._pending)
        rows, self._pending = self._pending, []
        return rows

    def _committed(self, rows: list[dict[str, Any]]) -> None:
        """`on_commit`, outside the lock: what it calls may raise a fault, which the store's
        fault listener writes here."""
        if rows and self.on_commit is not None:
            self.on_commit(rows)

    def layer_summary(self, layer: int) -> dict[str, Any]:
        """One layer of this run as the store holds it (its queued slices committed first):
        slices measured and usable, the usable ones' width and height against their beads'
        targets (mean and RMS error), their fill states, the gap marks."""
        self.commit_pending()
        with self._lock:
            rows = self.db.execute(
                "SELECT s.ok, s.width_mm, s.height_mm, s.fill, b.target_width_mm, "
                "b.target_height_mm FROM slices s LEFT JOIN beads b ON b.run_id = s.run_id "
                "AND b.bead_id = s.bead_id WHERE s.run_id = ? AND s.layer = ?",
                (self.run_id, layer)).fetchall()
            gap_marks = self.db.execute(
                "SELECT COALESCE(SUM(last_idx - first_idx + 1), 0) FROM gaps WHERE run_id = ? "
                "AND layer = ?", (self.run_id, layer)).fetchone()[0]
        ok = [r for r in rows if r["ok"] and r["width_mm"] is not None]

        def error(col: str, target: str) -> dict[str, float | None]:
            e = [r[col] - r[target] for r in ok if r[col] is not None and r[target]]
            if not e:
                return {"mean_mm": None, "rms_mm": None}
            return {"mean_mm": round(sum(e) / len(e), 4),
                    "rms_mm": round(math.sqrt(sum(x * x for x in e) / len(e)), 4)}

        fills: dict[str, int] = {}
        for r in ok:
            fills[r["fill"] or "unknown"] = fills.get(r["fill"] or "unknown", 0) + 1
        return {"run_id": self.run_id, "layer": layer, "slices": len(rows), "ok": len(ok),
                "gap_marks": int(gap_marks), "width_error": error("width_mm", "target_width_mm"),
                "height_error": error("height_mm", "target_height_mm"), "fill": fills}

    def add_gap(self, record: dict[str, Any]) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("INSERT INTO gaps VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (
                self.run_id, record["bead_id"], record["layer"], record["first_index"],
                record["last_index"], record["s_from_mm"], record["s_to_mm"], record["reason"]))

    def add_record(self, record: dict[str, Any], *, defer: bool = False) -> None:
        """A pipeline record (slice or gap; `defer` as `add_slice`: a gap is committed at
        once)."""
        if record["type"] == "slice":
            self.add_slice(record, defer=defer)
        else:
            self.add_gap(record)

    def add_event(self, t: float, kind: str, detail: dict[str, Any] | None = None) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("INSERT INTO events VALUES (?, ?, ?, ?)",
                            (self.run_id, t, kind, json.dumps(detail or {})))

    def add_bead(self, bead_id: int, layer: int, width: float, height: float, flow: float,
                 t_start: float) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("INSERT OR REPLACE INTO beads VALUES (?, ?, ?, ?, ?, ?, ?, NULL)",
                            (self.run_id, bead_id, layer, width, height, flow, t_start))

    def start_job(self, name: str, t: float) -> None:
        """JOB_START: a job row; the layers and beads that follow belong to it."""
        with self._lock, transaction(self.db):
            self._end_open(t)
            cur = self.db.execute("INSERT INTO jobs (run_id, name, t_start) VALUES (?, ?, ?)",
                                  (self.run_id, name, t))
        self.job_id = int(cur.lastrowid)

    def end_job(self, t: float) -> None:
        with self._lock, transaction(self.db):
            self._end_open(t)
        self.job_id = None

    def start_layer(self, layer: int, t: float) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("UPDATE layers SET t_end = ? WHERE run_id = ? AND t_end IS NULL",
                            (t, self.run_id))
            self.db.execute("INSERT INTO layers VALUES (?, ?, ?, ?, NULL)",
                            (self.run_id, self.job_id, layer, t))

    def end_bead(self, bead_id: int, t: float) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("UPDATE beads SET t_end = ? WHERE run_id = ? AND bead_id = ?",
                            (t, self.run_id, bead_id))

    def _end_open(self, t: float) -> None:
        """Close the job and layer still open (in the caller's transaction)."""
        for table in ("jobs", "layers"):
            self.db.execute(f"UPDATE {table} SET t_end = ? WHERE run_id = ? AND t_end IS NULL",
                            (t, self.run_id))

    def add_correction(self, t: float, cause: str, value: float | None, detail: str) -> None:
        with self._lock, transaction(self.db):
            self.db.execute("INSERT INTO corrections VALUES (?, ?, ?, ?, ?)",
                            (self.run_id, t, cause, value, detail))

    def add_fault(self, t: float, code: str, severity: str, message: str, detail: str,
                  action: str, repeats: int = 0) -> None:
        """`t` on the monotonic clock, like every other record (Fault.monotonic)."""
        with self._lock, transaction(self.db):
            self.db.execute("INSERT INTO faults VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            (self.run_id, t, code, severity, message, detail, action, repeats))

    def set_actuator_latency(self, bead_id: int, idx: int, latency_ms: float) -> None:
        """The latency from the slice's frame to the actuator write it caused, known only
        after the write (the slice itself was committed before, or is now)."""
        with self._lock:
            rows = self._commit_pending_locked()
            with transaction(self.db):
                self.db.execute("UPDATE slices SET actuator_latency_ms = ? WHERE run_id = ? AND "
                                "bead_id = ? AND idx = ?", (latency_ms, self.run_id, bead_id, idx))
        self._committed(rows)

    def add_layer_map(self, layer: int, grid: Any) -> None:
        """Layer `layer`'s as-built map (an asbuilt.grid.LayerGrid), replacing one stored."""
        ny, nx = grid.shape
        blob = grid.to_bytes()
        with self._lock, transaction(self.db):
            self.db.execute(
                "INSERT OR REPLACE INTO layer_maps (run_id, layer, x0_mm, y0_mm, cell_mm, nx, "
                "ny, cells_seen, npz) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (self.run_id, int(layer), grid.x0_mm, grid.y0_mm, grid.cell_mm, nx, ny,
                 int((grid.count > 0).sum()), blob))

    def finish(self, state: str = "finished") -> None:
        with self._lock:
            rows = self._commit_pending_locked()
            with transaction(self.db):
                self.db.execute("UPDATE runs SET state = ?, ended = ? WHERE id = ?",
                                (state, time.time(), self.run_id))
        self._committed(rows)
        self.db.close()


def runs(path: str | Path) -> list[dict[str, Any]]:
    """Every run with its slice count, newest first."""
    db = connect(path)
    try:
        return [dict(r) for r in db.execute(
            "SELECT r.id, r.started, r.ended, r.state, r.cell, "
            "(SELECT COUNT(*) FROM slices s WHERE s.run_id = r.id) AS slices, "
            "(SELECT COUNT(*) FROM gaps g WHERE g.run_id = r.id) AS gaps, "
            "(SELECT COUNT(*) FROM faults f WHERE f.run_id = r.id) AS faults "
            "FROM runs r ORDER BY r.id DESC")]
    finally:
        db.close()


def write_laid(path: str | Path, run_id: int, rows: Iterable[dict[str, Any]]) -> int:
    """Replace run `run_id`'s `laid` rows with `rows` (each with every LAID_COLUMNS key but
    run_id), in one transaction; returns how many. A simulated run's truth is known only once
    its process has finished, after the daemon closed its RunStore, so this opens the
    database itself."""
    values = [_laid_values(run_id, i, row) for i, row in enumerate(rows)]
    db = connect(path)
    try:
        if db.execute("SELECT 1 FROM runs WHERE id = ?", (run_id,)).fetchone() is None:
            raise StoreError(f"{path}: no run {run_id} to write what was laid into")
        with transaction(db):
            db.execute("DELETE FROM laid WHERE run_id = ?", (run_id,))
            db.executemany(f"INSERT INTO laid ({', '.join(LAID_COLUMNS)}) VALUES "
                           f"({', '.join('?' * len(LAID_COLUMNS))})", values)
    except sqlite3.IntegrityError as exc:
        raise StoreError(f"{path}: run {run_id}'s laid rows do not fit ({exc}); each "
                         f"(bead_id, s_mm) once") from None
    finally:
        db.close()
    return len(values)


def _laid_values(run_id: int, i: int, row: dict[str, Any]) -> tuple[Any, ...]:
    missing = [c for c in LAID_COLUMNS[1:] if c not in row]
    if missing:
        raise ValueError(f"laid row {i}: missing {', '.join(missing)}; a row needs "
                         f"{', '.join(LAID_COLUMNS[1:])}")
    s = row["s_mm"]
    if not (isinstance(s, (int, float)) and math.isfinite(s) and s >= 0):
        raise ValueError(f"laid row {i}: s_mm {s!r} must be a finite arc length >= 0 (mm)")
    return (run_id, *(row[c] for c in LAID_COLUMNS[1:]))


def laid_rows(path: str | Path, run_id: int) -> list[dict[str, Any]]:
    """Run `run_id`'s laid rows, by bead and arc length (none for a real run)."""
    db = connect(path)
    try:
        return [dict(r) for r in db.execute(
            "SELECT * FROM laid WHERE run_id = ? ORDER BY bead_id, s_mm", (run_id,))]
    finally:
        db.close()


def slice_rows(path: str | Path, run_id: int) -> Iterator[dict[str, Any]]:
    db = connect(path)
    try:
        for r in db.execute("SELECT * FROM slices WHERE run_id = ? ORDER BY t, bead_id, idx",
                            (run_id,)):
            yield dict(r)
    finally:
        db.close()


def layer_map_blobs(path: str | Path, run_id: int) -> dict[int, bytes]:
    """Run `run_id`'s as-built maps, layer -> npz bytes (asbuilt.grid.LayerGrid.from_bytes)."""
    db = connect(path)
    try:
        return {int(r["layer"]): bytes(r["npz"]) for r in db.execute(
            "SELECT layer, npz FROM layer_maps WHERE run_id = ? ORDER BY layer", (run_id,))}
    finally:
        db.close()
