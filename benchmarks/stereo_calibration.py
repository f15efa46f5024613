"""Calibration against reference beads through the stereo camera (issue 13, items 2 and 3):
calibrate through `cellctl calibrate beads` (its function, on frames written as .npz and a
REFERENCE.yaml), then measure held-out beads with the CAL.yaml applied (`--config CAL.yaml`),
uncalibrated and calibrated.

Two protocols, both on the 48 held-out beads of benchmarks/stereo_camera.py
(cellctl.evaluation.stereo_beads.benchmark_cases(48), seed 13), calibration beads drawn from
seed 7 (the same ranges, other beads; the model was chosen on a third set, seed 21,
docs/profiler.md, never on the held-out one):
- per family (what a cell does, and what the targets are checked on): a cell prints one
  material, whose beads share a cross-section family, and its engineer calibrates on
  reference beads of that material. For each of parabolic, cosine and elliptical: calibrate
  on 12 beads of that family, judge its 16 held-out beads with that CAL.yaml.
- mixed: one calibration on 12 beads of all three families, judged on all 48 (no pinned
  family can fit all three; printed beside, not a target).
Targets (issue 13): width RMS <= 0.25 mm, height RMS <= 0.10 mm, area RMS <= 5 %, on the
held-out beads after calibrating.
Run: .venv/bin/python benchmarks/stereo_calibration.py [--beads N] [--reference N]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from _common import check, machine, summary  # noqa: E402

from cellctl.commands.calibrate_beads import calibrate_beads  # noqa: E402
from cellctl.config import Settings, load_settings  # noqa: E402
from cellctl.evaluation.stereo_beads import SHAPES, benchmark_cases, measure, render_case  # noqa: E402

TARGETS = {"width": 0.25, "height": 0.10, "area": 5.0}


SUBPIXEL = {"subpixel": "refined"}  # the stereo camera's sub-pixel estimate (--subpixel)


def write_reference(folder: Path, cases) -> Path:
    """The cases as frames and the REFERENCE.yaml a cell engineer would write."""
    beads = []
    for i, case in enumerate(cases):
        render_case(case, **SUBPIXEL).write(folder / f"bead{i:02}.npz")
        beads.append({"frame": f"bead{i:02}.npz", "width_mm": case.width_mm,
                      "height_mm": case.height_mm})
    path = folder / "reference.yaml"
    path.write_text(yaml.safe_dump({"beads": beads}, sort_keys=False), encoding="utf-8")
    return path


def calibrated_params(cases, label: str, show: bool):
    """`cellctl calibrate beads` on the cases; the profiler params `--config CAL.yaml` gives
    (None if it refused)."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        reference = write_reference(folder, cases)
        out = folder / "CAL.yaml"
        log = io.StringIO()
        with contextlib.redirect_stdout(log):
            rc = calibrate_beads(reference, out, Settings(), ("gain",))
        if show:
            print("  " + "\n  ".join(log.getvalue().rstrip().splitlines()))
        if rc != 0 or not out.exists():
            check(f"cellctl calibrate beads fits the reference beads ({label})", False,
                  f"exit {rc}")
            return None
        if show:
            print("  CAL.yaml:\n    " + "\n    ".join(out.read_text().rstrip().splitlines()))
        return load_settings(out).profiler  # what `--config CAL.yaml` applies


def _row(name: str, e: np.ndarray) -> None:
    cells = "".join(f"{np.sqrt(np.mean(e[:, i] ** 2)):8.3f} / {e[:, i].mean():+7.3f}       "
                    for i in range(3))
    print(f"  {name:26} {len(e):3}  {cells}")


def errors(frames, params) -> np.ndarray:
    """(n, 3): width and height error (mm) and area error (%) of each frame that measured."""
    rows = []
    for frame in frames:
        prof, case = measure(frame, params), frame.case
        if prof.ok:
            rows.append((prof.width_mm - case.width_mm, prof.height_mm - case.height_mm,
                         100.0 * (prof.area_mm2 / case.area_mm2 - 1.0)))
    return np.array(rows).reshape(-1, 3)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beads", type=int, default=48, help="held-out frames (default 48)")
    ap.add_argument("--seed", type=int, default=7, help="the calibration beads' seed (default 7)")
    ap.add_argument("--reference", type=int, default=12,
                    help="calibration beads per calibration (default 12)")
    ap.add_argument("--subpixel", choices=("refined", "sgbm"), default="refined",
                    help="the stereo camera's sub-pixel estimate (camera.fake.stereo_subpixel)")
    args = ap.parse_args([] if argv is None else argv)
    SUBPIXEL["subpixel"] = args.subpixel
    print(f"== stereo calibration on {machine()}, sub-pixel {args.subpixel}")
    t0 = time.perf_counter()
    held = benchmark_cases(args.beads)
    frames = [render_case(c, **SUBPIXEL) for c in held]
    pool = benchmark_cases(8 * args.reference, seed=args.seed)
    raw = errors(frames, Settings().profiler)
    mixed_params = calibrated_params(pool[:args.reference], "mixed", show=True)
    if mixed_params is None:
        return summary()
    mixed = errors(frames, mixed_params)
    per_family, shapes = [], {}
    for family in SHAPES:
        cases = [c for c in pool if c.shape == family][:args.reference]
        params = calibrated_params(cases, family, show=False)
        if params is None:
            return summary()
        shapes[family] = params.shape
        per_family.append(errors([f for f in frames if f.case.shape == family], params))
    fam = np.concatenate(per_family)
    print(f"  {args.beads} held-out frames; calibrations on {args.reference} other beads each "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"  {'':26} {'n':>3}  {'width RMS / mean (mm)':24} {'height RMS / mean (mm)':24} "
          f"{'area RMS / mean (%)':22}")
    _row("uncalibrated", raw)
    _row("calibrated, mixed", mixed)
    for family, e in zip(SHAPES, per_family, strict=True):
        _row(f"  {family} (pinned {shapes[family]})", e)
    _row("calibrated, per family", fam)
    rms = np.sqrt(np.mean(fam ** 2, axis=0)) if len(fam) else np.full(3, np.inf)
    check("every held-out frame measures a bead, calibrated per family", len(fam) == args.beads,
          f"{len(fam)} of {args.beads}")
    for i, (name, target) in enumerate(TARGETS.items()):
        unit = "%" if name == "area" else "mm"
        check(f"calibrated {name} RMS <= {target:g} {unit} (held-out, per family)",
              rms[i] <= target,
              f"{rms[i]:.3f} {unit} (uncalibrated {np.sqrt(np.mean(raw[:, i] ** 2)):.3f}, "
              f"mixed {np.sqrt(np.mean(mixed[:, i] ** 2)):.3f})")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
