"""Issue 13's simulated-cell number: the nominal job through both fake cameras, calibrated as
a user would, measured width against what the process laid, per layer.

For each camera model (`camera.fake.sensor`: model, stereo):
1. uncalibrated: `cellctl simulate nominal`;
2. calibrated as a cell engineer does it: reference beads through that camera (`cellctl fake
   reference-beads --walls 6`: 12 single beads of the cell's material on the bare plate, seed
   7, 6 two-layer single-bead walls, seed 8, and a frame of the bare plate), then `cellctl
   calibrate plane` on the plate (the camera's plate where the path puts it: the layer-to-layer
   correction compares absolute tops), `cellctl calibrate beads --config PLANE.yaml` on the
   beads (offset + gain on the plate beads, the cross-section family chosen, the camera's
   smear chosen on the walls), then `cellctl simulate nominal --config PLANE.yaml --config
   CAL.yaml`.
3. the stereo camera once more with the baseline across the beads (`camera.mount.rotation_deg
   [0, 0, 180]`, the simulated mount until session 18), calibrated the same way: reported
   beside the targets, not checked (docs/capture.md: why the simulated mount runs the
   baseline along the beads).
Each run is scored on its run database as the report does (report.summary.laid_summaries):
every ok slice of a laid bead, from a bead width after its start to a bead width before its
end, measured minus laid width. Targets (issue 13): per layer, mean within +-0.1 mm, RMS <=
0.15 mm. The bead ends that window leaves out are scored beside it: the ok slices within a
bead width of an end, against the laid width there (issue 14: within 0.2 mm). Beside them,
reported: what the loop laid against the job's target, per layer (every 0.5 mm from half a
bead width after a bead's start to half a bead width before its end, as the simulated cell
scores itself): the flow control's outcome through that camera.
Run: .venv/bin/python benchmarks/sim_cell_calibrated.py [--sensors model,stereo]
(about 6 minutes, 5 with --no-across: each job in real time)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import re
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from _common import check, machine, summary  # noqa: E402

from cellctl.commands.calibrate import calibrate_plane  # noqa: E402
from cellctl.commands.calibrate_beads import calibrate_beads  # noqa: E402
from cellctl.config import load_settings  # noqa: E402
from cellctl.config.loader import default_config_path  # noqa: E402
from cellctl.evaluation.reference_beads import (  # noqa: E402
    PLATE_FRAME,
    reference_beads,
    reference_walls,
    write_reference,
)
from cellctl.log import configure_logging  # noqa: E402
from cellctl.report.data import load_run  # noqa: E402
from cellctl.report.summary import laid_summaries  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402

MEAN_MM, RMS_MM = 0.1, 0.15
WALLS = 6  # two-layer single-bead walls among the reference: they choose the camera's smear
ACROSS = "camera.mount.rotation_deg=[0,0,180]"  # the stereo baseline across the job's beads


def overrides(sensor: str, sets: tuple[str, ...] | list[str] = ()) -> list[str]:
    """The --set values of a run through this camera (and `sets`), logging quiet."""
    return [f"camera.fake.sensor={sensor}", "logging.level=error", *sets]


def run(settings, db: Path) -> tuple[list, np.ndarray, dict[int, tuple[float, float]]]:
    """The nominal job; its per-layer laid summaries, its end-slice errors, and per layer the
    laid width's mean and RMS against the target."""
    result = asyncio.run(simulate(settings, "nominal", db_path=db))
    data = load_run(db, result.run_id)
    return laid_summaries(data), result.end_slice_errors_mm, laid_against_target(data)


def laid_against_target(data) -> dict[int, tuple[float, float]]:
    """Per layer: laid width minus target, mean and RMS, over each bead from half its width
    after its start to half its width before its end (cellctl.sim.cell's window)."""
    errors: dict[int, list[np.ndarray]] = {}
    for bead in data.beads:
        laid, w = data.laid.get(bead["bead_id"]), bead["target_width_mm"]
        if laid is None or w is None or len(laid["s_mm"]) < 2:
            continue
        s = laid["s_mm"]
        keep = (s >= 0.5 * w) & (s <= s[-1] - 0.5 * w)
        errors.setdefault(bead["layer"], []).append(laid["width_mm"][keep] - w)
    return {layer: (float(np.mean(e := np.concatenate(parts))), float(np.sqrt(np.mean(e * e))))
            for layer, parts in sorted(errors.items())}


def write_references(settings, out_dir: Path) -> Path:
    """The user's reference beads through the settings' camera (12 plate beads, seed 7, and
    WALLS two-layer walls, seed 8) in out_dir; REFERENCE.yaml's path."""
    return write_reference(settings.camera, reference_beads(12, seed=7) +
                           reference_walls(WALLS, seed=8), out_dir)


def calibrate_on(reference: Path, cal: Path, settings) -> str:
    """`cellctl calibrate beads` (offset + gain) on `reference` into `cal`; what it printed."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = calibrate_beads(reference, cal, settings, ("gain",))
    if rc != 0:
        raise SystemExit(f"cellctl calibrate beads failed: exit {rc}\n{printed.getvalue()}")
    return printed.getvalue()


def level_on(plate: Path, out: Path, settings) -> float:
    """`cellctl calibrate plane PLATE --out OUT` through these settings; the offset it found
    (mm, through the settings' correction)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = calibrate_plane(plate, settings, out=out)
    found = re.search(r"offset ([-+0-9.]+) mm", printed.getvalue())
    if rc != 0 or found is None:
        raise SystemExit(f"cellctl calibrate plane failed: exit {rc}\n{printed.getvalue()}")
    return float(found.group(1))


def calibrate(sensor: str, tmp: Path, sets: tuple[str, ...] = (), label: str = ""
              ) -> list[Path]:
    """The user's calibration through this camera (with `sets` over the defaults): the
    fragments to apply after the cell's configuration, PLANE.yaml and CAL.yaml."""
    settings = load_settings(None, overrides(sensor, sets))
    reference = write_references(settings, tmp / f"ref-{sensor}{label}")
    plane = tmp / f"plane-{sensor}{label}.yaml"
    offset = level_on(reference.parent / PLATE_FRAME, plane, settings)
    cal = tmp / f"cal-{sensor}{label}.yaml"
    calibrate_on(reference, cal, load_settings([default_config_path(), plane],
                                               overrides(sensor, sets)))
    made = yaml.safe_load(cal.read_text())["profiler"]  # what it wrote, not what it printed
    w, a = made["sensor"]["width"], made["sensor"]["area"]
    print(f"  {sensor}{label}: the bare plate read {offset:+.4f} mm (camera.plane_correction "
          f"takes it out); calibrated on 12 reference beads and {WALLS} two-layer walls, "
          f"profiler.shape {made['shape']}; width {w['offset_mm']:+.4f} mm + {w['gain']:.4f} x "
          f"measured, area {a['offset_mm2']:+.4f} mm^2 + {a['gain']:.4f} x measured, smear_px "
          f"{made['sensor']['smear_px']:g} (the walls' choice)")
    return [plane, cal]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensors", default="model,stereo",
                    help="camera.fake.sensor values, comma-separated (default model,stereo)")
    ap.add_argument("--no-across", dest="across", action="store_false",
                    help="leave out the stereo run with the baseline across the beads")
    args = ap.parse_args(argv)
    configure_logging("json", "error")
    print(f"== the simulated cell through each fake camera, calibrated as a user would, {machine()}")
    rows = []  # (camera, calibration, checked against the targets, layers, end errors)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for sensor in args.sensors.split(","):
            cal = calibrate(sensor, tmp)
            for label, paths in (("uncalibrated", [default_config_path()]),
                                 ("calibrated", [default_config_path(), *cal])):
                settings = load_settings(paths, overrides(sensor))
                rows.append((sensor, label, label == "calibrated",
                             *run(settings, tmp / f"{sensor}-{label}.sqlite")))
        if args.across and "stereo" in args.sensors.split(","):
            cal = calibrate("stereo", tmp, (ACROSS,), " across")
            settings = load_settings([default_config_path(), *cal],
                                     overrides("stereo", (ACROSS,)))
            rows.append(("stereo, baseline across", "calibrated (not a target)", False,
                         *run(settings, tmp / "stereo-across.sqlite")))
    print("| camera | calibration | layer | slices | width mean / RMS mm | height mean / RMS mm "
          "| end slices > 0.2 mm / worst mm | laid - target width mean / RMS mm |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for sensor, label, _, layers, ends, laid in rows:
        off = int(np.sum(np.abs(ends) > 0.2))
        end = f"{off} of {ends.size} / {np.max(np.abs(ends)):.2f}" if ends.size else "none"
        for s in layers:
            to_target = laid.get(s.layer, (np.nan, np.nan))
            print(f"| {sensor} | {label} | {s.layer} | {s.slices} | {s.width_mean_mm:+.3f} / "
                  f"{s.width_rms_mm:.3f} | {s.height_mean_mm:+.3f} / {s.height_rms_mm:.3f} | "
                  f"{end} | {to_target[0]:+.3f} / {to_target[1]:.3f} |")
    for sensor, _, checked, layers, _, _ in rows:
        if not checked:  # uncalibrated, and the across mount: reported
            continue
        for s in layers:
            check(f"{sensor}, calibrated, layer {s.layer}: measured - laid width mean within "
                  f"+-{MEAN_MM} mm, RMS <= {RMS_MM} mm",
                  abs(s.width_mean_mm) <= MEAN_MM and s.width_rms_mm <= RMS_MM,
                  f"mean {s.width_mean_mm:+.3f} mm, RMS {s.width_rms_mm:.3f} mm")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
