"""`cellctl simulate` on the command line; each scenario's outcome is tests/test_scenarios.py's."""

from __future__ import annotations

import json
from pathlib import Path

from cellctl.cli import main
from cellctl.sim.cell import SCENARIOS
from cellctl.store import slice_rows


def test_a_valve_that_stops_answering_is_a_fault_and_the_cell_carries_on(tmp_path: Path,
                                                                          capsys) -> None:
    code = main(["simulate", "modbus-timeout", "--json", "--out", str(tmp_path),
                 "--set", "logging.level=error"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and summary["scenario"] == "modbus-timeout"
    assert summary["faults"].get("ACTUATOR_FAILED", 0) >= 1
    assert summary["slices"] >= 200  # measuring went on
    assert Path(summary["run_db"]) == tmp_path / "runs.sqlite"
    assert set(summary) >= {"scenario", "closed_loop", "slices", "gaps", "width_rms_error_mm",
                            "height_rms_error_mm", "width_max_abs_error_mm", "faults",
                            "latency_p99_ms", "wall_s", "run_db", "report"}
    # each slice that corrected the flow carries its latency from frame to actuator write
    rows = list(slice_rows(summary["run_db"], summary["run_id"]))
    stamped = [r["actuator_latency_ms"] for r in rows if r["actuator_latency_ms"] is not None]
    assert len(stamped) > 50 and all(x > 0 for x in stamped)
    assert summary["latency_p99_ms"] > 0


def test_the_scenarios_are_listed(capsys) -> None:
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("nominal", "flow-drift", "clog", "underfill", "speed-ramp", "robot-disconnect",
                 "camera-dropout", "modbus-timeout"):
        assert name in out and name in SCENARIOS
    assert main(["simulate", "smoke"]) == 2
