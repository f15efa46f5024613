"""Profiler speed on one core: a 150-point slice, and a whole depth frame to a slice profile.

Targets (issue 2): a full 640x480 or 848x480 frame in <= 2 ms median, a 150-point slice in
<= 0.3 ms median, measured in one process over hundreds of calls (median and p99). The
thesis took 91 ms per frame (its table 5.1). The steady state is a bead being printed: the
shape has been learnt from its first slices and each slice warm-starts from the one before;
the cold figure (shape fitted freely, no previous slice) is reported beside it.
Run: .venv/bin/python benchmarks/profiler_speed.py
"""

from __future__ import annotations

import gc
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, machine, numpy_op_us, pin_one_core, summary, timings_us, unpin  # noqa: E402

from cellctl.physics.beads import Bead, Sampling, Surface, sample  # noqa: E402
from cellctl.physics.depth_render import (  # noqa: E402
    camera_looking_down,
    d405_intrinsics,
    render_depth,
    sr300_intrinsics,
)
from cellctl.profiler import PARABOLIC, ProfilerParams, ShapeLearner, profile_slice  # noqa: E402
from cellctl.profiler.frame import profile_frame  # noqa: E402
from cellctl.profiler.sensor import SensorParams, SensorTerms  # noqa: E402

THESIS_MS = 91.1


def _stream(items, step):
    """Call `step(item, previous)` over the items cyclically; returns per-call timings."""
    state = {"i": 0, "prev": None}

    def one():
        item = items[state["i"] % len(items)]
        state["i"] += 1
        state["prev"] = step(item, state["prev"])

    return one


def _report(name, t_us, target_us=None):
    med, p99 = float(np.median(t_us)), float(np.percentile(t_us, 99))
    print(f"  {name:46} median {med:7.0f} us   p99 {p99:7.0f} us   ({t_us.size} calls)")
    return med, p99


def slices(rng):
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    out = [sample(surface, 0.0, 2.5, Sampling(spacing_mm=0.5, noise_mm=0.1, span_mm=7.5), rng)
           for _ in range(300)]
    assert abs(np.mean([len(s) for s in out]) - 150) < 1
    return out


def frames(rng, K, T, w, h, n):
    surface = Surface([Bead("parabolic", 7.0, 3.0)])
    return [render_depth(surface.z, K, T, w, h, depth_scale=1e-4, noise_mm=0.1, rng=rng)
            for _ in range(n)]


def main(calls: int = 1500) -> int:
    # Measure as the daemon runs after start-up: what was allocated so far (here: the other
    # benchmarks' results) is frozen out of the collector, which otherwise re-walks it.
    gc.collect()
    gc.freeze()
    print(f"== profiler speed on {machine()}; {pin_one_core()}")
    op = numpy_op_us()
    print(f"  yardstick: one small numpy operation costs {op:.2f} us here")
    rng = np.random.default_rng(5)
    params = ProfilerParams()

    pts = slices(rng)
    learner = ShapeLearner()
    for p in pts[:10]:
        learner.observe(profile_slice(p, params))
    shape = learner.shape()
    print(f"  150-point slices (15 x 2.5 mm at 0.5 mm, 7 x 3 mm bead); learnt shape: {shape.name}")
    steady = timings_us(_stream(pts, lambda p, prev: profile_slice(p, params, shape=shape,
                                                                   previous=prev)), calls)
    med, p99 = _report("steady state (learnt shape, warm start)", steady)
    check("150-point slice <= 0.3 ms median", med <= 300.0,
          f"{med:.0f} us median, {p99:.0f} us p99 ({med / op:.0f} numpy-op equivalents)")
    cold = timings_us(_stream(pts, lambda p, prev: profile_slice(p, params, shape=PARABOLIC)),
                      calls)
    _report("known shape, no warm start", cold)
    free = timings_us(_stream(pts, lambda p, prev: profile_slice(p, params)), calls // 3)
    _report("cold: shape fitted freely (first slices of a bead)", free)

    for name, K, (w, h), height in (("D405 848x480 at 0.10 m", d405_intrinsics(), (848, 480), 0.10),
                                    ("SR300 640x480 at 0.20 m", sr300_intrinsics(), (640, 480),
                                     0.20)):
        T = camera_looking_down(height)
        imgs = [im.astype(np.float32) * np.float32(1e-4) for im in frames(rng, K, T, w, h, 40)]
        probe = profile_frame(imgs[0], K, T, params, shape=PARABOLIC)
        print(f"  {name}: slice of {probe.n_points} points, width {probe.width_mm:.3f} mm")
        t = timings_us(_stream(imgs, lambda d, prev, K=K, T=T: profile_frame(
            d, K, T, params, shape=PARABOLIC, previous=prev)), calls // 2)
        med, p99 = _report(f"{name}: frame to slice profile", t)
        check(f"{name} frame <= 2 ms median", med <= 2000.0,
              f"{med / 1000:.2f} ms median, {p99 / 1000:.2f} ms p99; "
              f"{THESIS_MS * 1000 / med:.0f}x faster than the thesis's {THESIS_MS} ms")
        if w == 848:  # with a calibrated sensor correction (profiler.sensor, issue 13)
            cal = params.model_copy(update={"sensor": SensorParams(
                width=SensorTerms(offset_mm=1.5, gain=0.8, across_mm=-0.2, distance_mm=0.1),
                height=SensorTerms(offset_mm=0.4, gain=0.9))})
            tc = timings_us(_stream(imgs, lambda d, prev, K=K, T=T, cal=cal: profile_frame(
                d, K, T, cal, shape=PARABOLIC, previous=prev)), calls // 2)
            medc, p99c = _report(f"{name}: same, profiler.sensor correcting", tc)
            check(f"{name} frame with the sensor correction <= 2 ms median", medc <= 2000.0,
                  f"{medc / 1000:.2f} ms median, {p99c / 1000:.2f} ms p99; the correction "
                  f"{medc - med:+.0f} us against the frame above")
    unpin()
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
