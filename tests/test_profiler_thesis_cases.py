"""The thesis's rectangular test line: exact where the data allow it."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.evaluation.thesis import load_thesis_tables
from cellctl.profiler import ProfilerParams, profile_slice, profile_slices
from cellctl.sim.thesis_cases import thesis_slices


def _fit(slices):
    return profile_slices([(s.y_mm, s.points) for s in slices])


def test_centred_line_is_exact(rng):
    for s, p in zip(thesis_slices("straight", 0.5, False, rng),
                    _fit(thesis_slices("straight", 0.5, False, rng)), strict=True):
        assert p.shape == "box"
        assert p.width_mm == pytest.approx(s.true_width_mm, abs=1e-6)
        assert p.centre_mm == pytest.approx(0.0, abs=1e-6)
        assert p.height_mm == pytest.approx(3.0, abs=1e-6)


def test_offset_line_is_exact_where_the_thesis_was_off_by_a_sample(rng):
    slices = thesis_slices("offset", 0.5, False, rng)
    for s, p in zip(slices, _fit(slices), strict=True):
        assert p.width_mm == pytest.approx(7.0, abs=1e-6)
        # a wall between two samples can only be placed to within half the spacing
        assert abs(p.centre_mm - s.true_centre_mm) <= 0.125 + 1e-6


def test_wall_between_samples_is_put_midway(rng):
    slices = thesis_slices("width", 0.5, False, rng)
    for s, p in zip(slices, _fit(slices), strict=True):
        assert abs(p.width_mm - s.true_width_mm) <= 0.25 + 1e-6


def test_noisy_tables_never_worse_than_the_thesis(rng):
    tables = load_thesis_tables()
    for name in ("A.6", "A.10"):
        t = tables[name]
        thesis = np.mean([abs(r["est_width_mm"] - r["real_width_mm"]) for r in t["rows"]])
        errors = []
        for _ in range(8):
            slices = thesis_slices(t["case"], t["spacing_mm"], True, rng)
            errors += [abs(p.width_mm - s.true_width_mm) for s, p in zip(slices, _fit(slices),
                                                                         strict=True)]
        assert np.mean(errors) < thesis, name


@pytest.mark.parametrize("table", ["A.1", "A.3"])
def test_gradient_reproduces_the_thesis_rows(rng, table):
    """The baseline is the thesis's algorithm: on its noise-free tables it gives the thesis's
    own estimates, row for row (A.3: "every width is rounded down, floored")."""
    t = load_thesis_tables()[table]
    params = ProfilerParams(method="gradient")
    slices = thesis_slices(t["case"], t["spacing_mm"], False, rng)
    for s, row in zip(slices, t["rows"], strict=True):
        assert profile_slice(s.points, params).width_mm == pytest.approx(row["est_width_mm"])


def test_reference_tables_are_the_thesis_appendix():
    tables = load_thesis_tables()
    assert sorted(tables, key=lambda k: int(k.split(".")[1])) == [f"A.{i}" for i in range(1, 14)]
    assert all(len(t["rows"]) == (10 if i < 3 else 20)
               for i, t in enumerate(tables[f"A.{k}"] for k in range(1, 14)))
    a2 = tables["A.2"]["rows"]
    assert a2[1]["width_error_pct"] == pytest.approx(7.14)
