"""The scene raster (cellctl.physics.heightmap): rasterising surfaces, and beads painted onto it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.physics.beads import SHAPES, Surface, unit_section
from cellctl.physics.heightmap import HeightMap, deposit_bead


def cell_xy(hm: HeightMap) -> tuple[np.ndarray, np.ndarray]:
    ny, nx = hm.shape
    x = hm.origin_mm[0] + hm.resolution_mm * np.arange(nx)
    y = hm.origin_mm[1] + hm.resolution_mm * np.arange(ny)
    return np.meshgrid(x, y)


def polyline_distance(x: np.ndarray, y: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance (float64) from points to a polyline: an independent reference."""
    best = np.full(x.shape, np.inf)
    for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:], strict=True):
        dx, dy = bx - ax, by - ay
        t = np.clip(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        best = np.minimum(best, np.hypot(x - ax - t * dx, y - ay - t * dy))
    return best


def expected_bead(shape: str, d: np.ndarray, width: float, height: float) -> np.ndarray:
    half = width / 2
    ratio = min(max(height / half, 1e-3), 1.0)
    return np.where(d < half, height * unit_section(shape, d / half, ratio), 0.0)


def test_empty_from_surface_and_bounds():
    hm = HeightMap.empty((-2.0, 3.0), (1.0, 2.0), 0.1, base_mm=1.5)
    assert hm.shape == (11, 51) and hm.heights_mm.dtype == np.float32
    assert hm.bounds == pytest.approx((-2.0, 3.0, 1.0, 2.0))
    assert np.all(hm.heights_mm == 1.5)
    plane = Surface([], tilt_x_deg=10.0, tilt_y_deg=-5.0, offset_mm=2.0)
    hm = HeightMap.from_surface(plane.z, (-5.0, 5.0), (-4.0, 4.0), 0.25)
    gx, gy = cell_xy(hm)
    assert np.allclose(hm.heights_mm, plane.z(gx, gy), atol=1e-6)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-5, 5, 500), rng.uniform(-4, 4, 500)
    assert np.allclose(hm.z_at(x, y), plane.z(x, y), atol=1e-5)  # bilinear is exact on planes
    assert np.isnan(hm.z_at(np.array([-5.01, 0.0]), np.array([0.0, 4.01]))).all()


def test_z_at_is_bilinear_between_cells():
    hm = HeightMap((0.0, 0.0), 1.0, np.array([[0.0, 1.0], [2.0, 5.0]]))
    assert hm.z_at(0.5, 0.5) == pytest.approx(2.0)  # mean of the four corners
    assert hm.z_at(0.25, 0.0) == pytest.approx(0.25)
    assert hm.z_at(1.0, 1.0) == pytest.approx(5.0)  # the far corner is still inside


@pytest.mark.parametrize("shape", SHAPES)
def test_straight_bead_cross_section_is_the_unit_section(shape):
    """A bead at 30 deg to x: every cell holds base + height * unit_section(d / half-width)."""
    hm = HeightMap.empty((-10.0, 10.0), (-10.0, 10.0), 0.1, base_mm=0.5)
    a = math.radians(30.0)
    pts = np.array([[-8 * math.cos(a), -8 * math.sin(a)], [8 * math.cos(a), 8 * math.sin(a)]])
    deposit_bead(hm, pts, 0.0, 16.0, 0.5, 6.0, 2.0, shape=shape)
    gx, gy = cell_xy(hm)
    d = polyline_distance(gx, gy, pts)
    ref = np.maximum(0.5, 0.5 + expected_bead(shape, d, 6.0, 2.0))
    # near the edge a box jumps and an ellipse is vertical: there float32 distances matter
    sure = np.abs(d - 3.0) > 0.02
    assert np.abs(hm.heights_mm - ref)[sure].max() < 1e-5
    # crest along the axis, nothing beyond the half-width
    assert hm.z_at(0.0, 0.0) == pytest.approx(2.5, abs=1e-5)
    assert np.all(hm.heights_mm[d > 3.0 + 1e-3] == 0.5)


def test_corner_bead_is_a_continuous_swept_section():
    hm = HeightMap.empty((-5.0, 30.0), (-5.0, 30.0), 0.1)
    pts = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0]])  # a 90 deg corner
    deposit_bead(hm, pts, 0.0, 40.0, 0.0, 6.0, 2.0)
    gx, gy = cell_xy(hm)
    d = polyline_distance(gx, gy, pts)
    assert np.abs(hm.heights_mm - expected_bead("parabolic", d, 6.0, 2.0)).max() < 1e-5
    # continuous: neighbouring cells differ by no more than the section's steepest slope allows
    max_slope = 2 * 2.0 / 3.0  # parabola h (1 - (d / w/2)^2) at its edge
    step = max_slope * hm.resolution_mm * (1 + 1e-3)
    h = hm.heights_mm.astype(float)
    assert np.abs(np.diff(h, axis=0)).max() <= step
    assert np.abs(np.diff(h, axis=1)).max() <= step
    # the outside of the corner is a quarter-round: height depends on the radius only
    r = 1.5
    for ang in np.radians([-80.0, -45.0, -10.0]):
        assert hm.z_at(20 + r * math.cos(ang), r * math.sin(ang)) == pytest.approx(
            2.0 * (1 - (r / 3) ** 2), abs=0.01)


def test_painting_s0_s1_paints_only_that_part():
    hm = HeightMap.empty((-5.0, 35.0), (-5.0, 5.0), 0.1)
    line = np.array([[0.0, 0.0], [30.0, 0.0]])
    window = deposit_bead(hm, line, 5.0, 12.0, 0.0, 4.0, 1.0)
    gx, gy = cell_xy(hm)
    assert np.all(hm.heights_mm[(gx < 5.0 - 2.0) | (gx > 12.0 + 2.0)] == 0)
    assert hm.z_at(8.0, 0.0) == pytest.approx(1.0, abs=1e-5)
    assert hm.z_at(12.0 + 1.0, 0.0) == pytest.approx(1.0 * (1 - 0.5**2), abs=1e-5)  # end cap
    assert hm.z_at(4.0, 0.0) == pytest.approx(1.0 * (1 - 0.5**2), abs=1e-5)  # start cap
    # the window returned bounds every change, and is about the part's reach
    changed = np.argwhere(hm.heights_mm != 0)
    rows, cols = window
    assert rows.start <= changed[:, 0].min() and changed[:, 0].max() < rows.stop
    assert cols.start <= changed[:, 1].min() and changed[:, 1].max() < cols.stop
    assert (cols.stop - cols.start) * hm.resolution_mm < 7.0 + 4.0 + 0.5


def test_two_increments_equal_one_painting():
    arc = np.array([[10 * math.cos(t), 10 * math.sin(t)] for t in np.linspace(0, math.pi, 90)])
    once = HeightMap.empty((-15.0, 15.0), (-5.0, 15.0), 0.1)
    steps = HeightMap.empty((-15.0, 15.0), (-5.0, 15.0), 0.1)
    deposit_bead(once, arc, 2.0, 29.0, 0.0, 5.0, 1.5, shape="cosine")
    for s in np.arange(2.0, 29.0, 2.5):
        deposit_bead(steps, arc, s, min(s + 2.5, 29.0), 0.0, 5.0, 1.5, shape="cosine")
    assert np.abs(once.heights_mm - steps.heights_mm).max() < 1e-5
    assert once.heights_mm.max() == pytest.approx(1.5, abs=1e-4)


def test_width_and_height_varying_along_the_bead():
    hm = HeightMap.empty((-5.0, 45.0), (-6.0, 6.0), 0.05)
    line = np.array([[0.0, 0.0], [40.0, 0.0]])
    deposit_bead(hm, line, 0.0, 40.0, 0.0, lambda s: 4.0 + 0.1 * s, lambda s: 1.0 + 0.02 * s)
    for s in (5.0, 20.0, 35.0):
        w, h = 4.0 + 0.1 * s, 1.0 + 0.02 * s
        assert hm.z_at(s, 0.0) == pytest.approx(h, abs=1e-5)  # crest
        assert hm.z_at(s, w / 4) == pytest.approx(h * 0.75, abs=2e-3)  # u = 1/2
        assert hm.z_at(s, w / 2 + 0.1) == 0.0  # just beyond the edge


def test_painting_keeps_the_higher_surface_and_fills_unknown_cells():
    hm = HeightMap.empty((-5.0, 5.0), (-5.0, 5.0), 0.1, base_mm=0.0)
    hm.heights_mm[:, :50] = 3.0  # a wall higher than the bead on the left half
    hm.heights_mm[10, 60] = np.nan  # an unknown cell under the bead
    deposit_bead(hm, np.array([[0.0, -5.0], [0.0, 5.0]]), 0.0, 10.0, 0.0, 4.0, 2.0)
    assert np.all(hm.heights_mm[:, :50] == 3.0)
    assert hm.heights_mm[10, 60] == pytest.approx(2.0 * (1 - (1.0 / 2) ** 2), abs=1e-5)
    assert not np.isnan(hm.heights_mm).any()


def test_refusals():
    hm = HeightMap.empty((0.0, 1.0), (0.0, 1.0), 0.1)
    with pytest.raises(ValueError, match="unknown shape"):
        deposit_bead(hm, np.array([[0.0, 0.0], [1.0, 0.0]]), 0, 1, 0, 1, 1, shape="blob")
    with pytest.raises(ValueError, match="two points"):
        deposit_bead(hm, np.array([[0.0, 0.0]]), 0, 1, 0, 1, 1)
    with pytest.raises(ValueError):
        HeightMap((0.0, 0.0), 0.0, np.zeros((3, 3)))
    before = hm.heights_mm.copy()
    assert deposit_bead(hm, np.array([[0.0, 0.0], [1.0, 0.0]]), 0.6, 0.6, 0, 1, 1) == (
        slice(0, 0), slice(0, 0))
    assert np.array_equal(hm.heights_mm, before)
