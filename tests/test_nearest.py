"""The nearest-point index behind LayerTops and the neighbour hint: the same answers as a
scan, however points and questions interleave."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cellctl.capture.layer_tops import LayerTops
from cellctl.capture.nearest import NearestPoints


def _scan(xy: np.ndarray, q: tuple[float, float]) -> float:
    return float(np.min(np.hypot(xy[:, 0] - q[0], xy[:, 1] - q[1])))


@given(st.integers(0, 2**32 - 1), st.integers(1, 3000))
def test_answers_equal_a_scan_while_points_keep_arriving(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-500, 500, (n, 2))
    index = NearestPoints()
    for k in range(n):
        index.add(*xy[k], float(k))
        if k % 37 == 0:  # questions in between, as slices come
            q = tuple(rng.uniform(-600, 600, 2))
            d, value, point = index.nearest(*q)
            assert d == pytest.approx(_scan(xy[:k + 1], q), rel=1e-12)
            assert np.allclose(point, xy[int(value)])


def test_an_empty_layer_has_no_answer() -> None:
    assert NearestPoints().nearest(0.0, 0.0) is None
    tops = LayerTops(reach_mm=3.0)
    assert tops.value(0, 0.0, 0.0) is None
    tops.add(0, 10.0, 0.0, 1.5)
    assert tops.value(0, 12.0, 0.0) == 1.5 and tops.value(0, 14.0, 0.0) is None
    assert tops.value(1, 10.0, 0.0) is None
