"""Wild points, holes, yaw, a tilted substrate, and inputs with no bead at all."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import PRESETS, ProfilerParams, profile_slice
from tests.conftest import bead_slice


def _one(rng, bead_yaw_deg=0.0, **kw):
    surface_kw = {k: kw.pop(k) for k in ("tilt_x_deg", "tilt_y_deg", "offset_mm") if k in kw}
    bead = Bead("parabolic", 7.0, 3.0, yaw_deg=bead_yaw_deg)
    pts = sample(Surface([bead], **surface_kw), 0.0, 2.5,
                 Sampling(spacing_mm=0.25, noise_mm=0.08, **kw), rng)
    return profile_slice(pts, shape=PRESETS["parabolic"])


def test_wild_points_do_not_move_the_edges(rng):
    prof = _one(rng, outliers=0.02, outlier_range_mm=(-20.0, 30.0))
    assert prof.ok and abs(prof.width_mm - 7.0) < 0.1 and abs(prof.height_mm - 3.0) < 0.05


def test_holes_are_ignored(rng):
    prof = _one(rng, holes=0.1)
    assert prof.ok and abs(prof.width_mm - 7.0) < 0.1


def test_sampling_grid_at_an_angle_to_the_bead(rng):
    prof = _one(rng, yaw_deg=5.0)
    assert prof.ok and abs(prof.yaw_deg) < 1.0 and abs(prof.width_mm - 7.0) < 0.1


def test_bead_at_an_angle_to_the_frame_is_measured_across_its_axis(rng):
    prof = _one(rng, bead_yaw_deg=5.0)
    assert prof.ok
    assert abs(prof.yaw_deg - 5.0) < 1.0
    assert abs(prof.width_mm - 7.0) < 0.1  # not 7 / cos(5 deg) = 7.027 ... and not smeared


def test_tilted_and_offset_substrate(rng):
    prof = _one(rng, tilt_x_deg=1.5, tilt_y_deg=-1.0, offset_mm=0.8)
    assert prof.ok
    assert abs(prof.width_mm - 7.0) < 0.1 and abs(prof.height_mm - 3.0) < 0.06
    assert prof.extra["substrate_tilt_deg"] == pytest.approx(1.5, abs=0.2)


@pytest.mark.parametrize("case", ["flat", "noise only", "too few", "all nan", "one column"])
def test_no_bead_is_reported_never_made_up(rng, case):
    x, y = np.meshgrid(np.arange(-15, 15, 0.5), np.arange(0, 2.5, 0.5))
    x, y = x.ravel(), y.ravel()
    z = np.zeros_like(x)
    if case == "noise only":
        z = rng.normal(0, 0.05, x.size)
    pts = np.column_stack([x, y, z])
    if case == "too few":
        pts = pts[:7]
    if case == "all nan":
        pts[:] = np.nan
    if case == "one column":
        pts[:, 0] = 1.0
    for method in ("fit", "gradient"):
        prof = profile_slice(pts, ProfilerParams(method=method))
        assert not prof.ok
        assert prof.reason
        assert prof.width_mm is None and prof.height_mm is None


def test_bad_array_shape_is_explained():
    prof = profile_slice(np.zeros((10, 2)))
    assert not prof.ok and "(N, 3)" in prof.reason


def test_kilometre_coordinates_are_refused(rng):
    pts = bead_slice(rng) * 1e7
    prof = profile_slice(pts)
    assert not prof.ok and "mm" in prof.reason


def test_result_has_no_nan(rng):
    prof = profile_slice(bead_slice(rng, noise_mm=0.15, spacing_mm=0.5))
    for key, value in prof.to_dict().items():
        if isinstance(value, float):
            assert math.isfinite(value), key


def test_a_flat_slice_whose_heights_differ_by_a_subnormal_number_is_measured_quietly():
    """Hypothesis found it: z spanning 5e-324 made the binning's sort key 0 * inf = NaN (a
    RuntimeWarning, and a sort on NaN keys)."""
    import warnings

    from cellctl.profiler.binning import cross_section

    x = np.linspace(-5.0, 5.0, 200)
    z = np.zeros_like(x)
    z[7] = 5e-324
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        section = cross_section(x, z, 0.25)
    assert np.all(np.isfinite(section.h))


def test_a_bead_on_the_layer_below_is_measured_from_sparse_quantised_points():
    """CI (clog scenario, CONTROL_STALE): a layer-1 bead beside the layer-0 beads still bare,
    whose valleys reach the plate 2 mm below its base. Its points were sparse (one or two to a
    bin) and its depth quantised, so their scatter about the bin medians was exactly 0 and
    the noise came from a line through those valleys: 2 mm, a segmentation threshold above
    the bead, and 'the cross-section model did not converge' on slice after slice. These are
    that slice's points (x across the bead, z above its base, in mm), from the clog run."""
    from pathlib import Path

    from cellctl.profiler.binning import cross_section

    data = np.load(Path(__file__).parent / "data" / "layer1_sparse_slice.npz")
    x, z = data["x_mm"], data["z_mm"]
    section = cross_section(x, z, float(data["bin_width_mm"]), substrate_z=0.0)
    assert 0.01 <= section.sigma < 0.2  # it was 1.98 mm
    prof = profile_slice(np.column_stack([x, np.zeros_like(x), z]), substrate_z_mm=0.0)
    assert prof.ok, prof.reason
    assert abs(prof.width_mm - 6.0) < 0.4 and abs(prof.height_mm - 2.0) < 0.2


def test_a_held_substrate_takes_the_cameras_noise_where_bin_mates_agree():
    """Depth in 0.1 mm units with neighbouring points alike (a stereo matcher's window): over
    half the bin-mates' differences are exactly 0 and the noise read its 0.01 mm floor, in 86 %
    of the simulated cell's layer-1 slices through the stereo camera. profiler.sensor.noise_mm
    (the calibration's measure of the camera) is then the least the slice assumes."""
    from cellctl.profiler.binning import cross_section
    from cellctl.profiler.sensor import SensorParams

    rng = np.random.default_rng(2)
    x = np.repeat(np.linspace(-6.0, 6.0, 240), 6)  # six image rows see each column alike
    z = np.where(np.abs(x) < 3.0, 2.0 * (1.0 - (x / 3.0) ** 2), -2.0)
    z = np.round((z + np.repeat(rng.normal(0.0, 0.1, 240), 6)) / 0.1) * 0.1
    assert cross_section(x, z, 0.05, substrate_z=0.0).sigma == pytest.approx(0.01)
    assert cross_section(x, z, 0.05, substrate_z=0.0, noise_floor=0.1).sigma == 0.1
    assert cross_section(x, z, 0.05, noise_floor=0.1).sigma != 0.1  # a seen substrate: its own
    pts = np.column_stack([x, np.zeros_like(x), z])
    params = ProfilerParams(sensor=SensorParams(noise_mm=0.1))
    assert profile_slice(pts, params, substrate_z_mm=0.0).extra["noise_mm"] == 0.1
    assert profile_slice(pts, substrate_z_mm=0.0).extra["noise_mm"] == pytest.approx(0.01)
