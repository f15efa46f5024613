"""The run report: real PNGs, and a page whose numbers are the database's rows recomputed.

The run is made up so the answers are known: layer 0 one bead exactly on target (and one
failed slice, which must not count), layer 1 one bead 0.5 mm too wide everywhere, layer 2
noisy widths whose RMS the test computes itself from the rows with plain SQL and math.
"""

from __future__ import annotations

import math
import random
import re
import sqlite3
import time
from pathlib import Path

import pytest
from matplotlib.image import imread
from matplotlib.lines import Line2D

from cellctl.cli import main
from cellctl.report import UnknownRun, plots, write_report
from cellctl.report.data import load_run
from cellctl.store import RunStore, write_laid

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TARGET_W, TARGET_H = 6.0, 2.0
# bead -> (layer, width offset from target); layer 2's widths are noisy (seeded)
BEADS = {1: (0, 0.0), 2: (1, 0.5), 3: (2, None)}
SLICES_PER_BEAD = 20


def slice_record(bead: int, layer: int, i: int, t: float, width: float | None) -> dict:
    ok = width is not None
    return {"bead_id": bead, "layer": layer, "index": i, "s_mm": 2.5 * i, "t": t,
            "x_mm": 10.0 * bead, "y_mm": 2.5 * i, "z_mm": 2.0 * (layer + 1), "ok": ok,
            "width_mm": width, "height_mm": TARGET_H if ok else None,
            "area_mm2": 8.0 if ok else None, "centre_mm": 0.0 if ok else None,
            "fill": "normal" if ok else None, "reason": None if ok else "no bead: flat",
            "flow_cmd": 2.0 + 0.01 * i, "latency_ms": 1.0}


def build_run(db: Path) -> int:
    rng = random.Random(7)
    store = RunStore(db, cell="test-cell <7>", settings={"actuator": {"unit": "bar"}})
    t = time.monotonic()
    for bead, (layer, offset) in BEADS.items():
        store.add_bead(bead, layer, TARGET_W, TARGET_H, 2.0, t)
        for i in range(SLICES_PER_BEAD):
            t += 0.1
            if offset is None:
                width = TARGET_W + rng.gauss(0.0, 0.3)
            else:
                width = None if (bead == 1 and i == 5) else TARGET_W + offset
            store.add_slice(slice_record(bead, layer, i, t, width))
    store.add_gap({"bead_id": 2, "layer": 1, "first_index": 8, "last_index": 9,
                   "s_from_mm": 20.0, "s_to_mm": 22.5, "reason": "no_frame"})
    store.add_fault(t - 3.0, "CAMERA_TIMEOUT", "warning", "The camera stopped.",
                    "<script>alert(1)</script>", "recorded as a gap", repeats=2)
    store.add_fault(t - 1.0, "ACTUATOR_WRITE_FAILED", "error", "The valve did not answer.",
                    "timeout", "safe value")
    store.add_correction(t - 2.0, "slice", 1.01, "log-gain error +0.010")
    store.finish()
    return store.run_id


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, Path]:
    db = tmp_path_factory.mktemp("report") / "runs.sqlite"
    run_id = build_run(db)
    index = write_report(db, run_id, db.parent / "out")
    return db, run_id, index


def layer_cell(page: str, layer: int, column: str) -> float:
    row = re.search(rf'<tr data-layer="{layer}">(.*?)</tr>', page, re.S)
    assert row, f"no row for layer {layer}"
    cell = re.search(rf'class="num {column}">([^<]*)<', row.group(1))
    assert cell, f"no {column} in layer {layer}'s row"
    return float(cell.group(1))


def rms_from_rows(db: Path, run_id: int, layer: int, column: str, target: str) -> float:
    """Computed here from the database, independent of cellctl.report."""
    con = sqlite3.connect(db)
    try:
        rows = con.execute(
            f"SELECT s.{column} - b.{target} FROM slices s JOIN beads b ON b.run_id = s.run_id "
            f"AND b.bead_id = s.bead_id WHERE s.run_id = ? AND s.layer = ? AND s.ok = 1",
            (run_id, layer)).fetchall()
    finally:
        con.close()
    return math.sqrt(sum(e * e for (e,) in rows) / len(rows))


def test_the_pngs_exist_and_are_real_images(report: tuple[Path, int, Path]) -> None:
    _, _, index = report
    pngs = sorted(index.parent.glob("*.png"))
    names = {p.name for p in pngs}
    assert {"beads-layer0.png", "beads-layer1.png", "beads-layer2.png", "layer-map.png",
            "fill.png", "timeline.png"} <= names
    for png in pngs:
        assert png.read_bytes()[:8] == PNG_SIGNATURE, png
        image = imread(png)
        assert image.ndim == 3 and image.shape[2] == 4, png  # RGBA
        assert image.shape[0] >= 300 and image.shape[1] >= 500, png
        assert image[..., :3].std() > 0.05, f"{png} is blank"
    # the sizes the figures are drawn at (inches x 100 dpi)
    assert imread(index.parent / "timeline.png").shape == (420, 1200, 4)
    assert imread(index.parent / "fill.png").shape == (400, 600, 4)
    # one bead per layer: one small multiple, 8 in wide for the legend, 2.7 + 1.0 in high
    assert imread(index.parent / "beads-layer0.png").shape == (370, 800, 4)


def test_the_page_names_the_run_its_images_and_its_faults(report: tuple[Path, int, Path]
                                                          ) -> None:
    _, run_id, index = report
    page = index.read_text(encoding="utf-8")
    assert f"Run {run_id}" in page
    assert "test-cell &lt;7&gt;" in page  # the cell's name, escaped
    assert "finished" in page
    for code in ("CAMERA_TIMEOUT", "ACTUATOR_WRITE_FAILED"):
        assert f"<td>{code}</td>" in page
    assert "CAMERA_TIMEOUT × 1 (+2 repeats)" in page
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    for src in re.findall(r'<img src="([^"]+)"', page):
        assert not Path(src).is_absolute() and (index.parent / src).is_file()
    assert len(re.findall(r"<img ", page)) == 6
    # counts: 60 slices, 1 failed, 1 gap of 2 marks, 1 correction
    assert "<th>slices</th><td>60</td>" in page
    assert "<th>ok</th><td>59 (98.3 %)</td>" in page
    assert "2 marks not measured" in page
    assert "<th>flow corrections</th><td>1</td>" in page


def test_the_per_layer_errors_are_the_rows_recomputed(report: tuple[Path, int, Path]) -> None:
    db, run_id, index = report
    page = index.read_text(encoding="utf-8")
    assert layer_cell(page, 0, "width-rms") == 0.0  # on target; the failed slice not counted
    assert layer_cell(page, 1, "width-rms") == 0.5
    assert layer_cell(page, 1, "width-max") == 0.5
    noisy = rms_from_rows(db, run_id, 2, "width_mm", "target_width_mm")
    assert noisy > 0.1
    assert layer_cell(page, 2, "width-rms") == pytest.approx(noisy, abs=5e-4)
    for layer in range(3):
        assert layer_cell(page, layer, "height-rms") == 0.0
        assert layer_cell(page, layer, "height-rms") == pytest.approx(
            rms_from_rows(db, run_id, layer, "height_mm", "target_height_mm"), abs=5e-4)


def test_an_unknown_run_is_refused_with_the_runs_there(report: tuple[Path, int, Path],
                                                       tmp_path: Path, capsys) -> None:
    db, run_id, _ = report
    assert main(["report", "999", "--db", str(db), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "no run 999" in err and f"runs: {run_id}" in err
    assert not (tmp_path / "x").exists()
    with pytest.raises(UnknownRun) as info:
        write_report(db, 999, tmp_path / "y")
    assert info.value.known == [run_id]


def test_a_missing_database_is_refused_not_created(tmp_path: Path, capsys) -> None:
    db = tmp_path / "none.sqlite"
    assert main(["report", "1", "--set", f"store.path={db}"]) == 2
    assert "no run database" in capsys.readouterr().err
    assert not db.exists()


def test_a_run_without_slices_says_so(tmp_path: Path, capsys) -> None:
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="empty", settings={})
    store.finish()
    assert main(["report", str(store.run_id), "--set", f"store.path={db}"]) == 0
    index = Path(capsys.readouterr().out.strip())
    assert index == tmp_path / f"report-{store.run_id}" / "index.html"  # beside the database
    page = index.read_text(encoding="utf-8")
    assert "This run has no slices" in page and "No faults." in page
    assert "<img" not in page


def test_an_old_run_without_the_clock_offset_counts_from_the_first_slice(tmp_path: Path
                                                                         ) -> None:
    db = tmp_path / "runs.sqlite"
    run_id = build_run(db)
    con = sqlite3.connect(db)
    with con:
        con.execute("UPDATE runs SET mono_offset_s = NULL")
    con.close()
    page = write_report(db, run_id, tmp_path / "out").read_text(encoding="utf-8")
    assert "times are from the first slice" in page
    # the second fault came 1 s before the last slice, 59 slices (5.9 s) after the first
    assert re.search(r'<td class="num">4\.9</td><td>ACTUATOR_WRITE_FAILED</td>', page)


def _gids(fig) -> dict[str, Line2D]:
    return {line.get_gid(): line for ax in fig.axes for line in ax.lines if line.get_gid()}


def test_a_simulated_run_draws_what_was_laid_beside_the_measurement(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    run_id = build_run(db)
    laid = [{"bead_id": 1, "layer": 0, "s_mm": 0.5 * i, "width_mm": 5.8 + 0.004 * i,
             "height_mm": 1.9, "area_mm2": 7.5} for i in range(96)]  # 0 .. 47.5 mm
    write_laid(db, run_id, laid)
    data = load_run(db, run_id)
    assert sorted(data.laid) == [1]
    (fig,) = plots.bead_profile_figures(data, 0)
    lines = _gids(fig)
    assert set(lines) == {"laid-width", "laid-height"}
    assert list(lines["laid-width"].get_xdata()) == [r["s_mm"] for r in laid]
    assert list(lines["laid-width"].get_ydata()) == [r["width_mm"] for r in laid]
    assert set(lines["laid-height"].get_ydata()) == {1.9}
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "laid width (the simulation's truth)" in legend
    (other,) = plots.bead_profile_figures(data, 1)  # bead 2 has no laid rows: none drawn
    assert _gids(other) == {}
    assert "laid width (the simulation's truth)" not in [
        t.get_text() for t in other.legends[0].get_texts()]
    page = write_report(db, run_id, tmp_path / "out").read_text(encoding="utf-8")
    assert "<th>laid</th><td>1 bead, 96 points: what the simulated process laid" in page
    # measured minus laid: bead 1's ok slices a bead width (6 mm) in from each end of the
    # 47.5 mm laid, where laid width is 5.8 + 0.008 s and measured 6.0, height 1.9 and 2.0
    s = [2.5 * i for i in range(SLICES_PER_BEAD) if i != 5 and 6.0 <= 2.5 * i <= 41.5]
    dw = [6.0 - (5.8 + 0.008 * x) for x in s]
    row = re.search(r'<tr data-laid-layer="0">(.*?)</tr>', page, re.S)
    assert row and f'<td class="num">{len(s)}</td>' in row.group(1)
    cells = dict(re.findall(r'class="num ([a-z-]+)">([^<]*)<', row.group(1)))
    assert float(cells["width-mean"]) == pytest.approx(sum(dw) / len(dw), abs=5e-4)
    assert float(cells["width-rms"]) == pytest.approx(
        math.sqrt(sum(e * e for e in dw) / len(dw)), abs=5e-4)
    assert float(cells["height-mean"]) == float(cells["height-rms"]) == pytest.approx(0.1)
    assert 'data-laid-layer="1"' not in page  # nothing laid was stored for layer 1


def test_a_real_run_has_no_laid_lines(report: tuple[Path, int, Path]) -> None:
    db, run_id, index = report
    data = load_run(db, run_id)
    assert data.laid == {}
    for layer in data.layers:
        for fig in plots.bead_profile_figures(data, layer):
            assert _gids(fig) == {}
    page = index.read_text(encoding="utf-8")
    assert "<th>laid</th>" not in page and 'id="laid"' not in page
