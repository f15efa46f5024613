"""Whole-daemon scenario tests from files, as Klipper keeps its: each `tests/scenarios/*.yaml`
names a scenario of the simulated cell (`cellctl simulate`) and what must come of it: the
faults raised, the safe value reaching the valve, no mark lost, the store holding it all, the
beads as laid within bounds. Each runs the job in real time (~25 s), all of them on one
xdist worker (group "cell": one simulated cell at a time), beside the rest of the suite.

`busy_cpus: N` runs the scenario while N CPUs are kept busy (tests/cpu_hog.py): the cell must
hold its expectations on a busy machine, and start and finish there.

Expectation keys (all optional):
- `marks`: slices + gap marks, exactly (no mark unaccounted for);
- `min_slices`, `min_gap_marks`;
- `width_rms_max_mm`, `width_rms_min_mm`, `height_rms_max_mm`: the beads as the process laid
  them, against the job's targets; `width_rms_settled_max_mm`: the same leaving out the
  second after each edge of a disturbance (a clog's onset and clearing);
- `width_start_max_mm` / `width_end_max_mm`: mean |laid width - target| over each bead's first
  / last bead width (issue 14: the flow's start and stop);
- `faults`: {code: at least this many}; `faults_absent`: codes that must not be raised;
- `corrections`: causes the store's corrections table must hold; `corrections_absent`;
- `safe_while_laying_min_s` / `_max_s`: how long the valve (the device, not the daemon's
  belief) held the safe value while a bead was being laid;
- `fill_under_beads_min`: beads whose slices are mostly `under` against their neighbour.
"""

from __future__ import annotations

import asyncio
import sqlite3
from collections import Counter
from pathlib import Path

import pytest
import yaml
from cpu_hog import cpu_hog

from cellctl.config import load_settings
from cellctl.sim.cell import CellResult, simulate
from cellctl.sim.scenarios import SCENARIOS
from cellctl.store import runs

pytestmark = pytest.mark.xdist_group("cell")

TOP = {"scenario", "set", "open_loop", "busy_cpus", "expect"}
FILES = sorted((Path(__file__).parent / "scenarios").glob("*.yaml"))
KNOWN = {"marks", "min_slices", "min_gap_marks", "width_rms_max_mm", "width_rms_min_mm",
         "height_rms_max_mm", "width_rms_settled_max_mm", "width_start_max_mm",
         "width_end_max_mm", "faults", "faults_absent",
         "corrections", "corrections_absent",
         "safe_while_laying_min_s", "safe_while_laying_max_s", "fill_under_beads_min"}


def _load(path: Path) -> dict:
    spec = yaml.safe_load(path.read_text())
    assert spec["scenario"] in SCENARIOS, f"{path.name}: unknown scenario {spec['scenario']!r}"
    unknown = set(spec.get("expect", {})) - KNOWN
    assert not unknown, f"{path.name}: unknown expectations {sorted(unknown)}; known: {sorted(KNOWN)}"
    top = set(spec) - TOP
    assert not top, f"{path.name}: unknown keys {sorted(top)}; known: {sorted(TOP)}"
    return spec


def test_every_scenario_has_a_file() -> None:
    covered = {_load(p)["scenario"] for p in FILES}
    assert covered == set(SCENARIOS), f"scenarios without a file: {set(SCENARIOS) - covered}"


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_scenario(path: Path, tmp_path: Path) -> None:
    spec = _load(path)
    settings = load_settings(None, ["logging.level=error", *spec.get("set", [])])
    db = tmp_path / "runs.sqlite"
    with cpu_hog(spec.get("busy_cpus", 0)):
        result = asyncio.run(simulate(settings, spec["scenario"],
                                      closed_loop=not spec.get("open_loop", False), db_path=db))
    _check(spec["expect"], result, db)


def _unaccounted(db: Path) -> dict[int, list[int]]:
    """Per bead, the mark indices neither a slice nor a gap holds (for the failure message)."""
    con = sqlite3.connect(db)
    try:
        seen: dict[int, set[int]] = {}
        for bead, idx in con.execute("SELECT bead_id, idx FROM slices"):
            seen.setdefault(bead, set()).add(idx)
        for bead, first, last in con.execute("SELECT bead_id, first_idx, last_idx FROM gaps"):
            seen.setdefault(bead, set()).update(range(first, last + 1))
        top = max((max(v) for v in seen.values() if v), default=0)
        return {b: sorted(set(range(top + 1)) - v) for b, v in sorted(seen.items())
                if set(range(top + 1)) - v}
    finally:
        con.close()


def _check(expect: dict, r: CellResult, db: Path) -> None:
    summary = r.summary()
    if "marks" in expect:
        assert r.slices + r.gaps == expect["marks"], (_unaccounted(db), summary)
    assert r.slices >= expect.get("min_slices", 1), summary
    assert r.gaps >= expect.get("min_gap_marks", 0), summary
    if "width_rms_max_mm" in expect:
        assert r.width_rms_error_mm <= expect["width_rms_max_mm"], summary
    if "width_rms_min_mm" in expect:
        assert r.width_rms_error_mm >= expect["width_rms_min_mm"], summary
    if "width_rms_settled_max_mm" in expect:
        assert r.width_rms_settled_mm <= expect["width_rms_settled_max_mm"], summary
    if "width_start_max_mm" in expect:
        assert r.width_start_error_mm <= expect["width_start_max_mm"], summary
    if "width_end_max_mm" in expect:
        assert r.width_end_error_mm <= expect["width_end_max_mm"], summary
    if "height_rms_max_mm" in expect:
        assert r.height_rms_error_mm <= expect["height_rms_max_mm"], summary
    for code, n in expect.get("faults", {}).items():
        assert r.faults.get(code, 0) >= n, f"{code}: {summary}"
    for code in expect.get("faults_absent", []):
        assert code not in r.faults, f"{code}: {summary}"
    if "safe_while_laying_min_s" in expect:
        assert r.safe_while_laying_s >= expect["safe_while_laying_min_s"], summary
    if "safe_while_laying_max_s" in expect:
        assert r.safe_while_laying_s <= expect["safe_while_laying_max_s"], summary

    # the store holds what the run reported: every slice, the faults, the corrections
    (run,) = runs(db)
    assert run["state"] == "finished" and run["slices"] == r.slices, (run, summary)
    con = sqlite3.connect(db)
    try:
        stored_faults = {c for (c,) in con.execute("SELECT DISTINCT code FROM faults")}
        assert set(r.faults) <= stored_faults, (set(r.faults) - stored_faults, summary)
        causes = {c for (c,) in con.execute("SELECT DISTINCT cause FROM corrections")}
        for cause in expect.get("corrections", []):
            assert cause in causes, (cause, causes)
        for cause in expect.get("corrections_absent", []):
            # the stored details say which bead, at what pitch and against which reference
            assert cause not in causes, (cause, [d for (d,) in con.execute(
                "SELECT detail FROM corrections WHERE cause = ? LIMIT 12", (cause,))], summary)
        assert con.execute("SELECT COUNT(*) FROM slices WHERE flow_cmd IS NULL").fetchone()[0] == 0
        # each slice that corrected the flow carries its latency from frame to actuator write
        stamped = [x for (x,) in con.execute(
            "SELECT actuator_latency_ms FROM slices WHERE actuator_latency_ms IS NOT NULL")]
        assert len(stamped) > 10 and min(stamped) > 0, stamped[:5]
        # the job's structure as the robot announced it: one job, its layers, beads that ended
        assert con.execute("SELECT COUNT(*) FROM jobs WHERE t_end > t_start").fetchone()[0] == 1
        layers = {n for (n,) in con.execute("SELECT layer FROM layers WHERE t_end > t_start")}
        assert layers == {n for (n,) in con.execute("SELECT DISTINCT layer FROM slices")}
        assert con.execute("SELECT COUNT(*) FROM beads WHERE t_end IS NULL").fetchone()[0] == 0
        if "fill_under_beads_min" in expect:
            fills: dict[int, Counter] = {}
            for bead, fill in con.execute("SELECT bead_id, fill FROM slices WHERE ok = 1"):
                fills.setdefault(bead, Counter())[fill] += 1
            under = [b for b, c in fills.items() if c["under"] > sum(c.values()) / 2]
            assert len(under) >= expect["fill_under_beads_min"], fills
    finally:
        con.close()
