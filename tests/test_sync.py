"""`cellctl sync` (plant/fleet.py) into a real PostgreSQL (tests/postgres.py: a throwaway
cluster): everything arrives, a second sync sends nothing, a sync cut off resumes, a run that
goes on is picked up where it was, and two cells stay apart."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from postgres import Postgres, available

from cellctl.cli import main
from cellctl.store import RunStore

pytestmark = pytest.mark.skipif(not available(), reason="PostgreSQL is not installed "
                                "(scripts/system-deps.sh installs it)")
psycopg = pytest.importorskip("psycopg")


@pytest.fixture(scope="module")
def cluster():
    pg = Postgres()
    pg.start()
    yield pg
    pg.stop()


@pytest.fixture
def dsn(cluster: Postgres, request) -> str:
    """A database of its own for each test."""
    name = "t_" + request.node.name.lower().replace("[", "_").replace("]", "")[:50]
    with psycopg.connect(cluster.dsn, autocommit=True) as c:
        c.execute(f'DROP DATABASE IF EXISTS "{name}"')
        c.execute(f'CREATE DATABASE "{name}"')
    return cluster.dsn.rsplit("/", 1)[0] + "/" + name


def slice_record(bead: int, layer: int, i: int, t: float) -> dict:
    return {"type": "slice", "bead_id": bead, "layer": layer, "index": i, "s_mm": 2.5 * i,
            "t": t, "x_mm": 0.0, "y_mm": 2.5 * i, "z_mm": 2.0, "ok": i % 7 != 0,
            "width_mm": 6.0 + 0.01 * i, "height_mm": 2.0, "area_mm2": 8.0, "centre_mm": 0.0,
            "fill": "normal", "latency_ms": 0.5, "reason": None}


def make_run(path: Path, cell: str = "cell-a", beads: int = 10, per_bead: int = 21,
             finish: bool = True) -> RunStore:
    store = RunStore(path, cell=cell, settings={"cell": {"name": cell}})
    t = 100.0
    for b in range(beads):
        store.add_bead(b, b // 5, 6.0, 2.0, 1.0, t)
        for i in range(per_bead):
            store.add_slice(slice_record(b, b // 5, i, t), defer=True)
            t += 0.1
        store.commit_pending()
        store.end_bead(b, t)
        store.add_correction(t, "fill", 1.02, f"bead {b}")
    store.add_fault(t, "CAPTURE_GAP", "warning", "Part of a bead was not measured.", "d", "a")
    if finish:
        store.finish()
    return store


def sync(db: Path, dsn: str, capsys, *extra: str) -> dict:
    assert main(["sync", "--db", str(db), "--postgres", dsn, "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def count(dsn: str, table: str) -> int:
    with psycopg.connect(dsn) as c:
        return c.execute(f"SELECT COUNT(*) FROM cellctl_{table}").fetchone()[0]


def test_a_run_arrives_whole_and_a_second_sync_sends_nothing(tmp_path, dsn, capsys) -> None:
    db = tmp_path / "cell.sqlite"
    make_run(db)
    first = sync(db, dsn, capsys)
    assert (first["runs"], first["beads"], first["slices"], first["corrections"],
            first["faults"]) == (1, 10, 210, 10, 1)
    assert first["hypertables"] is False  # no TimescaleDB here: plain tables, time-indexed
    second = sync(db, dsn, capsys)
    assert second["sent"] == 0
    assert count(dsn, "slices") == 210
    with psycopg.connect(dsn) as c:
        ok, width, t0 = c.execute("SELECT ok, width_mm, time FROM cellctl_slices WHERE "
                                  "bead_id = 1 AND idx = 3").fetchone()
        state, = c.execute("SELECT state FROM cellctl_runs").fetchone()
    assert ok is True and width == pytest.approx(6.03) and state == "finished"
    assert t0.tzinfo is not None  # wall-clock, with its zone


def test_a_run_still_going_is_picked_up_where_the_last_sync_left_it(tmp_path, dsn,
                                                                     capsys) -> None:
    db = tmp_path / "cell.sqlite"
    store = make_run(db, beads=5, finish=False)
    assert sync(db, dsn, capsys)["slices"] == 105
    store.add_bead(99, 1, 6.0, 2.0, 1.0, 500.0)
    for i in range(4):
        store.add_slice(slice_record(99, 1, i, 500.0 + i))
    store.finish()
    again = sync(db, dsn, capsys)
    # the new slices, the new bead, and the run now finished: nothing sent twice
    assert (again["slices"], again["beads"], again["runs"]) == (4, 1, 1)
    assert count(dsn, "slices") == 109


def test_a_sync_cut_off_resumes_after_its_last_committed_batch(tmp_path, dsn, capsys,
                                                                monkeypatch) -> None:
    import cellctl.plant.fleet as fleet

    db = tmp_path / "cell.sqlite"
    make_run(db)
    monkeypatch.setattr(fleet, "BATCH", 50)
    real = fleet._batches

    def cut(src, cell, table, after):  # the network goes after the third batch of slices
        for n, rows in enumerate(real(src, cell, table, after)):
            if table == "slices" and n == 3:
                raise psycopg.OperationalError("connection lost (test)")
            yield rows

    monkeypatch.setattr(fleet, "_batches", cut)
    assert main(["sync", "--db", str(db), "--postgres", dsn]) == 1
    assert "next sync goes on from there" in capsys.readouterr().err
    assert count(dsn, "slices") == 150
    monkeypatch.setattr(fleet, "_batches", real)
    assert sync(db, dsn, capsys)["slices"] == 60  # the rest, and only the rest
    assert count(dsn, "slices") == 210


def test_two_cells_stay_apart(tmp_path, dsn, capsys) -> None:
    make_run(tmp_path / "a.sqlite", cell="cell-a", beads=2)
    make_run(tmp_path / "b.sqlite", cell="cell-b", beads=3)
    sync(tmp_path / "a.sqlite", dsn, capsys)
    assert sync(tmp_path / "b.sqlite", dsn, capsys)["slices"] == 63
    with psycopg.connect(dsn) as c:
        per = dict(c.execute("SELECT cell, COUNT(*) FROM cellctl_slices GROUP BY cell"))
    assert per == {"cell-a": 42, "cell-b": 63}


def test_bad_inputs_are_named(tmp_path, capsys) -> None:
    assert main(["sync", "--db", str(tmp_path / "none.sqlite")]) == 2
    assert "--postgres DSN or fleet.postgres" in capsys.readouterr().err
    assert main(["sync", "--db", str(tmp_path / "none.sqlite"), "--postgres",
                 "postgresql://u@127.0.0.1:1/x"]) == 1
    assert "no run database there" in capsys.readouterr().err
    db = tmp_path / "cell.sqlite"
    make_run(db, beads=1)
    assert main(["sync", "--db", str(db), "--postgres",
                 "postgresql://u:secret@127.0.0.1:1/x"]) == 1
    err = capsys.readouterr().err
    assert "PostgreSQL postgresql://u:***@127.0.0.1:1/x" in err and "secret" not in err
