"""`cellctl profile`, `cellctl demo` and the log output, end to end through the CLI."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from cellctl.cli import main
from cellctl.inputs import write_frame_npz
from cellctl.log import configure_logging, get_logger
from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics, render_depth

KEYS = {"width_mm", "height_mm", "mean_height_mm", "centre_mm", "left_edge_mm", "right_edge_mm",
        "area_mm2", "fill", "ok", "reason", "y_mm", "source"}


def _cloud(tmp_path, rng, length=10.0, neighbour=None):
    beads = [Bead("parabolic", 7.0, 3.0)]
    if neighbour is not None:
        beads.append(Bead("parabolic", 7.0, 3.0, neighbour))
    pts = sample(Surface(beads), 0.0, length, Sampling(spacing_mm=0.25, noise_mm=0.05), rng)
    path = tmp_path / "bead.npy"
    np.save(path, pts / 1000.0)  # the file format is metres
    return path


def _json_lines(out: str) -> list[dict]:
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def test_cloud_to_json_lines(tmp_path, rng, capsys):
    path = _cloud(tmp_path, rng)
    assert main(["profile", str(path), "--json"]) == 0
    rows = _json_lines(capsys.readouterr().out)
    assert len(rows) == 4  # 10 mm in 2.5 mm slices
    for row in rows:
        assert KEYS <= row.keys()
        assert row["ok"] and row["source"] == str(path)
        assert abs(row["width_mm"] - 7.0) < 0.1 and abs(row["height_mm"] - 3.0) < 0.05
    # slices tile y from the cloud's smallest y in steps of 2.5 mm; y_mm is each one's centre
    y0 = np.load(path)[:, 1].min() * 1000.0
    assert [r["y_mm"] for r in rows] == pytest.approx([y0 + 1.25 + 2.5 * k for k in range(4)],
                                                      abs=1e-3)


def test_slice_length_and_method_options(tmp_path, rng, capsys):
    path = _cloud(tmp_path, rng)
    assert main(["profile", str(path), "--json", "--slice-mm", "5", "--method", "gradient"]) == 0
    rows = _json_lines(capsys.readouterr().out)
    assert len(rows) == 2 and all(r["method"] == "gradient" for r in rows)


def test_neighbour_option_judges_fill(tmp_path, rng, capsys):
    path = _cloud(tmp_path, rng, length=2.5, neighbour=5.0)
    assert main(["profile", str(path), "--json", "--neighbour-mm", "5"]) == 0
    (row,) = _json_lines(capsys.readouterr().out)
    assert row["fill"] == "normal" and row["neighbour_side"] == "right"


def test_a_bad_input_is_reported_and_the_rest_measured(tmp_path, rng, capsys):
    good = _cloud(tmp_path, rng)
    broken = tmp_path / "broken.npy"
    broken.write_bytes(b"not numpy")
    missing = tmp_path / "missing.ply"
    assert main(["profile", str(broken), str(missing), str(good), "--json"]) == 1
    captured = capsys.readouterr()
    assert len(_json_lines(captured.out)) == 4
    assert str(broken) in captured.err and str(missing) in captured.err


def test_bad_slice_length_is_refused(tmp_path, rng, capsys):
    assert main(["profile", str(_cloud(tmp_path, rng)), "--slice-mm", "0"]) == 2
    assert "--slice-mm" in capsys.readouterr().err


def test_directory_of_frames_in_name_order(tmp_path, rng, capsys):
    K = d405_intrinsics()
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    for i in (2, 0, 1):  # written out of order
        T = camera_looking_down(0.12, y_m=0.0025 * i)
        depth = render_depth(surface.z, K, T, 848, 480, noise_mm=0.05, rng=rng)
        write_frame_npz(tmp_path / f"frame_{i:03d}.npz", depth, K, T, depth_scale=1e-4)
    assert main(["profile", str(tmp_path), "--json"]) == 0
    rows = _json_lines(capsys.readouterr().out)
    assert [r["source"].rsplit("/", 1)[1] for r in rows] == [f"frame_{i:03d}.npz" for i in range(3)]
    assert [r["y_mm"] for r in rows] == pytest.approx([0.0, 2.5, 5.0], abs=1e-6)
    assert all(abs(r["width_mm"] - 7.0) < 0.1 for r in rows)


def test_table_output_for_people(tmp_path, rng, capsys):
    assert main(["profile", str(_cloud(tmp_path, rng))]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:3] == ["source", "y_mm", "width_mm"]
    assert len(out) == 5


def test_demo_prints_the_thesis_table(capsys):
    assert main(["demo"]) == 0  # the default 20 noise draws: one draw is too noisy to judge
    out = capsys.readouterr().out
    assert "A.1 " in out and "A.13" in out
    assert "fit is worse than the thesis on: no table" in out


def test_json_logs_are_one_object_per_line():
    stream = io.StringIO()
    configure_logging("json", "info", stream=stream)
    get_logger("test").info("slice_done", width_mm=7.0)
    get_logger("test").debug("hidden")
    (record,) = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert record["event"] == "slice_done" and record["width_mm"] == 7.0
    assert record["level"] == "info" and "timestamp" in record


def test_console_logs_are_readable():
    stream = io.StringIO()
    configure_logging("console", "debug", stream=stream)
    get_logger("test").warning("camera_missing", device="D405")
    text = stream.getvalue()
    assert "camera_missing" in text and "D405" in text and not text.startswith("{")


def _frame(path, bead: Bead, rng) -> None:
    K = d405_intrinsics()
    T = camera_looking_down(0.12)
    depth = render_depth(Surface([bead]).z, K, T, 848, 480, noise_mm=0.05, rng=rng)
    write_frame_npz(path, depth, K, T, depth_scale=1e-4)


def test_each_path_is_measured_on_its_own(tmp_path, rng, capsys):
    """Unrelated frames given together read as each does alone (no shape or warm start
    carries from one file into the next); a directory stays one bead, whatever is beside it."""
    beads = [Bead("parabolic", 8.5, 3.0), Bead("cosine", 5.5, 2.2),
             Bead("elliptical", 9.5, 4.0), Bead("parabolic", 6.0, 2.5)]
    files = [tmp_path / f"bead{i}.npz" for i in range(len(beads))]
    for path, bead in zip(files, beads, strict=True):
        _frame(path, bead, rng)
    rec = tmp_path / "rec"
    rec.mkdir()
    for i in range(3):
        _frame(rec / f"f{i}.npz", Bead("elliptical", 7.0, 3.0), rng)
    paths = [str(files[0]), str(files[1]), str(rec), str(files[2]), str(files[3])]

    def rows(*args: str) -> list[dict]:
        assert main(["profile", *args, "--json"]) == 0
        return _json_lines(capsys.readouterr().out)

    together = rows(*paths)
    alone = [row for p in paths for row in rows(p)]
    assert len(together) == len(alone) == 7
    assert all(r["ok"] for r in together)
    assert together == alone
    # and the measurement is right: each frame's own bead
    for row, bead in zip([together[i] for i in (0, 1, 5, 6)], beads, strict=True):
        assert abs(row["width_mm"] - bead.width_mm) < 0.3, row["source"]
