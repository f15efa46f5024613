"""The bead's own section beside a neighbour (cellctl/capture/surface.py): the surface after
it minus the previous bead's measurement of the surface before."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.capture.surface import SurfaceMemory
from cellctl.profiler.frame import SliceGeometry

X = np.arange(-15.0, 15.0 + 1e-9, 0.25)  # the profile bins across, mm


def _geometry(x_mm: float, y_mm: float) -> SliceGeometry:
    """A slice across a bead running along +y at world (x, y) on the substrate."""
    return SliceGeometry(np.array([x_mm, y_mm, 0.0]) / 1000.0, np.array([0.0, 1.0, 0.0]),
                         np.array([1.0, 0.0, 0.0]), 0.00125, 0.015)


def _parabola(x: np.ndarray, centre: float, width: float, height: float) -> np.ndarray:
    u = (x - centre) / (0.5 * width)
    return np.where(np.abs(u) < 1, height * (1 - u**2), 0.0)


def _remember_neighbour(mem: SurfaceMemory, at_x: float, *, shadow: tuple[float, float] | None
                        = None) -> None:
    """Bead 1 along y at x = at_x, measured every 2.5 mm; bins in `shadow` (across, relative
    to that bead) unseen."""
    for y in np.arange(0.0, 40.0, 2.5):
        z = _parabola(X, 0.0, 6.0, 2.0)
        keep = np.ones_like(X, bool) if shadow is None else ~((X > shadow[0]) & (X < shadow[1]))
        mem.add(1, 0, _geometry(at_x, y), (X[keep], z[keep]))
    mem.close(1)


def test_beside_an_overlapping_neighbour_the_own_section_is_what_was_added() -> None:
    mem = SurfaceMemory()
    _remember_neighbour(mem, 0.0)
    # bead 2 at x = 5 (a 6 mm bead at a 5 mm pitch): whatever it deposited on top of bead 1
    deposit = _parabola(X, 0.0, 6.4, 1.9) + _parabola(X, -2.8, 1.5, 0.4)  # some flowed over
    before_here = _parabola(X + 5.0, 0.0, 6.0, 2.0)  # bead 1 seen from bead 2's slice
    after = before_here + deposit
    own = mem.own_area(0, _geometry(5.0, 20.0), (X, after), (-3.2, 3.2))
    added = np.trapezoid(deposit[np.abs(X) <= 4.7], X[np.abs(X) <= 4.7])
    assert own == pytest.approx(added, rel=1e-3)
    # the profiler's view (everything above the substrate between the edges) is not it
    naive = np.trapezoid(after[np.abs(X) <= 3.2], X[np.abs(X) <= 3.2])
    assert abs(naive - added) > 0.03 * added


def test_what_the_neighbours_frames_did_not_see_is_interpolated() -> None:
    mem = SurfaceMemory()
    _remember_neighbour(mem, 0.0, shadow=(3.5, 8.0))  # its stereo shadow, where bead 2 goes
    deposit = _parabola(X, 0.0, 6.0, 2.0)
    after = _parabola(X + 5.0, 0.0, 6.0, 2.0) + deposit
    own = mem.own_area(0, _geometry(5.0, 20.0), (X, after), (-3.0, 3.0))
    assert own == pytest.approx(np.trapezoid(deposit, X), rel=0.02)


def test_no_neighbour_or_one_seen_from_one_side_only_leaves_the_profilers_area() -> None:
    mem = SurfaceMemory()
    section = (X, _parabola(X, 0.0, 6.0, 2.0))
    assert mem.own_area(0, _geometry(5.0, 20.0), section, (-3.0, 3.0)) is None  # first bead
    _remember_neighbour(mem, 0.0)
    assert mem.own_area(1, _geometry(5.0, 20.0), section, (-3.0, 3.0)) is None  # other layer
    assert mem.own_area(0, _geometry(60.0, 20.0), section, (-3.0, 3.0)) is None  # far away
    # the neighbour's slices reach only to x = 0 + 15: a bead at x = 16 is seen on one side
    assert mem.own_area(0, _geometry(16.0, 20.0), section, (-3.0, 3.0)) is None


def test_only_the_previous_bead_is_the_surface_before() -> None:
    """Bead 1's frames saw the bare substrate where bead 2 now lies; once bead 2 is finished,
    bead 3 beside it must subtract bead 2, not bead 1's older view."""
    mem = SurfaceMemory()
    _remember_neighbour(mem, 0.0)
    for y in np.arange(0.0, 40.0, 2.5):  # bead 2 at x = 5, as its own slices measured it
        z = _parabola(X, 0.0, 6.0, 2.0) + _parabola(X + 5.0, 0.0, 6.0, 2.0)
        mem.add(2, 0, _geometry(5.0, y), (X, z))
    mem.close(2)
    deposit = _parabola(X, 0.0, 6.0, 2.0)
    after = _parabola(X + 5.0, 0.0, 6.0, 2.0) + _parabola(X + 10.0, 0.0, 6.0, 2.0) + deposit
    own = mem.own_area(0, _geometry(10.0, 20.0), (X, after), (-3.0, 3.0))
    assert own == pytest.approx(np.trapezoid(deposit[np.abs(X) <= 4.5], X[np.abs(X) <= 4.5]),
                                rel=1e-3)


def test_the_neighbours_end_caps_are_not_remembered() -> None:
    """A slice within a bead width of a bead's start or end reads its cap, not a section:
    the bead beside it is compared with no neighbour there rather than with the cap."""
    mem = SurfaceMemory()
    for s in np.arange(0.0, 50.0 + 1e-9, 2.5):
        mem.add(1, 0, _geometry(0.0, s), (X, _parabola(X, 0.0, 6.0, 2.0)), s_mm=s)
    mem.close(1, length_mm=50.0, cap_mm=6.0)
    ys = np.array([0.0, 2.5, 5.0, 7.5, 25.0, 42.5, 45.0, 50.0])
    z = mem.before_at(0, np.column_stack([np.zeros_like(ys), ys]))
    seen = np.isfinite(z)
    # within 1.5 mm (MATCH_MM) of a kept slice (7.5 ... 42.5 mm) counts; the caps do not
    assert seen.tolist() == [False, False, False, True, True, True, False, False]
    assert z[seen] == pytest.approx(2.0)
