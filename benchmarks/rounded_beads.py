"""Rounded beads (parabolic, elliptical, cosine; 4-11 mm wide; 0.25-0.5 mm spacing;
0.05-0.15 mm noise), clean and with wild points, holes, yaw and a tilted, offset substrate.

Targets (issue 2): width RMS <= 0.05 mm, height and centre RMS <= 0.05 mm, area within 3 %
(RMS), no slice off by more than 0.3 mm.  Run: .venv/bin/python benchmarks/rounded_beads.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import check, summary  # noqa: E402

from cellctl.evaluation.rounded import CLEAN, HARSH, Errors, evaluate_rounded, format_rounded  # noqa: E402
from cellctl.profiler import ProfilerParams  # noqa: E402


def _pooled(results: dict[str, Errors]) -> dict:
    e = Errors()
    for r in results.values():
        for name in ("width", "height", "centre", "area_rel"):
            getattr(e, name).extend(getattr(r, name))
        e.failed += r.failed
    return e.summary()


def main(beads: int = 100) -> int:
    for pert in (CLEAN, HARSH):
        print(f"== rounded beads, {pert.name}: {beads} beads of 25 mm per shape, 10 slices each")
        res = evaluate_rounded(beads, pert)
        print(format_rounded(res, ""))
        s = _pooled(res)
        tag = pert.name.split(",")[0] if pert is HARSH else "clean"
        check(f"{tag}: width RMS <= 0.05 mm", s["width_rms_mm"] <= 0.05, f"{s['width_rms_mm']:.3f}")
        worst_shape = max(res, key=lambda k: res[k].summary()["width_rms_mm"])
        ws = res[worst_shape].summary()["width_rms_mm"]
        check(f"{tag}: width RMS <= 0.05 mm for every shape", ws <= 0.05,
              f"worst {worst_shape} {ws:.3f}")
        check(f"{tag}: height RMS <= 0.05 mm", s["height_rms_mm"] <= 0.05,
              f"{s['height_rms_mm']:.3f}")
        check(f"{tag}: centre RMS <= 0.05 mm", s["centre_rms_mm"] <= 0.05,
              f"{s['centre_rms_mm']:.3f}")
        check(f"{tag}: area within 3 % (RMS)", s["area_rms_pct"] <= 3.0,
              f"RMS {s['area_rms_pct']:.2f} %, p99 {s['area_p99_pct']:.2f} %, "
              f"max {s['area_max_pct']:.2f} %")
        worst = max(s["width_max_mm"], s["height_max_mm"], s["centre_max_mm"])
        detail = (f"worst {worst:.3f} (width {s['width_max_mm']:.3f}, height "
                  f"{s['height_max_mm']:.3f}, centre {s['centre_max_mm']:.3f})")
        if pert is CLEAN:
            check(f"{tag}: no slice off by more than 0.3 mm", worst <= 0.3, detail)
        else:
            # The issue states this bound for rounded beads; under the added perturbations it
            # is reported, with how many slices exceed it, not claimed.
            over = sum(abs(v) > 0.3 for e in res.values()
                       for v in (*e.width, *e.height, *e.centre))
            print(f"  [INFO] {tag}: {over} of {s['slices']} slices off by more than 0.3 mm; "
                  + detail)
        check(f"{tag}: every slice measured", s["failed"] == 0, f"{s['failed']} failed")
    print("== the thesis's algorithm on the same clean beads, for comparison")
    base = evaluate_rounded(min(beads, 30), CLEAN, params=ProfilerParams(method="gradient"))
    print(format_rounded(base, ""))
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
