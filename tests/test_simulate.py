"""`cellctl simulate` on the command line; each scenario's outcome is tests/test_scenarios.py's."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.sim.scenarios import SCENARIOS
from cellctl.store import slice_rows


@pytest.mark.xdist_group("cell")
def test_the_open_loop_cell_from_the_command_line(tmp_path: Path, capsys) -> None:
    """`cellctl simulate SCENARIO --open-loop --json --out DIR` end to end (the shortest job,
    speed-ramp): the summary, the database where asked, the report, and feedback off: no
    slice moved the valve. The closed-loop scenarios' outcomes are tests/test_scenarios.py's.
    The fake IRC5 streams EGM too (robot.egm.enabled): the poses came from it. The as-built
    map is on (asbuilt.enabled): its worker fused the frames, the truth went to DIR/truth,
    and `cellctl asbuilt` writes the layer's files."""
    code = main(["simulate", "speed-ramp", "--open-loop", "--json", "--out", str(tmp_path),
                 "--set", "logging.level=error", "--set", "robot.egm.enabled=true",
                 "--set", "asbuilt.enabled=true"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and summary["scenario"] == "speed-ramp" and summary["closed_loop"] is False
    assert summary["slices"] >= 20  # measuring goes on without feedback
    assert summary["egm_poses"] > 1000  # 250 Hz over a job of seconds
    assert (tmp_path / "truth" / "layer-0.npz").exists()
    assert summary["map_vs_truth"]["0"]["planned_covered"] > 0.9  # the map saw the part
    capsys.readouterr()
    assert main(["asbuilt", str(summary["run_id"]), "--db", summary["run_db"],
                 "--out", str(tmp_path / "asbuilt")]) == 0
    assert (tmp_path / "asbuilt" / "layer-0-deviation.png").exists()
    assert Path(summary["run_db"]) == tmp_path / "runs.sqlite"
    assert Path(summary["report"]).is_relative_to(tmp_path) and Path(summary["report"]).exists()
    assert set(summary) >= {"scenario", "closed_loop", "slices", "gaps", "width_rms_error_mm",
                            "height_rms_error_mm", "width_max_abs_error_mm", "faults",
                            "latency_p99_ms", "wall_s", "run_db", "report"}
    rows = list(slice_rows(summary["run_db"], summary["run_id"]))
    assert len(rows) == summary["slices"]
    assert all(r["actuator_latency_ms"] is None for r in rows)  # no slice wrote the valve
    con = sqlite3.connect(summary["run_db"])
    try:
        causes = {c for (c,) in con.execute("SELECT DISTINCT cause FROM corrections")}
    finally:
        con.close()
    assert "slice" not in causes


def test_the_scenarios_are_listed(capsys) -> None:
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("nominal", "flow-drift", "clog", "underfill", "speed-ramp", "robot-disconnect",
                 "camera-dropout", "modbus-timeout"):
        assert name in out and name in SCENARIOS
    assert main(["simulate", "smoke"]) == 2
