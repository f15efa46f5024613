"""`cellctl fake reference-beads`: the simulated camera's reference beads, and the user's
calibration made from them (cellctl.evaluation.reference_beads)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import yaml

from cellctl.cli import main


def test_reference_beads_calibrate_the_simulated_camera(tmp_path, capsys):
    """Frames and REFERENCE.yaml that `cellctl calibrate beads` takes as they are; the
    calibration it writes brings the model camera's reading of its own reference beads closer
    to the sizes laid than the raw reading (which its edge blur reads wide)."""
    ref = tmp_path / "ref"
    assert main(["fake", "reference-beads", "--out", str(ref), "--count", "4"]) == 0
    entries = yaml.safe_load((ref / "REFERENCE.yaml").read_text())["beads"]
    assert [e["frame"] for e in entries] == [f"bead{i:02d}.npz" for i in range(1, 5)]
    cal = tmp_path / "cal.yaml"
    assert main(["calibrate", "beads", str(ref / "REFERENCE.yaml"), "--out", str(cal)]) == 0
    capsys.readouterr()
    laid = np.array([e["width_mm"] for e in entries])
    frames = [str(ref / e["frame"]) for e in entries]

    def widths(*extra):
        assert main(["profile", *frames, "--json", *extra]) == 0
        out = capsys.readouterr().out.splitlines()
        return np.array([json.loads(line)["width_mm"] for line in out])

    raw, calibrated = widths() - laid, widths("--config", str(cal)) - laid
    assert raw.mean() > 0.05  # the blur fattens a bead's foot (1 px: 0.07 mm at the 95 mm mount)
    assert np.sqrt(np.mean(calibrated**2)) < 0.5 * np.sqrt(np.mean(raw**2))


def test_reference_beads_refuse_too_few_and_a_real_camera(tmp_path, capsys):
    out = tmp_path / "ref"
    assert main(["fake", "reference-beads", "--out", str(out), "--count", "2"]) == 2
    assert "allowed 3 to 50" in capsys.readouterr().err
    assert main(["fake", "reference-beads", "--out", str(out),
                 "--set", "camera.driver=realsense"]) == 2
    assert "renders through the fake camera" in capsys.readouterr().err
    assert not out.exists()


def test_the_shipped_calibration_is_what_the_procedure_gives(tmp_path, capsys):
    """config/sim-model-cal.yaml (the model camera's calibration the simulated-cell benchmarks
    apply) is what its header's two commands make today: a change to the camera, the renderer
    or the profiler that moves it fails here, not silently in a benchmark."""
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[1] / "config" / "sim-model-cal.yaml"
    ref = tmp_path / "ref"
    assert main(["fake", "reference-beads", "--out", str(ref)]) == 0
    cal = tmp_path / "cal.yaml"
    assert main(["calibrate", "beads", str(ref / "REFERENCE.yaml"), "--out", str(cal)]) == 0
    capsys.readouterr()
    made = yaml.safe_load(cal.read_text())["profiler"]
    want = yaml.safe_load(shipped.read_text())["profiler"]
    assert made["shape"] == want["shape"]
    for q in ("width", "height", "area"):
        for term, value in want["sensor"][q].items():
            assert made["sensor"][q][term] == pytest.approx(value, abs=2e-4), (q, term)
    assert made["sensor"]["smear_px"] == want["sensor"]["smear_px"]
    # the camera's depth noise, measured on the plate beside the beads
    assert made["sensor"]["noise_mm"] == pytest.approx(want["sensor"]["noise_mm"], abs=2e-4)
    assert 0.03 < made["sensor"]["noise_mm"] < 0.15


def test_two_layer_walls_choose_the_cameras_smear(tmp_path, capsys):
    """With walls among the reference beads the calibration chooses profiler.sensor.smear_px
    on them: configured at 0.5 px, the model camera's walls (its edge blur reaches ~2 px
    beside the drop to the plate) choose 2.5 px, where they read within 0.1 mm; the plate
    beads alone fit the terms, as without walls."""
    ref = tmp_path / "ref"
    assert main(["fake", "reference-beads", "--out", str(ref), "--count", "4", "--walls", "3"]) == 0
    entries = yaml.safe_load((ref / "REFERENCE.yaml").read_text())["beads"]
    walls = [e for e in entries if "on_layer_mm" in e]
    assert len(walls) == 3 and all("area_mm2" not in e and e["on_layer_mm"] > 1.0 for e in walls)
    cal, plate_only = tmp_path / "cal.yaml", tmp_path / "plate.yaml"
    assert main(["calibrate", "beads", str(ref / "REFERENCE.yaml"), "--out", str(cal),
                 "--set", "profiler.sensor.smear_px=0.5"]) == 0
    printed = capsys.readouterr().out
    assert "profiler.sensor.smear_px = 2.5 (the least RMS)" in printed
    rms = {float(k): float(v) for k, v in
           (part.split(" px ") for part in printed.split("at each smear: ")[1].split("\n")[0]
            .split(", "))}
    assert rms[2.5] < 0.1 < rms[0.5]
    made = yaml.safe_load(cal.read_text())["profiler"]["sensor"]
    assert made["smear_px"] == 2.5
    (ref / "PLATE.yaml").write_text(yaml.safe_dump({"beads": entries[:4]}))
    assert main(["calibrate", "beads", str(ref / "PLATE.yaml"), "--out", str(plate_only),
                 "--set", "profiler.sensor.smear_px=0.5"]) == 0
    assert "0.5 as configured" in capsys.readouterr().out
    alone = yaml.safe_load(plate_only.read_text())["profiler"]["sensor"]
    assert alone["smear_px"] == 0.5
    assert alone["width"] == made["width"] and alone["height"] == made["height"]


def test_the_plate_frame_finds_what_the_mount_got_wrong(tmp_path, capsys):
    """plate.npz beside the beads is the bare plate from the print pose: `cellctl calibrate
    plane` on it finds a camera sitting 0.1 mm off its calibrated mount, and through the
    correction it writes the plate reads level."""
    ref, plane = tmp_path / "ref", tmp_path / "plane.yaml"
    mount_error = ["--set", "camera.fake.mount_error_mm=[0, 0, 0.1]"]
    assert main(["fake", "reference-beads", "--out", str(ref), "--count", "3",
                 *mount_error]) == 0
    said = capsys.readouterr().out
    assert f"cellctl calibrate plane {ref / 'plate.npz'} --out PLANE.yaml" in said
    assert "plate.npz" in (ref / "REFERENCE.yaml").read_text()  # named in its header only
    assert "plate" not in str(yaml.safe_load((ref / "REFERENCE.yaml").read_text())["beads"])

    def offset(*extra) -> float:
        assert main(["calibrate", "plane", str(ref / "plate.npz"), *extra]) == 0
        return float(re.search(r"offset ([-+0-9.]+) mm", capsys.readouterr().out).group(1))

    assert abs(offset("--out", str(plane))) == pytest.approx(0.1, abs=0.01)
    assert offset("--config", str(plane)) == pytest.approx(0.0, abs=0.003)
