"""`cellctl calibrate beads`: its refusals (each writes nothing) and the round trip through
`cellctl profile --config CAL.yaml` on generated stereo frames (deterministic)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml

from cellctl.bead_calibration import ReferenceBead, measure_reference, read_reference
from cellctl.cli import main
from cellctl.config import Settings, load_settings
from cellctl.evaluation.stereo_beads import benchmark_cases, render_case
from cellctl.inputs import write_frame_npz

REF_CASES = benchmark_cases(4, seed=7)  # calibration beads
HELD_CASES = benchmark_cases(6)  # others (the benchmark's first six)
# through SGBM's own sub-pixel estimate: a camera with a systematic error for the calibration
# to correct (refined below a pixel, 4 beads of mixed families leave it little to fit)
SUBPIXEL = "sgbm"


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Reference frames in ref/ (and a blank frame), held-out frames in held/."""
    root = tmp_path_factory.mktemp("beads")
    (root / "ref").mkdir()
    (root / "held").mkdir()
    for i, case in enumerate(REF_CASES):
        render_case(case, subpixel=SUBPIXEL).write(root / "ref" / f"bead{i:02}.npz")
    for i, case in enumerate(HELD_CASES):
        render_case(case, subpixel=SUBPIXEL).write(root / "held" / f"bead{i:02}.npz")
    f = render_case(REF_CASES[0], subpixel=SUBPIXEL)
    write_frame_npz(root / "ref" / "blank.npz", np.zeros_like(f.depth), f.K, f.T_world_camera,
                    depth_scale=f.depth_scale_m, travel_dir=f.case.travel_dir)
    return root


def _entries(n: int = 4):
    return [{"frame": f"ref/bead{i:02}.npz", "width_mm": c.width_mm, "height_mm": c.height_mm}
            for i, c in enumerate(REF_CASES[:n])]


def _reference(root, name, beads=None, text=None):
    path = root / name
    path.write_text(text if text is not None else yaml.safe_dump({"beads": beads}))
    return path


def _calibrate(ref, out, *extra):
    return main(["calibrate", "beads", str(ref), "--out", str(out), *extra])


def _widths(capsys, paths, *extra):
    assert main(["profile", *map(str, paths), "--json", *extra]) == 0
    return np.array([json.loads(line)["width_mm"] for line in capsys.readouterr().out.splitlines()])


def test_round_trip_corrects_widths_of_other_beads(frames, tmp_path, capsys):
    ref = _reference(frames, "reference.yaml", _entries())
    out = tmp_path / "CAL.yaml"
    assert _calibrate(ref, out) == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and all(
        f"bead{i:02}.npz" in printed for i in range(len(REF_CASES)))
    cal = load_settings(out).profiler  # a fragment of profiler.* keys, over the defaults
    assert not cal.sensor.identity and cal.shape in ("auto", "parabolic", "cosine", "elliptical")
    held = sorted((frames / "held").glob("*.npz"))
    truth = np.array([c.width_mm for c in HELD_CASES])
    raw = _widths(capsys, held) - truth
    corrected = _widths(capsys, held, "--config", str(out)) - truth
    assert np.sqrt(np.mean(corrected ** 2)) < 0.8 * np.sqrt(np.mean(raw ** 2))


def test_a_directory_is_one_bead(frames, tmp_path):
    """A directory's frames are measured as `cellctl profile DIR` does; a directory of one
    frame reads as that frame, and its path is taken relative to the reference file."""
    (frames / "one").mkdir(exist_ok=True)
    shutil.copy(frames / "ref" / "bead01.npz", frames / "one" / "f0.npz")
    beads = _entries()
    beads[0]["frame"] = "one"
    refs = read_reference(_reference(frames, "dir.yaml", beads))
    assert refs[0].frame == frames / "one"
    params, plane = Settings().profiler, np.eye(4)
    from_dir = measure_reference(refs[0], params, plane)
    from_file = measure_reference(ReferenceBead(frames / "ref" / "bead01.npz", 7.0, 3.0, "x"),
                                  params, plane)
    assert from_dir.width_mm == from_file.width_mm and from_dir.view == from_file.view


def _refused(capsys, ref, out, *words):
    assert _calibrate(ref, out) == 2
    err = capsys.readouterr().err
    assert not out.exists() and not out.with_name(out.name + ".tmp").exists()
    assert "nothing written" in err
    for word in words:
        assert word in err, err


def test_refuses_fewer_than_three_beads(frames, tmp_path, capsys):
    ref = _reference(frames, "two.yaml", _entries(2))
    _refused(capsys, ref, tmp_path / "CAL.yaml", "2 reference bead(s)", "at least 3")


def test_refuses_too_few_beads_on_a_layer_and_a_layer_out_of_range(frames, tmp_path, capsys):
    walls = [dict(e, on_layer_mm=2.0) for e in _entries(2)]
    ref = _reference(frames, "walls.yaml", _entries() + walls)
    _refused(capsys, ref, tmp_path / "CAL.yaml", "2 bead(s) on a layer", "at least 3, or none")
    beads = _entries()
    beads[3]["on_layer_mm"] = 0.1
    ref = _reference(frames, "layer.yaml", beads)
    _refused(capsys, ref, tmp_path / "CAL.yaml", "beads[3].on_layer_mm", "from 0.2 to 500")
    ref = _reference(frames, "all-walls.yaml", [dict(e, on_layer_mm=2.0) for e in _entries()])
    _refused(capsys, ref, tmp_path / "CAL.yaml", "0 reference bead(s) on the plate")


def test_refuses_a_frame_that_measures_nothing(frames, tmp_path, capsys):
    beads = _entries()
    beads[2]["frame"] = "ref/blank.npz"
    ref = _reference(frames, "blank.yaml", beads)
    _refused(capsys, ref, tmp_path / "CAL.yaml", "blank.npz", "measures nothing")


@pytest.mark.parametrize(("key", "value", "allowed"), [
    ("width_mm", 0.5, "from 1 to 30"), ("width_mm", 31.0, "from 1 to 30"),
    ("height_mm", 0.1, "from 0.2 to 20"), ("height_mm", 21.0, "from 0.2 to 20"),
    ("width_mm", "7 mm", "from 1 to 30"),
])
def test_refuses_a_reference_size_out_of_range(frames, tmp_path, capsys, key, value, allowed):
    beads = _entries()
    beads[1][key] = value
    ref = _reference(frames, "range.yaml", beads)
    _refused(capsys, ref, tmp_path / "CAL.yaml", f"beads[1].{key}", allowed, "range.yaml:")


def test_refuses_a_missing_frame(frames, tmp_path, capsys):
    beads = _entries()
    beads[3]["frame"] = "ref/nope.npz"
    _refused(capsys, _reference(frames, "missing.yaml", beads), tmp_path / "CAL.yaml",
             "nope.npz", "no such file")


def test_refuses_a_missing_reference_file(tmp_path, capsys):
    _refused(capsys, tmp_path / "absent.yaml", tmp_path / "CAL.yaml", "absent.yaml",
             "cannot read")


@pytest.mark.parametrize(("text", "words"), [
    ("beads: [frame: a\n", ("not valid YAML",)),
    ("- frame: a.npz\n", ("top level must be a mapping",)),
    ("bead:\n  - frame: a.npz\n", ("'beads'",)),
    ("beads:\n  - frame: ref/bead00.npz\n    widht_mm: 7\n    height_mm: 3\n",
     ("beads[0]", "must have the keys frame, width_mm, height_mm and may have area_mm2")),
    ("beads:\n  - frame: ref/bead00.npz\n    width_mm: 7\n    height_mm: 3\n    area_mm2: 0\n",
     ("beads[0].area_mm2 = 0", "mm^2 from 0.1 to 600")),
    ("beads:\n  - {frame: ref/bead00.npz, width_mm: 7, height_mm: 3, area_mm2: 14}\n"
     "  - {frame: ref/bead01.npz, width_mm: 7, height_mm: 3}\n"
     "  - {frame: ref/bead02.npz, width_mm: 7, height_mm: 3}\n",
     ("area_mm2 is given on some beads and not on others",)),
])
def test_refuses_a_malformed_reference(frames, tmp_path, capsys, text, words):
    _refused(capsys, _reference(frames, "bad.yaml", text=text), tmp_path / "CAL.yaml", *words)


def test_refuses_an_unknown_term(frames, tmp_path, capsys):
    ref = _reference(frames, "reference.yaml", _entries())
    out = tmp_path / "CAL.yaml"
    assert _calibrate(ref, out, "--terms", "gain,tilt") == 2
    assert "tilt" in capsys.readouterr().err and not out.exists()


def test_refuses_a_term_the_beads_cannot_separate(frames, tmp_path, capsys):
    beads = [b for b, c in zip(_entries(), REF_CASES, strict=True) if c.baseline == "across"]
    beads = (beads * 3)[:4]  # four beads, one orientation: 'across' is not identifiable
    ref = _reference(frames, "one_way.yaml", beads)
    out = tmp_path / "CAL.yaml"
    assert _calibrate(ref, out, "--terms", "across", "--shapes", "") == 2
    assert "cannot separate" in capsys.readouterr().err and not out.exists()
