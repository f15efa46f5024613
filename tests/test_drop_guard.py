"""The smear guard (cellctl.profiler.drop_guard): a bead of a later layer beside a gap below
the layer it stands on, seen through a camera that smears depth across the step."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.profiler import profile_slice
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.sensor import SensorParams
from cellctl.profiler.shapes import PARABOLIC

SIGMA_MM = 0.27  # the simulated cell's sensor model: 1 px of blur at 12 cm


def _slice(width: float = 6.0, height: float = 2.0, gap: tuple[float, float] | None = (3.0, 4.0),
           floor: float = -2.0, seed: int = 0) -> np.ndarray:
    """Points of a parabolic bead standing on z = 0, with a gap down to `floor` from gap[0] to
    gap[1] beside either edge (the valley between two beads of the layer below), the surface
    smeared by a Gaussian of SIGMA_MM across the bead, sampled every 0.27 mm in 9 rows."""
    fine = np.arange(-12.0, 12.0, 0.01)
    t = fine / (0.5 * width)
    surface = np.where(np.abs(t) < 1.0, height * (1.0 - t * t), 0.0)
    if gap is not None:
        surface[(np.abs(fine) >= gap[0]) & (np.abs(fine) <= gap[1])] = floor
    k = np.arange(-300, 301) * 0.01
    kernel = np.exp(-0.5 * (k / SIGMA_MM) ** 2)
    smeared = np.convolve(surface, kernel / kernel.sum(), mode="same")
    rng = np.random.default_rng(seed)
    x = np.arange(-10.0, 10.0, 0.27) + rng.uniform(0.0, 0.27)
    rows = [np.column_stack([x, np.full_like(x, y), np.interp(x, fine, smeared)])
            for y in np.linspace(-1.25, 1.25, 9)]
    pts = np.concatenate(rows)
    pts[:, 2] += 0.01 * rng.standard_normal(len(pts))
    return pts


def test_the_flank_beside_a_gap_below_is_left_out_and_the_edges_come_back():
    """Without the guard the smeared gap pulls both edges in (the simulated cell's layer 1
    read 0.13 mm narrow); with the camera's smear guarded, the edges come back to within
    0.07 mm of where they were laid (a smeared point just inside an edge that reads below the
    layer still counts as 'no bead': drop_guard.py), a third of the error or less."""
    widths = {}
    for guard in (0.0, 2.5 * SIGMA_MM):
        w = [profile_slice(_slice(seed=s), shape=PARABOLIC, substrate_z_mm=0.0,
                           drop_guard_mm=guard).width_mm for s in range(5)]
        widths[guard] = np.array(w)
    unguarded, guarded = 6.0 - widths[0.0], np.abs(widths[2.5 * SIGMA_MM] - 6.0)
    assert np.all(unguarded > 0.09)
    assert np.all(guarded < 0.07)
    assert guarded.mean() < 0.4 * unguarded.mean()


@pytest.mark.parametrize("gap", [None, (3.0, 4.0)])
def test_without_a_held_substrate_or_a_gap_nothing_changes(gap):
    """Layer 0 (no held substrate) and a later layer with no gap beside: the guard finds no
    drop and the slice reads exactly as without it."""
    pts = _slice(gap=gap, floor=0.0)
    held = None if gap is None else 0.0
    a = profile_slice(pts, shape=PARABOLIC, substrate_z_mm=held)
    b = profile_slice(pts, shape=PARABOLIC, substrate_z_mm=held, drop_guard_mm=1.0)
    assert (a.width_mm, a.height_mm, a.area_mm2) == (b.width_mm, b.height_mm, b.area_mm2)


def test_the_guard_is_the_cameras_smear_at_the_slice_distance():
    sensor = SensorParams()
    K = np.array([[447.0, 0.0, 424.0], [0.0, 447.0, 240.0], [0.0, 0.0, 1.0]])
    assert sensor.guard_mm(K, 122.0) == pytest.approx(2.5 * 122.0 / 447.0)
    assert SensorParams(smear_px=0.0).guard_mm(K, 122.0) == 0.0
    assert ProfilerParams().sensor.identity  # the guard is no correction of the sizes
