"""The operator fault log: catalogue, doc, journal line, repeat folding."""

from __future__ import annotations

import io
import json
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.commands.faults import parse_since
from cellctl.faults import CATALOGUE, Fault, FaultLog, catalogue_markdown, store_listener
from cellctl.log import configure_logging
from cellctl.store import RunStore

DOC = Path(__file__).resolve().parent.parent / "docs" / "faults.md"


def test_doc_is_the_catalogue():
    assert DOC.read_text(encoding="utf-8") == catalogue_markdown(), (
        "docs/faults.md is stale: run .venv/bin/python scripts/gen_faults_doc.py")


def test_every_fault_tells_the_operator_what_to_do():
    for code, spec in CATALOGUE.items():
        assert code.isupper() and spec.message.endswith(".") and len(spec.message) < 100
        assert spec.cause and spec.fix


def test_a_fault_is_one_json_line_with_its_action():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    fault = FaultLog().raise_fault("LINK_STALLED", "nothing for 1 s", "session closed")
    (line,) = stream.getvalue().splitlines()
    record = json.loads(line)
    assert record["event"] == "fault" and record["code"] == "LINK_STALLED"
    assert record["detail"] == "nothing for 1 s" and record["action"] == "session closed"
    assert record["message"] == CATALOGUE["LINK_STALLED"].message == fault.message


def test_repeats_are_counted_not_flooded():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    log = FaultLog(repeat_s=60.0)
    for _ in range(50):
        log.raise_fault("LINK_REFUSED", "from 10.0.0.9", "connection closed")
    assert len(stream.getvalue().splitlines()) == 1
    assert log.counts["LINK_REFUSED"] == 50 and len(log.recent) == 1


def test_unknown_code_is_a_programming_error():
    with pytest.raises(KeyError):
        FaultLog().raise_fault("NO_SUCH", "", "")


# --- listeners, flush, and `cellctl faults` on a real run database ---


def test_listeners_get_every_logged_fault_not_the_folded_ones():
    log, got = FaultLog(repeat_s=60.0), []
    log.subscribe(got.append)
    first = log.raise_fault("LINK_REFUSED", "from 10.0.0.9", "connection closed")
    log.raise_fault("LINK_REFUSED", "from 10.0.0.9", "connection closed")  # folded
    other = log.raise_fault("LINK_LOST", "eof", "waiting")
    assert got == [first, other] and first.monotonic > 0 and first.repeats == 0


def test_a_raising_listener_is_logged_and_the_others_still_get_the_fault():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    log, got = FaultLog(), []

    def broken(fault: Fault) -> None:
        raise OSError("disk full")

    log.subscribe(broken)
    log.subscribe(got.append)
    fault = log.raise_fault("CAMERA_TIMEOUT", "no frame for 1 s", "waiting")
    assert got == [fault]
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    failed = [r for r in lines if r["event"] == "fault listener failed"]
    assert len(failed) == 1 and "disk full" in failed[0]["error"]


def test_unsubscribe_stops_the_listener():
    log, got = FaultLog(), []
    unsubscribe = log.subscribe(got.append)
    unsubscribe()
    log.raise_fault("LINK_LOST", "eof", "waiting")
    assert got == []


def test_flush_emits_the_folded_repeats_once_per_code_and_action():
    log, got = FaultLog(repeat_s=60.0), []
    log.subscribe(got.append)
    for i in range(5):
        log.raise_fault("LINK_REFUSED", f"from 10.0.0.{i}", "connection closed")
    for _ in range(3):
        log.raise_fault("LINK_REFUSED", "from 10.0.0.9", "ignored")  # another action: own key
    log.raise_fault("LINK_LOST", "eof", "waiting")  # nothing folded: no summary
    summaries = log.flush()
    assert {(f.code, f.action, f.repeats) for f in summaries} == {
        ("LINK_REFUSED", "connection closed", 4), ("LINK_REFUSED", "ignored", 2)}
    assert all(f.summary for f in summaries) and got[-2:] == summaries
    refused = next(f for f in summaries if f.action == "connection closed")
    assert "from 10.0.0.4" in refused.detail  # the last folded detail
    assert log.flush() == []  # each count is emitted once
    assert log.counts["LINK_REFUSED"] == 8
    assert log.counts_snapshot() == {"LINK_REFUSED": 8, "LINK_LOST": 1}


def test_a_fault_logged_after_the_window_carries_the_count(monkeypatch):
    clock = [1000.0]
    monkeypatch.setattr("cellctl.faults.time.monotonic", lambda: clock[0])
    log = FaultLog(repeat_s=5.0)
    log.raise_fault("LINK_STALLED", "1 s", "closed")
    for _ in range(3):
        clock[0] += 1.0
        log.raise_fault("LINK_STALLED", "1 s", "closed")
    assert log.flush(due_only=True) == []  # the window (5 s from the logged one) still runs
    clock[0] += 10.0
    after = log.raise_fault("LINK_STALLED", "1 s", "closed")
    assert after.repeats == 3 and list(log.recent)[-1] is after
    assert log.flush() == []  # carried by `after`, not counted twice


def test_store_listener_writes_the_fault_on_the_monotonic_clock(tmp_path: Path):
    store = RunStore(tmp_path / "cell.sqlite", cell="test", settings={})
    log = FaultLog(repeat_s=60.0)
    log.subscribe(store_listener(store))
    fault = log.raise_fault("ACTUATOR_FAILED", "modbus timeout", "safe value tried")
    log.raise_fault("ACTUATOR_FAILED", "modbus timeout", "safe value tried")
    log.flush()
    rows = [dict(r) for r in store.db.execute("SELECT * FROM faults ORDER BY rowid")]
    store.finish()
    assert [(r["code"], r["repeats"]) for r in rows] == [("ACTUATOR_FAILED", 0),
                                                         ("ACTUATOR_FAILED", 1)]
    assert rows[0]["t"] == fault.monotonic and rows[0]["severity"] == "critical"


@pytest.fixture
def cell_db(tmp_path: Path) -> tuple[Path, float]:
    """Run 1 (finished) with three faults 1 h, 10 min and 10 s ago; run 2 (running) with one
    repeated fault 5 s ago; run 3 written before runs knew their clock offset."""
    db = tmp_path / "cell.sqlite"
    now = time.monotonic()
    one = RunStore(db, cell="sim", settings={})
    one.add_fault(now - 3600, "LINK_STALLED", "warning", "stalled.", "no frame 1 s", "closed")
    one.add_fault(now - 600, "CAMERA_FAILED", "critical", "camera.", "usb reset", "stopped")
    one.add_fault(now - 10, "LINK_CLOCK_JUMP", "info", "clock.", "back 2 s", "re-learnt")
    one.finish()
    two = RunStore(db, cell="sim", settings={})
    two.add_fault(now - 5, "LINK_REFUSED", "warning", "refused.", "from 10.0.0.9", "closed", 7)
    old = RunStore(db, cell="sim", settings={})
    old.add_fault(12.5, "LINK_LOST", "warning", "lost.", "eof", "waiting")
    old.db.execute("UPDATE runs SET mono_offset_s = NULL WHERE id = ?", (old.run_id,))
    old.finish()
    two.finish()
    return db, now + one.mono_offset_s  # the wall clock at `now`


def faults_json(db: Path, capsys, *args: str) -> list[dict]:
    assert main(["faults", "--json", "--set", f"store.path={db}", *args]) == 0
    out = capsys.readouterr()
    if "--since" in args:  # run 3 has no clock offset: --since says when it left it out
        assert ("cannot be placed in time" in out.err) == ("--run" not in args or "3" in args)
    return [json.loads(line) for line in out.out.splitlines()]


def test_faults_json_is_every_fault_oldest_last_with_its_wall_clock(cell_db, capsys):
    db, wall_now = cell_db
    rows = faults_json(db, capsys)
    assert [r["code"] for r in rows] == ["LINK_STALLED", "CAMERA_FAILED", "LINK_CLOCK_JUMP",
                                         "LINK_REFUSED", "LINK_LOST"]
    assert set(rows[0]) >= {"time", "run", "code", "severity", "message", "detail", "action",
                            "repeats"}
    when = datetime.fromisoformat(rows[0]["time"])
    assert when.tzinfo is not None and abs(when.timestamp() - (wall_now - 3600)) < 0.01
    assert rows[3]["repeats"] == 7 and rows[3]["run"] == 2
    assert rows[4]["time"] is None and rows[4]["t_monotonic"] == 12.5  # no offset: raw t


def test_faults_filters(cell_db, capsys):
    db, _ = cell_db
    assert [r["code"] for r in faults_json(db, capsys, "--run", "1")] == [
        "LINK_STALLED", "CAMERA_FAILED", "LINK_CLOCK_JUMP"]
    assert [r["code"] for r in faults_json(db, capsys, "--code", "link_refused")] == [
        "LINK_REFUSED"]
    assert [r["code"] for r in faults_json(db, capsys, "--severity", "error")] == [
        "CAMERA_FAILED"]  # error or worse
    assert [r["code"] for r in faults_json(db, capsys, "--severity", "warning", "--run", "1")] == [
        "LINK_STALLED", "CAMERA_FAILED"]


def test_faults_since_a_duration_or_a_time(cell_db, capsys):
    db, wall_now = cell_db
    assert [r["code"] for r in faults_json(db, capsys, "--since", "30m")] == [
        "CAMERA_FAILED", "LINK_CLOCK_JUMP", "LINK_REFUSED"]
    assert [r["code"] for r in faults_json(db, capsys, "--since", "2h", "--run", "1")] == [
        "LINK_STALLED", "CAMERA_FAILED", "LINK_CLOCK_JUMP"]
    assert [r["code"] for r in faults_json(db, capsys, "--since", "1d", "--run", "3")] == []
    absolute = datetime.fromtimestamp(wall_now - 30).strftime("%Y-%m-%dT%H:%M:%S")
    assert [r["code"] for r in faults_json(db, capsys, "--since", absolute)] == [
        "LINK_CLOCK_JUMP", "LINK_REFUSED"]
    spaced = datetime.fromtimestamp(wall_now - 1800).strftime("%Y-%m-%d %H:%M")
    assert [r["code"] for r in faults_json(db, capsys, "--since", spaced)][:1] == [
        "CAMERA_FAILED"]


def test_since_forms():
    assert parse_since("10m", now=1000.0) == 400.0
    assert parse_since("2h", now=10000.0) == 2800.0
    assert parse_since("1d", now=100000.0) == 13600.0
    assert parse_since("30s", now=100.0) == 70.0
    assert parse_since("2026-12-14 05:00") == datetime(2026, 12, 14, 5, 0).timestamp()
    assert parse_since("2026-12-14T05:00:00") == datetime(2026, 12, 14, 5, 0).timestamp()
    assert parse_since("2026-12-14T05:00:00+00:00") == datetime(
        2026, 12, 14, 5, tzinfo=UTC).timestamp()


@pytest.mark.parametrize("value", ["yesterday", "10x", "-5m", "2026-13-01"])
def test_a_bad_since_is_exit_2_naming_the_value_and_the_forms(cell_db, capsys, value):
    db, _ = cell_db
    assert main(["faults", f"--since={value}", "--set", f"store.path={db}"]) == 2
    err = capsys.readouterr().err
    assert repr(value) in err and '"10m"' in err and "2026-12-14 05:00" in err


def test_bad_filters_are_exit_2(cell_db, capsys):
    db, _ = cell_db
    assert main(["faults", "--run", "9", "--set", f"store.path={db}"]) == 2
    assert "no run 9" in capsys.readouterr().err
    assert main(["faults", "--severity", "loud", "--set", f"store.path={db}"]) == 2
    assert "info, warning, error, critical" in capsys.readouterr().err
    assert main(["faults", "--code", "NOPE", "--set", f"store.path={db}"]) == 2
    assert "LINK_STALLED" in capsys.readouterr().err


def test_the_table_shows_detail_action_and_repeats(cell_db, capsys):
    db, wall_now = cell_db
    assert main(["faults", "--set", f"store.path={db}"]) == 0
    out = capsys.readouterr().out
    assert time.strftime("%Y-%m-%d %H:%M", time.localtime(wall_now - 5)) in out
    assert "    detail: from 10.0.0.9" in out and "    action: closed" in out
    assert "(×7 repeats)" in out and "12.500 monotonic" in out
    assert out.count("repeats)") == 1


def test_a_missing_database_is_exit_2_with_the_path_and_not_created(tmp_path: Path, capsys):
    db = tmp_path / "nowhere" / "cell.sqlite"
    assert main(["faults", "--set", f"store.path={db}"]) == 2
    err = capsys.readouterr().err
    assert str(db) in err and "store.path" in err and not db.exists()
