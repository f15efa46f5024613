"""Fill state against the neighbouring bead."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import PARABOLIC, profile_slice


def _pair(rng, pitch, groove_fill=0.0, hint=None, shape=None):
    surface = Surface([Bead("parabolic", 7.0, 3.0, 0.0), Bead("parabolic", 7.0, 3.0, pitch)],
                      groove_fill_mm=groove_fill)
    pts = sample(surface, 0.0, 2.5, Sampling(spacing_mm=0.25, noise_mm=0.08), rng)
    return profile_slice(pts, neighbour_hint_mm=hint, shape=shape)


def test_single_bead(rng):
    pts = sample(Surface([Bead("parabolic", 7.0, 3.0)]), 0.0, 2.5, Sampling(), rng)
    prof = profile_slice(pts)
    assert prof.fill == "single" and prof.fill_ratio is None


def test_gap_is_under(rng):
    prof = _pair(rng, 8.5)
    assert prof.fill == "under" and prof.fill_ratio < 0.1
    assert prof.neighbour_side == "right"
    assert abs(prof.width_mm - 7.0) < 0.15  # the neighbour does not widen this bead


def test_proper_overlap_is_normal_and_width_is_this_beads_own(rng):
    prof = _pair(rng, -5.0)  # ratio 1 - (2.5/3.5)^2 = 0.49
    assert prof.fill == "normal"
    assert abs(prof.fill_ratio - 0.49) < 0.08
    assert prof.neighbour_side == "left"
    # With the bead's shape known (learnt along the bead), the contact edge hidden under the
    # neighbour is extrapolated from the visible flank.
    prof = _pair(rng, -5.0, shape=PARABOLIC)
    assert abs(prof.width_mm - 7.0) < 0.2


def test_deep_groove_is_under(rng):
    prof = _pair(rng, 6.8)  # ratio 1 - (3.4/3.5)^2 = 0.056
    assert prof.fill == "under"


def test_crowding_plateau_is_over_given_the_neighbour_position(rng):
    prof = _pair(rng, 3.5, groove_fill=2.9, hint=3.5)
    assert prof.fill == "over" and prof.fill_ratio >= 0.9


def test_ridge_is_over_given_the_neighbour_position(rng):
    prof = _pair(rng, 3.5, groove_fill=3.3, hint=3.5)
    assert prof.fill == "over"


def test_a_neighbour_hint_on_the_bead_itself_is_ignored() -> None:
    """A hint within two bins of the bead's own axis names no side neighbour: the slice is
    measured as without one (it used to fail with an unbound local)."""
    rng = np.random.default_rng(4)
    surface = Surface([Bead("parabolic", 6.0, 2.0)])
    pts = sample(surface, -1.25, 1.25, Sampling(spacing_mm=0.3, noise_mm=0.02), rng)
    alone = profile_slice(pts)
    hinted = profile_slice(pts, neighbour_hint_mm=0.01)
    assert hinted.ok and hinted.width_mm == pytest.approx(alone.width_mm)
    assert hinted.fill == alone.fill
