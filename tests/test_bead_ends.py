"""Slices near a bead's start or end (cellctl/capture/bead_ends.py): the section that is
there, or ok: false with a reason naming the end; never a width nobody laid."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.capture.bead_ends import (
    UNIFORM_MM,
    beside_reason,
    halves,
    near_end,
    past_end,
    uniform_reason,
)
from cellctl.profiler.frame import SliceGeometry
from cellctl.profiler.result import SliceProfile, failed


def _geometry(y_mm: float, half_along_mm: float = 1.25) -> SliceGeometry:
    return SliceGeometry(np.array([0.0, y_mm, 0.0]) / 1000.0, np.array([0.0, 1.0, 0.0]),
                         np.array([1.0, 0.0, 0.0]), half_along_mm / 1000.0, 0.015)


def test_a_mark_within_a_bead_width_of_an_end_is_near_it() -> None:
    assert near_end(0.0, None, 6.0) == "start" and near_end(5.9, None, 6.0) == "start"
    assert near_end(6.0, None, 6.0) is None  # the end not known yet: not near it
    assert near_end(44.0, 6.0, 6.0) is None and near_end(45.0, 5.0, 6.0) == "end"
    assert near_end(3.0, 1.0, 0.0) is None  # no target width: no ends to speak of


def test_a_slice_reaching_past_an_end_names_the_cap() -> None:
    assert "1.25 mm before the bead's start" in past_end(_geometry(0.0), 0.0, None, "start")
    assert past_end(_geometry(2.5), 2.5, None, "start") is None
    why = past_end(_geometry(50.0), 50.0, 50.0, "end")
    assert why is not None and "1.25 mm past the bead's end (the end cap" in why
    assert past_end(_geometry(47.5), 47.5, 50.0, "end") is None


def test_the_halves_cover_the_slice_along() -> None:
    g = _geometry(10.0)
    a, b = halves(g)
    assert a.half_along_m == b.half_along_m == pytest.approx(g.half_along_m / 2)
    assert 1000 * a.origin[1] == pytest.approx(9.375) and 1000 * b.origin[1] == pytest.approx(10.625)
    assert np.array_equal(a.across, g.across) and a.half_across_m == g.half_across_m


def _ok(width: float) -> SliceProfile:
    return SliceProfile(ok=True, width_mm=width, height_mm=2.0)


def test_halves_that_disagree_are_no_section() -> None:
    assert uniform_reason("end", _ok(6.0), _ok(6.0 + UNIFORM_MM - 0.01)) is None
    why = uniform_reason("end", _ok(6.2), _ok(7.9))
    assert why is not None and why.startswith("bead end: the section changes along the slice")
    why = uniform_reason("start", _ok(6.0), failed("no bead", method="fit"))
    assert why is not None and "start cap" in why and "no bead" in why


def _edges(left: float, right: float) -> SliceProfile:
    return SliceProfile(ok=True, width_mm=right - left, height_mm=2.0, left_edge_mm=left,
                        right_edge_mm=right)


def test_a_start_run_together_with_the_bead_besides_end_is_not_this_beads_section() -> None:
    """CI, flow-drift: at s = 2.5 mm a start read 8.37 mm (centre +0.24) where it laid 6.95:
    the bead 7 mm beside it had ended in an 8.65 mm blob, and the two ran together."""
    merged = _edges(0.24 - 4.18, 0.24 + 4.18)
    why = beside_reason("start", merged, 7.0)
    assert why is not None and why.startswith("bead start: the section reaches 0.92 mm past")
    assert beside_reason("start", _edges(-3.0, 4.4), -7.0) is None  # wide away from it
    assert "past the midline" in beside_reason("end", _edges(-4.0, 2.9), -7.0)
    assert beside_reason("start", _edges(-3.4, 3.4), 7.0) is None  # its own, however wide
    assert beside_reason("start", merged, None) is None  # no bead beside
    assert beside_reason("start", failed("no bead", method="fit"), 7.0) is None
