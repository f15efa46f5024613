"""`cellctl export RUN --csv | --parquet`: the same slices both ways; Parquet keeps the types
and says which run it came from."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cellctl.cli import main
from cellctl.commands.runs import BOOL_COLUMNS, FLOAT_COLUMNS, INT_COLUMNS, STRING_COLUMNS
from cellctl.store import RunStore
from cellctl.store.db import SLICE_COLUMNS


def record(i: int) -> dict:
    return {"type": "slice", "bead_id": 1 + i // 4, "layer": i // 4, "index": i % 4,
            "s_mm": 2.5 * (i % 4), "t": 100.0 + 0.1 * i, "x_mm": 1.0 * i, "y_mm": 2.5 * i,
            "z_mm": 2.0, "ok": i != 2, "width_mm": 6.0 + 0.01 * i, "height_mm": 2.0,
            "area_mm2": 8.0, "centre_mm": -0.1, "fill": "normal" if i != 2 else None,
            "reason": None if i != 2 else "no_points", "latency_ms": 0.5, "speed_mm_s": 20.0,
            "behind_mm": 30.0, "top_z_mm": 0.0, "turn_deg": 0.0, "frame": 10 + i,
            "flow_cmd": 2.5}


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "cell.sqlite"
    store = RunStore(path, cell="cell-7", settings={"profiler": {"method": "fit"}}, note="trial")
    for i in range(6):
        store.add_slice(record(i))
    store.set_actuator_latency(2, 1, 3.25)  # slice 5
    store.finish()
    return path


def export(db: Path, out: Path, *how: str) -> int:
    return main(["export", "1", *how, "--out", str(out), "--set", f"store.path={db}"])


def test_every_slice_column_has_a_parquet_type() -> None:
    typed = INT_COLUMNS + STRING_COLUMNS + BOOL_COLUMNS + FLOAT_COLUMNS
    assert sorted(typed) == sorted(SLICE_COLUMNS)


def test_parquet_and_csv_hold_the_same_slices_parquet_typed(db: Path, tmp_path: Path) -> None:
    assert export(db, tmp_path / "r.parquet", "--parquet") == 0
    assert export(db, tmp_path / "r.csv", "--csv") == 0
    table = pq.read_table(tmp_path / "r.parquet")
    rows = list(csv.DictReader((tmp_path / "r.csv").open(encoding="utf-8")))

    assert table.column_names == list(SLICE_COLUMNS) and table.num_rows == len(rows) == 6
    for c in INT_COLUMNS:
        assert table.schema.field(c).type == pa.int64()
    for c in FLOAT_COLUMNS:
        assert table.schema.field(c).type == pa.float64()
    for c in STRING_COLUMNS:
        assert table.schema.field(c).type == pa.string()
    assert table.schema.field("ok").type == pa.bool_()

    parquet = table.to_pylist()
    for p, c in zip(parquet, rows, strict=True):
        for col in SLICE_COLUMNS:
            value, text = p[col], c[col]
            if value is None:
                assert text == "", col
            elif col == "ok":
                assert value == bool(int(text))
            elif col in FLOAT_COLUMNS:
                assert math.isclose(value, float(text)), col
            elif col in INT_COLUMNS:
                assert value == int(text), col
            else:
                assert value == text, col
    assert [p["ok"] for p in parquet] == [True, True, False, True, True, True]
    assert parquet[2]["fill"] is None and parquet[2]["reason"] == "no_points"
    assert parquet[5]["actuator_latency_ms"] == 3.25 and parquet[0]["actuator_latency_ms"] is None


def test_parquet_metadata_names_the_run(db: Path, tmp_path: Path) -> None:
    assert export(db, tmp_path / "r.parquet", "--parquet") == 0
    meta = {k.decode(): v.decode() for k, v in
            pq.read_schema(tmp_path / "r.parquet").metadata.items()}
    assert meta["run_id"] == "1" and meta["cell"] == "cell-7" and meta["state"] == "finished"
    assert meta["started"][:4].isdigit() and "T" in meta["started"]  # ISO 8601
    assert float(meta["started_s"]) > 1e9 and float(meta["mono_offset_s"]) != 0.0
    assert json.loads(meta["settings"]) == {"profiler": {"method": "fit"}}
    assert meta["note"] == "trial"


def test_parquet_needs_out(db: Path, capsys) -> None:
    assert main(["export", "1", "--parquet", "--set", f"store.path={db}"]) == 2
    assert "--parquet needs --out FILE" in capsys.readouterr().err


def test_csv_and_parquet_exclude_each_other_and_one_is_required(db: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["export", "1", "--csv", "--parquet", "--set", f"store.path={db}"])
    assert exit_.value.code == 2 and "not allowed with" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["export", "1", "--set", f"store.path={db}"])
    assert exit_.value.code == 2 and "--csv --parquet" in capsys.readouterr().err


@pytest.mark.parametrize("how", ["--csv", "--parquet"])
def test_an_unknown_run_is_exit_2_and_writes_nothing(db: Path, tmp_path: Path, capsys,
                                                     how: str) -> None:
    out = tmp_path / "r.out"
    assert main(["export", "9", how, "--out", str(out), "--set", f"store.path={db}"]) == 2
    assert "no run 9" in capsys.readouterr().err and not out.exists()


def test_an_empty_run_is_a_parquet_file_with_the_schema(tmp_path: Path) -> None:
    path = tmp_path / "cell.sqlite"
    RunStore(path, cell="c", settings={}).finish()
    out = tmp_path / "empty.parquet"
    assert export(path, out, "--parquet") == 0
    table = pq.read_table(out)
    assert table.num_rows == 0 and table.schema.field("ok").type == pa.bool_()
    assert not list(tmp_path.glob("*.part"))
