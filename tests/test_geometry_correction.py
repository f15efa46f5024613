"""Corrections from the part's geometry (cellctl/control/geometry.py, cellctl/control/fill.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.capture.surface import SurfaceMemory
from cellctl.control.fill import FillParams, PitchReference, fill_scale, neighbour_crest
from cellctl.control.geometry import GeometryCorrection, GeometryParams
from cellctl.control.slices import Ahead
from cellctl.profiler.frame import SliceGeometry

W, H = 6.0, 2.0
AREA = 2.0 / 3.0 * W * H  # 8 mm^2, the parabolic section BEAD_START asks for
ALONG_Y = (0.0, 1.0)


def slice_(layer: int, y: float, top: float, *, z: float = 2.0) -> dict:
    return {"ok": True, "layer": layer, "x_mm": 0.0, "y_mm": y, "z_mm": z, "top_z_mm": top}


def at(x: float, y: float, z: float = H) -> Ahead:
    return Ahead(x, y, z, ALONG_Y)


def test_the_next_layer_fills_what_the_layer_below_lacks() -> None:
    g = GeometryCorrection()
    g.start_bead(1, 0, W, H)
    g.on_slice(slice_(0, 10.0, 2.0))  # right
    g.on_slice(slice_(0, 20.0, 1.0))  # 1 mm low
    g.on_slice(slice_(0, 30.0, 2.5))  # 0.5 mm high
    g.start_bead(2, 1, W, H)
    assert g.scale_at(at(0.0, 10.0)) == pytest.approx(1.0)
    assert g.scale_at(at(0.0, 20.0)) == pytest.approx((3.0 / 2.0) ** 2)  # h goes as sqrt(area)
    assert g.scale_at(at(0.0, 30.0)) == pytest.approx((1.5 / 2.0) ** 2)
    assert g.scale_at(at(0.0, 50.0)) == 1.0  # nothing measured within reach
    g.on_slice(slice_(0, 40.0, -3.0))  # 5 mm low: more than the bounds allow
    assert g.scale_at(at(0.0, 40.0)) == GeometryParams().max_scale


def test_the_first_layer_has_nothing_to_learn_from() -> None:
    g = GeometryCorrection()
    g.start_bead(1, 0, W, H)
    assert g.scale_at(at(0.0, 0.0)) == 1.0


# --- fill beside the neighbour ------------------------------------------------------------------

def parabola(x: np.ndarray, centre: float, width: float = W, height: float = H) -> np.ndarray:
    return height * np.clip(1.0 - (2.0 * (x - centre) / width) ** 2, 0.0, None)


class Row:
    """Beads along y laid one after another, each one's slices measuring the surface so far
    (as the previous bead's frames do) into the memory the correction reads."""

    def __init__(self, fill: FillParams | None = None) -> None:
        self.memory = SurfaceMemory()
        self.g = GeometryCorrection(GeometryParams(fill=fill or FillParams()),
                                    surface=self.memory, layer_to_layer=False)
        self.beads: list[tuple[float, float, float]] = []  # (centre, width, height)
        self.x = np.arange(-15.0, 15.0, 0.1)

    def surface(self, x: np.ndarray) -> np.ndarray:
        z = np.zeros_like(x)
        for c, w, h in self.beads:
            z = np.maximum(z, parabola(x, c, w, h))
        return z

    def lay(self, bead_id: int, centre: float, area_scale: float = 1.0) -> list[float]:
        """Lay a bead at x = centre; returns the fill scales the correction asked for."""
        self.g.start_bead(bead_id, 0, W, H)
        scales = [self.g.scale_at(at(centre, y)) for y in np.arange(2.0, 38.0, 0.6)]
        k = np.sqrt(area_scale)
        self.beads.append((centre, W * k, H * k))
        for y in np.arange(0.0, 40.0, 2.5):
            geom = SliceGeometry(np.array([centre / 1000, y / 1000, 0.0]), np.array([0.0, 1.0, 0.0]),
                                 np.array([1.0, 0.0, 0.0]), 0.00025, 0.015)
            self.memory.add(bead_id, 0, geom, (self.x, self.surface(centre + self.x)))
        self.g.end_bead()
        self.memory.close(bead_id)
        return scales


def test_a_row_at_its_planned_pitch_is_left_alone() -> None:
    row = Row()
    for i in range(5):
        assert np.allclose(row.lay(i + 1, 5.0 * i), 1.0)
    assert row.g.pitch.pitch_mm == pytest.approx(5.0, abs=0.1)  # learned from the beads


def test_a_bead_laid_off_its_pitch_gets_the_strip_that_differs() -> None:
    for shift in (1.5, -2.0):  # a gap, crowding
        row = Row()
        row.lay(1, 0.0)
        row.lay(2, 5.0)  # the plan: 5 mm
        scales = row.lay(3, 10.0 + shift)
        expected = 1.0 + H * shift / AREA  # 1.375 beside the gap, 0.5 crowded
        assert np.median(scales) == pytest.approx(expected, abs=0.03), shift
        (cause, factor, detail), *_ = row.g.corrections  # recorded with its cause, once
        assert cause == "fill" and factor == pytest.approx(expected, abs=0.03)
        assert "bead 3" in detail and "planned pitch 5.0" in detail
        row.g.corrections.clear()
        row.lay(4, 15.0 + shift)  # bead 3's pitch is learnt now, when the next one starts
        assert row.g.pitch.pitch_mm == pytest.approx(5.0, abs=0.1)  # a defect is not the plan


def test_beside_a_widened_neighbour_the_next_bead_lays_half_its_excess_less() -> None:
    row = Row()
    row.lay(1, 0.0)
    row.lay(2, 5.0)
    wide = float(np.median(row.lay(3, 11.5)))  # widened to close a 1.5 mm gap
    scales = row.lay(4, 16.5)  # at the planned pitch from it
    assert np.median(scales) == pytest.approx(1.0 - 0.5 * (wide - 1.0), abs=0.02)
    thin = Row()  # a neighbour thin for another cause (a clog) is not passed on
    thin.lay(1, 0.0)
    thin.lay(2, 5.0, area_scale=0.5)
    assert np.allclose(thin.lay(3, 10.0), 1.0)


def test_the_first_bead_and_the_first_pair_are_not_corrected() -> None:
    row = Row()
    assert np.allclose(row.lay(1, 0.0), 1.0)  # no neighbour
    assert np.allclose(row.lay(2, 6.5), 1.0)  # nothing to compare its pitch with yet


def test_a_configured_pitch_is_the_plan_from_the_first_pair() -> None:
    row = Row(FillParams(pitch_mm=5.0))
    row.lay(1, 0.0)
    assert np.median(row.lay(2, 6.5)) == pytest.approx(1.375, abs=0.03)


def test_the_correction_is_bounded() -> None:
    row = Row(FillParams(max_scale=1.2))
    row.lay(1, 0.0)
    row.lay(2, 5.0)
    assert max(row.lay(3, 13.0)) == pytest.approx(1.2)


def test_the_neighbours_crest_is_the_nearest_top_not_the_tallest() -> None:
    u = np.arange(-12.0, 12.0, 0.1)
    before = np.maximum(parabola(u, -5.0, 5.0, 1.8), parabola(u, -10.0, 7.0, 2.4))
    assert neighbour_crest(u, before, W, H) == pytest.approx(5.0, abs=0.15)
    unseen = before.copy()
    unseen[np.abs(u + 5.0) > 3.0] = np.nan  # only the neighbour seen: still found
    assert neighbour_crest(u, unseen, W, H) == pytest.approx(5.0, abs=0.15)
    assert neighbour_crest(u, np.zeros_like(u), W, H) is None  # nothing standing
    assert neighbour_crest(u, parabola(u, 0.5), W, H) is None  # on the path: a crossing


def test_pitch_errors_within_the_dead_band_are_left_alone() -> None:
    p = FillParams()
    assert fill_scale(5.8, 5.0, 0.0, W, H, AREA, p) == 1.0  # 0.8 mm < 15 % of 6 mm
    assert fill_scale(6.0, 5.0, 0.0, W, H, AREA, p) == pytest.approx(1.0 + H * 1.0 / AREA)
    ref = PitchReference()
    for pitch in (5.0, 6.5, 6.5, 5.2, 3.0):
        ref.learn(pitch, 0.6)
    assert ref.pitch_mm == pytest.approx(5.1)  # 6.5 and 3.0 were defects


def test_a_step_that_must_write_at_once_keeps_the_fill_factor_last_read() -> None:
    """The step a slice kicks does not read the neighbour again (that costs more than the
    rest of the step): it keeps the factor last read, and the next tick reads afresh."""
    row = Row()
    row.lay(1, 0.0)
    row.lay(2, 5.0)
    row.g.start_bead(3, 0, W, H)
    fresh = [row.g.scale_at(at(11.5, y)) for y in np.arange(2.0, 20.0, 0.6)]
    assert fresh[-1] == pytest.approx(1.375, abs=0.03)  # beside the gap, read
    row.g.fill_factor = 0.9  # as if the last reading had said so
    assert row.g.scale_at(at(11.5, 20.6), refresh=False) == pytest.approx(0.9)
    assert row.g.scale_at(at(11.5, 21.2)) == pytest.approx(1.375, abs=0.03)  # read again
    row.g.end_bead()
    row.g.start_bead(4, 0, W, H)  # a new bead has read nothing yet: it reads, kept or not
    assert row.g.scale_at(at(16.5, 1.0), refresh=False) == 1.0
