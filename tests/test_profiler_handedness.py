"""A layer-1 bead beside a neighbour on the same layer: the gap between their feet drops to the
layer below, and with the substrate held there every point in it is clipped to height 0.
The profiler must not care which side the neighbour is on."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.profiler import profile_slice
from cellctl.profiler.binning import cross_section
from cellctl.profiler.segment import segment

PITCH, HALF_WIDTH, HEIGHT = 7.0, 3.0, 2.0


def _row(side: int, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """x, z (mm) across a 6 mm bead at 0 and its neighbour at side * 7, both standing on the
    layer below's top (z = 0), with the 1 mm between their feet 2 mm deep; 0.02 mm noise."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(-8.0, 8.0, 3000))
    z = np.full_like(x, -2.0)
    for centre in (0.0, side * PITCH):
        t = (x - centre) / HALF_WIDTH
        on = np.abs(t) < 1.0
        z[on] = HEIGHT * (1.0 - t[on] ** 2)
    return x, z + rng.normal(0.0, 0.02, x.size)


@pytest.mark.parametrize("side", [-1, 1])
def test_the_fit_window_keeps_this_beads_foot_on_the_neighbours_side(side):
    """argmin's first-of-ties put the flat gap's valley at its left end: with the neighbour to
    the right, at this bead's own foot, and the fit window stopped there."""
    x, z = _row(side)
    cs = cross_section(x, z, 0.05, substrate_z=0.0)
    seg = segment(cs.profile, cs.sigma, min_bead_height=0.3, neighbour_hint=side * PITCH)
    assert seg.neighbour is not None and seg.neighbour.side == side
    near_edge = seg.window_right if side > 0 else -seg.window_left
    assert near_edge >= HALF_WIDTH + 0.3  # the middle of the 1 mm gap is 3.5


def test_a_mirrored_slice_measures_the_same_width():
    x, z = _row(1)
    a = profile_slice(np.column_stack([x, np.zeros_like(x), z]), substrate_z_mm=0.0,
                      neighbour_hint_mm=PITCH)
    b = profile_slice(np.column_stack([-x, np.zeros_like(x), z]), substrate_z_mm=0.0,
                      neighbour_hint_mm=-PITCH)
    assert a.ok and b.ok
    assert abs(a.width_mm - b.width_mm) < 0.01
    assert abs(a.width_mm - 2 * HALF_WIDTH) < 0.05


def test_a_bare_axis_beside_a_hinted_neighbour_is_no_bead():
    """The bead not laid here (a clog's gap, a frame too early): with the neighbour hinted,
    the segmentation took the bare layer below for this bead's crest, and a fit of no height
    through it came back as a 0.5 mm wide bead, 0 mm high."""
    x, z = _row(1)
    bare = np.abs(x) < HALF_WIDTH + 0.01
    z[bare] = np.random.default_rng(5).normal(0.0, 0.02, int(bare.sum()))  # the layer below
    prof = profile_slice(np.column_stack([x, np.zeros_like(x), z]), substrate_z_mm=0.0,
                         neighbour_hint_mm=PITCH)
    assert not prof.ok
    assert prof.reason.startswith("no bead on the axis")
