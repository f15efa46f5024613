"""profiler.sensor: the correction itself, the view it depends on, the least-squares fit,
the default changing nothing, and the fragment loading (and refused) as configuration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cellctl.bead_calibration import CalibrationError, MeasuredBead, ReferenceBead, fit, residuals
from cellctl.cli import main
from cellctl.config import ConfigError, Settings, load_settings
from cellctl.evaluation.stereo_beads import StereoBeadCase, render_case
from cellctl.physics.depth_render import camera_looking_down
from cellctl.profiler.frame import frame_slice_points, profile_frame
from cellctl.profiler.result import SliceProfile
from cellctl.profiler.sensor import SensorParams, SensorTerms, SensorView, correct, raw_previous, view_of
from cellctl.profiler.slice import profile_slice

CASE = StereoBeadCase("parabolic", 7.0, 3.0, 120.0, "across", 5, seed=3)


@pytest.fixture(scope="module")
def frame():
    return render_case(CASE)


def _profile(**kw) -> SliceProfile:
    base = dict(ok=True, width_mm=8.0, height_mm=2.0, mean_height_mm=1.5, centre_mm=0.5,
                left_edge_mm=-3.5, right_edge_mm=4.5, area_mm2=10.0)
    return SliceProfile(**{**base, **kw})


def test_identity_is_the_default():
    assert SensorParams().identity and Settings().profiler.sensor.identity
    prof = _profile()
    assert correct(prof, SensorParams(), SensorView(1.0, 150.0)).to_dict() == _profile().to_dict()


def test_correction_terms_and_what_follows_them():
    sensor = SensorParams(width=SensorTerms(offset_mm=1.0, gain=0.5, across_mm=-0.5,
                                            distance_mm=2.0),
                          height=SensorTerms(offset_mm=0.5))
    prof = correct(_profile(), sensor, SensorView(across=1.0, distance_mm=150.0))
    assert prof.width_mm == pytest.approx(1.0 + 4.0 - 0.5 + 2.0 * 0.5)  # 5.5
    assert prof.height_mm == pytest.approx(2.5)
    assert prof.area_mm2 == pytest.approx(10.0 * (5.5 / 8.0) * (2.5 / 2.0))
    assert prof.mean_height_mm == pytest.approx(1.5 * 2.5 / 2.0)
    assert (prof.left_edge_mm, prof.right_edge_mm) == pytest.approx((0.5 - 2.75, 0.5 + 2.75))
    assert prof.extra["sensor_raw"]["width_mm"] == 8.0
    warm = raw_previous(prof)  # the next slice starts from what was measured, not corrected
    assert (warm.left_edge_mm, warm.right_edge_mm, warm.width_mm) == (-3.5, 4.5, 8.0)
    assert prof.width_mm == pytest.approx(5.5)  # raw_previous copied, did not change it


def test_the_crest_z_moves_with_the_height():
    """The next layer stands on the crest's z (capture/pipeline.py's layer tops) and the
    layer-to-layer control reads it: a raw crest there put a stereo camera's layer 1 base
    0.04 mm high and its width 0.05 mm narrow (docs/profiler.md)."""
    sensor = SensorParams(height=SensorTerms(offset_mm=0.0157, gain=0.957))
    prof = correct(_profile(extra={"top_z_mm": 2.3}), sensor, SensorView(1.0, 95.0))
    assert prof.height_mm == pytest.approx(0.0157 + 0.957 * 2.0)
    assert prof.extra["top_z_mm"] == pytest.approx(2.3 + prof.height_mm - 2.0, abs=1e-4)
    assert prof.extra["sensor_raw"]["top_z_mm"] == 2.3
    assert prof.to_dict()["top_z_mm"] == prof.extra["top_z_mm"]  # what the record holds
    width_only = SensorParams(width=SensorTerms(offset_mm=0.2))
    assert correct(_profile(extra={"top_z_mm": 2.3}), width_only,
                   SensorView(1.0, 95.0)).extra["top_z_mm"] == 2.3


def test_a_correction_to_a_size_not_positive_is_not_applied():
    sensor = SensorParams(width=SensorTerms(offset_mm=-9.0))
    prof = correct(_profile(), sensor, SensorView(0.0, 100.0))
    assert prof.width_mm == 8.0 and "not applied" in prof.extra["sensor"]
    failed = SliceProfile(ok=False, reason="no bead")
    assert correct(failed, sensor, SensorView(0.0, 100.0)) is failed


def test_a_measured_size_of_zero_is_left_as_it_is():
    """A size the correction would divide by (the area and edges follow w / w0, h / h0): a
    zero height raised ZeroDivisionError out of the capture pipeline."""
    sensor = SensorParams(width=SensorTerms(offset_mm=0.2, gain=0.95))
    prof = correct(_profile(height_mm=0.0), sensor, SensorView(1.0, 95.0))
    assert prof.width_mm == 8.0 and prof.height_mm == 0.0
    assert "not applied" in prof.extra["sensor"]


def test_view_baseline_orientation_and_distance():
    T = camera_looking_down(0.12)
    origin = T[:3, 3] * np.array([1.0, 1.0, 0.0])
    across = view_of(T, np.array([0.0, 1.0, 0.0]), origin)  # bead along world y
    along = view_of(T, np.array([1.0, 0.0, 0.0]), origin)
    diagonal = view_of(T, np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0), origin)
    assert across.across == pytest.approx(1.0) and along.across == pytest.approx(0.0)
    assert diagonal.across == pytest.approx(0.5)
    assert across.distance_mm == pytest.approx(120.0) and across.distance_term == pytest.approx(0.2)


def test_default_leaves_frame_profiles_unchanged(frame):
    """The default path is exactly the uncorrected profile (points, then profile_slice)."""
    params = Settings().profiler
    got = profile_frame(frame.depth_m, frame.K, frame.T_world_camera, params,
                        travel_dir=CASE.travel_dir)
    points, y_mm = frame_slice_points(frame.depth_m, frame.K, frame.T_world_camera, params,
                                      travel_dir=CASE.travel_dir)
    points[:, 1] += y_mm
    assert got.ok and got.to_dict() == profile_slice(points, params, y_mm=y_mm).to_dict()
    assert "sensor_raw" not in got.to_dict()


def test_frame_profile_applies_the_configured_correction(frame):
    params = Settings().profiler
    sensor = SensorParams(width=SensorTerms(offset_mm=0.3, across_mm=-0.2))
    raw = profile_frame(frame.depth_m, frame.K, frame.T_world_camera, params,
                        travel_dir=CASE.travel_dir)
    got = profile_frame(frame.depth_m, frame.K, frame.T_world_camera,
                        params.model_copy(update={"sensor": sensor}), travel_dir=CASE.travel_dir)
    assert got.width_mm == pytest.approx(raw.width_mm + 0.3 - 0.2)  # baseline across the bead
    assert got.height_mm == pytest.approx(raw.height_mm)


def _bead(w, h, across, distance, w_ref, h_ref):
    return MeasuredBead(ReferenceBead(None, w_ref, h_ref, "x"), w, h, SensorView(across, distance))


def test_fit_recovers_a_known_correction():
    true = SensorParams(width=SensorTerms(offset_mm=0.4, gain=0.9, across_mm=-0.6,
                                          distance_mm=0.3),
                        height=SensorTerms(offset_mm=0.2, gain=1.1, across_mm=0.1))
    rng = np.random.default_rng(0)
    beads = []
    for _ in range(8):
        w, h = rng.uniform(5, 10), rng.uniform(2, 4)
        view = SensorView(float(rng.integers(2)), float(rng.uniform(90, 140)))
        beads.append(_bead(w, h, view.across, view.distance_mm, true.width.apply(w, view),
                           true.height.apply(h, view)))
    got = fit(beads, ("gain", "across", "distance"))
    assert got.width.gain == pytest.approx(0.9, abs=1e-4)
    assert got.width.across_mm == pytest.approx(-0.6, abs=1e-4)
    assert got.height.distance_mm == pytest.approx(0.0, abs=1e-4)
    assert np.abs(residuals(beads, got)).max() < 1e-3
    offset_only = fit(beads, ())
    assert offset_only.width.gain == 1.0 and offset_only.width.across_mm == 0.0


def test_fit_refuses_too_few_beads_for_its_terms():
    beads = [_bead(7.0 + i, 3.0, i % 2, 100.0 + i, 7.0, 3.0) for i in range(4)]
    with pytest.raises(CalibrationError, match="need at least 5"):
        fit(beads, ("gain", "across", "distance"))


def test_fragment_applies_over_the_defaults_and_over_a_cell_config(tmp_path):
    cal = tmp_path / "CAL.yaml"
    cal.write_text("profiler:\n  shape: parabolic\n  sensor:\n    width:\n      gain: 0.8\n")
    cell = tmp_path / "cell.yaml"
    cell.write_text("profiler:\n  slice_mm: 5.0\n  shape: cosine\ncamera:\n  fps: 60.0\n")
    alone = load_settings(cal)
    assert alone.profiler.sensor.width.gain == 0.8 and alone.profiler.slice_mm == 2.5
    both = load_settings([cell, cal])  # --config cell.yaml --config CAL.yaml
    assert both.profiler.shape == "parabolic" and both.profiler.slice_mm == 5.0
    assert both.camera.fps == 60.0 and both.profiler.sensor.width.gain == 0.8
    assert main(["check-config", str(cal)]) == 0


@pytest.mark.parametrize(("text", "words"), [
    ("profiler:\n  sensor:\n    width:\n      gian: 0.8\n",
     ("CAL.yaml:4", "profiler.sensor.width.gian")),
    ("profiler:\n  sensor:\n    height:\n      gain: 0.0\n",
     ("CAL.yaml:4", "profiler.sensor.height.gain", "0.2")),
    ("profiler:\n  sensor:\n    width:\n      offset_mm: wide\n",
     ("profiler.sensor.width.offset_mm", "number")),
])
def test_a_bad_fragment_is_refused_with_its_file_line_and_key(tmp_path, capsys, text, words):
    cal = tmp_path / "CAL.yaml"
    cal.write_text(text)
    cell = tmp_path / "cell.yaml"
    cell.write_text("camera:\n  fps: 60.0\n")
    for paths in ([cal], [cell, cal]):
        with pytest.raises(ConfigError) as exc:
            load_settings(paths)
        for word in words:
            assert word in str(exc.value), str(exc.value)
    assert main(["profile", "nothing.npz", "--config", str(cell), "--config", str(cal)]) == 2
    assert "profiler.sensor" in capsys.readouterr().err


def test_fitted_area_terms_replace_the_ratio_rule():
    """With reference areas the area has its own correction (a blur conserves the section
    while the width correction takes its wide foot off); without, it follows the ratios."""
    from cellctl.profiler.sensor import AreaTerms

    sensor = SensorParams(width=SensorTerms(offset_mm=-0.5), area=AreaTerms(offset_mm2=0.2,
                                                                           gain=0.95))
    prof = correct(_profile(), sensor, SensorView(1.0, 100.0))
    assert prof.width_mm == pytest.approx(7.5)
    assert prof.area_mm2 == pytest.approx(0.2 + 0.95 * 10.0)
    assert prof.extra["sensor_raw"]["area_mm2"] == 10.0


def test_fit_recovers_the_area_from_reference_areas():
    from cellctl.bead_calibration import area_residuals

    beads = []
    for w, a in ((5.0, 8.0), (6.0, 11.0), (7.0, 15.0), (8.0, 19.0)):
        ref = ReferenceBead(Path("x.npz"), w, 0.3 * w, "x:1", area_mm2=1.02 * a - 0.3)
        beads.append(MeasuredBead(ref, w + 0.2, 0.3 * w, SensorView(1.0, 100.0), a))
    got = fit(beads, ("gain",))
    assert (got.area.offset_mm2, got.area.gain) == pytest.approx((-0.3, 1.02), abs=1e-3)
    assert np.abs(area_residuals(beads, got)).max() < 0.05
    no_areas = [MeasuredBead(ReferenceBead(b.ref.frame, b.ref.width_mm, b.ref.height_mm, "x"), b.width_mm,
                             b.height_mm, b.view, b.area_mm2) for b in beads]
    assert fit(no_areas, ("gain",)).area.identity
