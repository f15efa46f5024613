"""Property: any finite input gives a profile or ok=False with a reason; never an exception,
never a NaN."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import PRESETS, ProfilerParams, profile_slice

PARAMS = (ProfilerParams(), ProfilerParams(method="gradient"))


def _check(prof):
    d = prof.to_dict()
    for key, value in d.items():
        if isinstance(value, float):
            assert math.isfinite(value), (key, value)
    if prof.ok:
        assert prof.width_mm > 0 and prof.height_mm is not None
        assert prof.fill in ("under", "normal", "over", "single")
    else:
        assert prof.reason and prof.width_mm is None


finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pts=arrays(np.float64, st.tuples(st.integers(0, 400), st.just(3)), elements=finite),
       which=st.sampled_from([0, 1]))
def test_arbitrary_points(pts, which):
    _check(profile_slice(pts, PARAMS[which]))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.sampled_from(["parabolic", "elliptical", "cosine", "box"]),
    width=st.floats(0.2, 40.0), height=st.floats(0.01, 20.0), centre=st.floats(-20.0, 20.0),
    spacing=st.floats(0.05, 3.0), noise=st.floats(0.0, 2.0), yaw=st.floats(-40.0, 40.0),
    holes=st.floats(0.0, 0.9), outliers=st.floats(0.0, 0.3), seed=st.integers(0, 2**31),
    which=st.sampled_from([0, 1]), pin=st.sampled_from([None, "parabolic", "elliptical", "box"]),
)
def test_arbitrary_beads(shape, width, height, centre, spacing, noise, yaw, holes, outliers,
                         seed, which, pin):
    rng = np.random.default_rng(seed)
    pts = sample(Surface([Bead(shape, width, height, centre)]), 0.0, 2.5,
                 Sampling(spacing_mm=spacing, noise_mm=noise, yaw_deg=yaw, holes=holes,
                          outliers=outliers), rng)
    _check(profile_slice(pts, PARAMS[which], shape=PRESETS[pin] if pin else None))


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 60), value=finite, seed=st.integers(0, 2**31))
def test_degenerate_layouts(n, value, seed):
    rng = np.random.default_rng(seed)
    same = np.full((n, 3), value)
    dup = np.repeat(rng.normal(size=(1, 3)), n, axis=0)
    line = np.column_stack([np.linspace(-5, 5, n), np.zeros(n), rng.normal(size=n)])
    for pts in (same, dup, line):
        for params in PARAMS:
            _check(profile_slice(pts, params))


def test_a_slice_narrower_than_a_nanometre_is_refused_not_crashed() -> None:
    """Found by hypothesis: a denormal x spread made 1 / bin_width overflow in the binning."""
    pts = np.zeros((20, 3))
    pts[0, 0] = 2.22507386e-313
    for method in ("fit", "gradient"):
        r = profile_slice(pts, ProfilerParams(method=method))
        assert not r.ok and "share one x position" in r.reason
