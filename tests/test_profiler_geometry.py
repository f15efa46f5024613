"""The fit method's geometry on beads with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import PRESETS, ProfilerParams, profile_cloud, profile_slice
from tests.conftest import bead_slice


@pytest.mark.parametrize("shape", ["parabolic", "cosine", "elliptical"])
def test_rounded_bead_with_its_shape_is_measured_below_the_point_spacing(rng, shape):
    errors = []
    for width in (4.5, 7.0, 10.0):
        height = 0.42 * width
        pts = bead_slice(rng, shape, width, height, centre=0.3, spacing_mm=0.5, noise_mm=0.1)
        prof = profile_slice(pts, shape=PRESETS[shape])
        assert prof.ok, prof.reason
        errors.append(prof.width_mm - width)
        assert abs(prof.height_mm - height) < 0.1
        assert abs(prof.centre_mm - 0.3) < 0.1
    # The thesis's error was quantised to the 0.5 mm spacing; this must be far below it.
    assert np.sqrt(np.mean(np.square(errors))) < 0.12


def test_noise_free_parabola_is_exact(rng):
    pts = bead_slice(rng, "parabolic", 7.0, 3.0, spacing_mm=0.5, noise_mm=0.0)
    prof = profile_slice(pts, shape=PRESETS["parabolic"])
    assert prof.width_mm == pytest.approx(7.0, abs=0.01)
    assert prof.height_mm == pytest.approx(3.0, abs=0.01)
    assert prof.area_mm2 == pytest.approx(2 / 3 * 7.0 * 3.0, rel=0.005)


def test_learnt_shape_is_the_beads_family(rng):
    for shape, q in (("parabolic", 1.0), ("cosine", 1.0), ("elliptical", 0.5)):
        pts = sample(Surface([Bead(shape, 7.0, 3.0)]), 0.0, 25.0,
                     Sampling(spacing_mm=0.25, noise_mm=0.08), rng)
        profiles = profile_cloud(pts)
        assert len(profiles) == 10
        assert all(p.ok for p in profiles)
        assert {p.extra.get("shape_q") for p in profiles} == {q}
        widths = np.array([p.width_mm for p in profiles])
        assert np.abs(widths - 7.0).max() < 0.15, (shape, widths)


def test_cosine_is_not_mistaken_for_a_parabola(rng):
    pts = sample(Surface([Bead("cosine", 8.0, 3.0)]), 0.0, 25.0,
                 Sampling(spacing_mm=0.25, noise_mm=0.05), rng)
    profiles = profile_cloud(pts)
    assert profiles[0].shape == "cosine"
    # a parabola fitted to a cosine bead would be ~0.25 mm narrow
    assert abs(np.mean([p.width_mm for p in profiles]) - 8.0) < 0.05


def test_mean_height_is_the_thesis_quarter_inset_mean(rng):
    pts = bead_slice(rng, "parabolic", 8.0, 3.0, spacing_mm=0.25, noise_mm=0.0)
    prof = profile_slice(pts, shape=PRESETS["parabolic"])
    # mean of 3(1-u^2) over |u| <= 1/2 is 3 * (1 - 1/12)
    assert prof.mean_height_mm == pytest.approx(3.0 * 11 / 12, abs=0.03)
    assert prof.height_mm > prof.mean_height_mm


def test_previous_slice_only_warm_starts(rng):
    pts = bead_slice(rng, "parabolic", 7.0, 3.0, spacing_mm=0.5, noise_mm=0.1)
    cold = profile_slice(pts, shape=PRESETS["parabolic"])
    warm = profile_slice(pts, shape=PRESETS["parabolic"], previous=cold)
    assert warm.width_mm == pytest.approx(cold.width_mm, abs=0.01)


def test_gradient_method_is_the_thesis_baseline(rng):
    pts = bead_slice(rng, "parabolic", 7.0, 3.0, spacing_mm=0.5, noise_mm=0.0)
    prof = profile_slice(pts, ProfilerParams(method="gradient"))
    assert prof.ok and prof.method == "gradient"
    # its edges sit on sample columns
    pitch = 0.5
    for edge in (prof.left_edge_mm, prof.right_edge_mm):
        frac = ((edge - pts[:, 0].min()) / pitch) % 1.0
        assert min(frac, 1 - frac) < 1e-6
