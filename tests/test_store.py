"""The run store: every reported slice survives kill -9, the database stays whole, and a
restart starts a new run and marks the interrupted one."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.store import RunStore, StoreError, connect, laid_rows, runs, slice_rows, write_laid
from cellctl.store.db import MIGRATIONS

WRITER = """
import sys, time
from cellctl.store import RunStore
store = RunStore(sys.argv[1], cell="test", settings={})
i = 0
while True:
    store.add_slice({"type": "slice", "bead_id": 1 + i // 1000, "layer": 0, "index": i % 1000,
                     "s_mm": 2.5 * (i % 1000), "t": time.monotonic(), "ok": True,
                     "width_mm": 6.0, "height_mm": 2.0, "area_mm2": 8.0})
    print(i, flush=True)  # reported only once committed
    i += 1
"""


def record(i: int) -> dict:
    return {"type": "slice", "bead_id": 1, "layer": 0, "index": i, "s_mm": 2.5 * i,
            "t": float(i), "x_mm": 0.0, "y_mm": 2.5 * i, "z_mm": 2.0, "ok": True,
            "width_mm": 6.0, "height_mm": 2.0, "area_mm2": 8.0, "centre_mm": 0.0,
            "fill": "single", "latency_ms": 0.5}


@pytest.mark.parametrize("after_s", [0.05, 0.2, 0.6])
def test_kill_9_loses_no_reported_slice_and_the_database_stays_whole(tmp_path: Path,
                                                                     after_s: float) -> None:
    db = tmp_path / "runs.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], stdout=subprocess.PIPE,
                            text=True)
    reported = -1
    deadline = time.monotonic() + after_s
    try:
        while time.monotonic() < deadline or reported < 0:
            line = proc.stdout.readline()
            if not line:
                break
            reported = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert reported >= 0
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    stored = con.execute("SELECT COUNT(*) FROM slices").fetchone()[0]
    con.close()
    assert stored >= reported + 1  # every reported slice; at most the one in flight more
    store = RunStore(db, cell="test", settings={})  # the restarted daemon
    assert store.interrupted == [1] and store.run_id == 2
    store.finish()
    states = {r["id"]: r["state"] for r in runs(db)}
    assert states == {1: "interrupted", 2: "finished"}


def test_runs_and_csv_export(tmp_path: Path, capsys) -> None:
    db = tmp_path / "cell.sqlite"
    store = RunStore(db, cell="sim-cell", settings={"x": 1})
    for i in range(5):
        store.add_slice(record(i))
    store.add_gap({"bead_id": 1, "layer": 0, "first_index": 5, "last_index": 6,
                   "s_from_mm": 12.5, "s_to_mm": 15.0, "reason": "no_frame"})
    store.finish()
    assert main(["runs", "--json", "--set", f"store.path={db}"]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert (row["id"], row["slices"], row["gaps"], row["state"]) == (1, 5, 1, "finished")
    out = tmp_path / "run1.csv"
    assert main(["export", "1", "--csv", "--out", str(out), "--set", f"store.path={db}"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [float(r["s_mm"]) for r in rows] == [0.0, 2.5, 5.0, 7.5, 10.0]
    assert {"run_id", "bead_id", "layer", "s_mm", "t", "x_mm", "y_mm", "z_mm", "width_mm",
            "height_mm", "area_mm2", "centre_mm", "fill", "ok", "flow_cmd",
            "latency_ms"} <= set(rows[0])
    assert main(["export", "7", "--csv", "--set", f"store.path={db}"]) == 2
    assert "no run 7" in capsys.readouterr().err


def test_a_file_that_is_not_a_database_is_refused_with_what_to_do(tmp_path: Path) -> None:
    bad = tmp_path / "junk.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="move it aside"):
        connect(bad)


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "new.sqlite"
    con = sqlite3.connect(db)
    con.execute("PRAGMA user_version=99")
    con.close()
    with pytest.raises(StoreError, match="newer than this cellctl"):
        connect(db)


def test_jobs_layers_and_beads_are_opened_and_closed(tmp_path) -> None:
    store = RunStore(tmp_path / "r.sqlite", cell="c", settings={})
    store.start_job("part", 1.0)
    store.start_layer(0, 1.1)
    store.add_bead(10, 0, 6.0, 2.0, 2.0, 1.2)
    store.end_bead(10, 3.0)
    store.start_layer(1, 3.5)  # ends layer 0
    store.end_job(6.0)  # ends layer 1 and the job
    db = store.db
    db.row_factory = None  # plain tuples
    assert db.execute("SELECT name, t_start, t_end FROM jobs").fetchall() == [("part", 1.0, 6.0)]
    assert db.execute("SELECT layer, t_start, t_end FROM layers ORDER BY layer").fetchall() == [
        (0, 1.1, 3.5), (1, 3.5, 6.0)]
    assert db.execute("SELECT t_end FROM beads").fetchall() == [(3.0,)]
    assert db.execute("SELECT COUNT(DISTINCT job_id) FROM layers").fetchone()[0] == 1
    store.finish()


def test_a_deferred_slice_is_committed_before_anything_that_refers_to_it(tmp_path) -> None:
    """The daemon queues a slice (defer) so its commit overlaps the actuator write, and
    commits before the next frame; a latency stamped first (a step that had nothing to
    write finishes at once) commits the slice first, so it is never lost."""
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="test", settings={})
    other = sqlite3.connect(db)
    try:
        def stored() -> list[tuple]:
            return other.execute("SELECT idx, actuator_latency_ms FROM slices ORDER BY idx").fetchall()

        store.add_slice(record(0), defer=True)
        assert stored() == []  # queued, not yet in the database
        store.commit_pending()
        assert stored() == [(0, None)]
        store.add_slice(record(1), defer=True)
        store.set_actuator_latency(1, 1, 2.5)
        assert stored() == [(0, None), (1, 2.5)]
        store.add_slice(record(2), defer=True)
        store.finish()  # the last queued slice goes in with the run's end
        assert stored()[-1] == (2, None) and store.slices == 3
    finally:
        other.close()


def laid_row(bead: int, s: float, width: float = 6.0) -> dict:
    return {"bead_id": bead, "layer": bead // 10, "s_mm": s, "width_mm": width,
            "height_mm": 2.0, "area_mm2": 8.0}


def test_laid_rows_round_trip_and_a_rewrite_replaces_them(tmp_path) -> None:
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="sim", settings={})
    store.finish()
    other = RunStore(db, cell="sim", settings={})  # a second run: its rows stay apart
    other.finish()
    rows = [laid_row(10, 0.5 * i, 6.0 + 0.01 * i) for i in range(5)] + [laid_row(21, 0.0)]
    assert write_laid(db, store.run_id, reversed(rows)) == 6
    assert write_laid(db, other.run_id, [laid_row(10, 0.0, 9.0)]) == 1
    got = laid_rows(db, store.run_id)
    assert got == [{"run_id": store.run_id, **r} for r in rows]  # by bead, then s
    assert write_laid(db, store.run_id, rows[:2]) == 2  # replaces, never appends
    assert [r["s_mm"] for r in laid_rows(db, store.run_id)] == [0.0, 0.5]
    assert [r["width_mm"] for r in laid_rows(db, other.run_id)] == [9.0]
    assert laid_rows(db, 99) == []


def test_laid_rows_that_do_not_fit_are_refused_and_nothing_written(tmp_path) -> None:
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="sim", settings={})
    store.finish()
    with pytest.raises(StoreError, match="no run 5"):
        write_laid(db, 5, [laid_row(10, 0.0)])
    with pytest.raises(ValueError, match=r"laid row 1: missing height_mm"):
        write_laid(db, store.run_id, [laid_row(10, 0.0), {"bead_id": 10, "layer": 1,
                                                          "s_mm": 0.5, "width_mm": 6.0,
                                                          "area_mm2": 8.0}])
    with pytest.raises(ValueError, match=r"s_mm -1.0 must be a finite arc length >= 0"):
        write_laid(db, store.run_id, [laid_row(10, -1.0)])
    write_laid(db, store.run_id, [laid_row(10, 0.0)])
    with pytest.raises(StoreError, match=r"each \(bead_id, s_mm\) once"):
        write_laid(db, store.run_id, [laid_row(11, 0.0), laid_row(11, 0.0)])
    assert [r["bead_id"] for r in laid_rows(db, store.run_id)] == [10]  # rolled back


def test_a_version_3_database_is_migrated_and_keeps_its_runs(tmp_path) -> None:
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db, isolation_level=None)
    for v in range(3):  # the schema as cellctl wrote it before `laid`
        con.executescript("BEGIN;" + MIGRATIONS[v] + f"; PRAGMA user_version={v + 1}; COMMIT;")
    con.execute("INSERT INTO runs (started, state, cell, settings) VALUES "
                "(1.0, 'finished', 'old', '{}')")
    con.execute("INSERT INTO slices (run_id, bead_id, layer, idx, s_mm, t, ok) VALUES "
                "(1, 10, 0, 0, 0.0, 5.0, 1)")
    con.close()
    with pytest.raises(sqlite3.OperationalError, match="no such table: laid"):
        sqlite3.connect(db).execute("SELECT * FROM laid")
    assert laid_rows(db, 1) == []  # opened, brought up to date
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA user_version").fetchone()[0] == len(MIGRATIONS) == 5
    assert con.execute("SELECT COUNT(*) FROM slices").fetchone()[0] == 1
    con.close()
    assert write_laid(db, 1, [laid_row(10, 0.0)]) == 1
    assert [(r["id"], r["slices"]) for r in runs(db)] == [(1, 1)]


def test_a_batch_of_slices_lands_whole_or_not_at_all(tmp_path) -> None:
    """The connection is in autocommit mode, where `with db:` opens no transaction: a batch
    whose second row failed kept its first. The store's writes are transactions now."""
    store = RunStore(tmp_path / "runs.sqlite", cell="test", settings={})
    store.add_slice(record(0), defer=True)
    store.add_slice({**record(1), "t": None}, defer=True)  # t is NOT NULL: the batch fails
    with pytest.raises(sqlite3.IntegrityError):
        store.commit_pending()
    db = connect(tmp_path / "runs.sqlite")
    assert db.execute("SELECT COUNT(*) FROM slices").fetchone()[0] == 0
    db.close()
    store._pending = [p for p in store._pending if p["t"] is not None]
    store.commit_pending()  # the store is still usable
    store.finish()
    assert [r["idx"] for r in slice_rows(tmp_path / "runs.sqlite", store.run_id)] == [0]


@pytest.mark.timeout(30)
def test_what_is_told_of_a_commit_may_raise_a_fault_the_store_itself_records(tmp_path) -> None:
    """`on_commit` (the MQTT publisher) runs outside the store's lock: a fault it raises
    (MQTT_DROPPED) is written to the same store by its listener. Under the lock this hung."""
    from cellctl.faults import FaultLog, store_listener

    store = RunStore(tmp_path / "cell.sqlite", cell="t", settings={})
    faults = FaultLog()
    faults.subscribe(store_listener(store))
    told: list[int] = []

    def on_commit(rows: list[dict]) -> None:
        told.extend(r["idx"] for r in rows)
        faults.raise_fault("MQTT_DROPPED", "a test", "the oldest queued message was dropped")

    store.on_commit = on_commit
    store.add_slice(record(0))
    store.add_slice(record(1), defer=True)
    store.add_slice(record(2), defer=True)
    store.commit_pending()
    store.add_slice(record(3), defer=True)
    store.finish()
    assert told == [0, 1, 2, 3]
    con = sqlite3.connect(tmp_path / "cell.sqlite")
    assert con.execute("SELECT COUNT(*) FROM faults WHERE code = 'MQTT_DROPPED'").fetchone()[0] >= 1
    con.close()
