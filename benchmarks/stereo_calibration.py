"""Calibration against reference beads through the stereo camera (issue 13, items 2 and 3):
calibrate on 12 generated beads through `cellctl calibrate beads` (its function, on frames
written as .npz and a REFERENCE.yaml), then measure 48 other beads with the CAL.yaml applied
(`--config CAL.yaml`), uncalibrated and calibrated.

The calibration beads are cellctl.evaluation.stereo_beads.benchmark_cases(12, seed=7), the
held-out ones benchmark_cases(48) (seed 13, the beads of benchmarks/stereo_camera.py): the
same ranges, other beads. The model was chosen on a third set (seed 21, docs/profiler.md),
never on the held-out one. Targets (issue 13): width RMS <= 0.25 mm, height RMS <= 0.10 mm,
area RMS <= 5 %, on the held-out beads after calibrating.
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
from cellctl.evaluation.stereo_beads import benchmark_cases, measure, render_case  # noqa: E402

TARGETS = {"width": 0.25, "height": 0.10, "area": 5.0}


def write_reference(folder: Path, n: int, seed: int = 7) -> Path:
    """n generated beads as frames and the REFERENCE.yaml a cell engineer would write."""
    beads = []
    for i, case in enumerate(benchmark_cases(n, seed=seed)):
        render_case(case).write(folder / f"bead{i:02}.npz")
        beads.append({"frame": f"bead{i:02}.npz", "width_mm": case.width_mm,
                      "height_mm": case.height_mm})
    path = folder / "reference.yaml"
    path.write_text(yaml.safe_dump({"beads": beads}, sort_keys=False), encoding="utf-8")
    return path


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
    ap.add_argument("--reference", type=int, default=12, help="calibration beads (default 12)")
    args = ap.parse_args([] if argv is None else argv)
    print(f"== stereo calibration on {machine()}")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        reference = write_reference(folder, args.reference)
        out = folder / "CAL.yaml"
        log = io.StringIO()
        with contextlib.redirect_stdout(log):
            rc = calibrate_beads(reference, out, Settings(), ("gain",))
        print("  " + "\n  ".join(log.getvalue().rstrip().splitlines()))
        if rc != 0 or not out.exists():
            check("cellctl calibrate beads fits the reference beads", False, f"exit {rc}")
            return summary()
        print("  CAL.yaml:\n    " + "\n    ".join(out.read_text().rstrip().splitlines()))
        calibrated = load_settings(out).profiler  # what `--config CAL.yaml` applies
    frames = [render_case(c) for c in benchmark_cases(args.beads)]
    raw, cal = errors(frames, Settings().profiler), errors(frames, calibrated)
    print(f"  {args.beads} held-out frames, calibrated on {args.reference} other beads "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"  {'':14} {'n':>3}  {'width RMS / mean (mm)':24} {'height RMS / mean (mm)':24} "
          f"{'area RMS / mean (%)':22}")
    for name, e in (("uncalibrated", raw), ("calibrated", cal)):
        cells = "".join(f"{np.sqrt(np.mean(e[:, i] ** 2)):8.3f} / {e[:, i].mean():+7.3f}       "
                        for i in range(3))
        print(f"  {name:14} {len(e):3}  {cells}")
    rms = np.sqrt(np.mean(cal ** 2, axis=0)) if len(cal) else np.full(3, np.inf)
    check("every held-out frame measures a bead, calibrated", len(cal) == args.beads,
          f"{len(cal)} of {args.beads}")
    for i, (name, target) in enumerate(TARGETS.items()):
        unit = "%" if name == "area" else "mm"
        check(f"calibrated {name} RMS <= {target:g} {unit} (held-out)", rms[i] <= target,
              f"{rms[i]:.3f} {unit} (uncalibrated {np.sqrt(np.mean(raw[:, i] ** 2)):.3f})")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
