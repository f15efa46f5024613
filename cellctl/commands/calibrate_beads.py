"""`cellctl calibrate beads REFERENCE.yaml --out CAL.yaml`: the sensor correction fitted on
hand-measured beads, the fit printed bead by bead, the fragment written only if all is well."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from cellctl.bead_calibration import (
    CANDIDATE_SHAPES,
    CalibrationError,
    Fit,
    area_residuals,
    calibrate,
    calibration_yaml,
    read_reference,
    residuals,
)
from cellctl.commands.fragment import write_fragment
from cellctl.config import Settings
from cellctl.profiler.sensor import SensorParams


def calibrate_beads(reference: str | Path, out: str | Path, settings: Settings,
                    terms: tuple[str, ...],
                    shapes: tuple[str, ...] = CANDIDATE_SHAPES) -> int:
    """Exit 0 with `out` written, or 2 with the reason on stderr and nothing written."""
    try:
        refs = read_reference(reference)
        correction = np.asarray(settings.camera.plane_correction, dtype=float)
        best, tried = calibrate(refs, settings.profiler, correction, terms, shapes)
    except CalibrationError as exc:
        print(f"cellctl: calibrate beads: {exc}; nothing written", file=sys.stderr)
        return 2
    rms = _report(reference, best, tried, terms)
    text = calibration_yaml(best.sensor, best.shape, [
        f"cellctl calibrate beads {reference}: fitted on {len(best.beads)} beads",
        f"width residual RMS {rms[0]:.3f} -> {rms[2]:.3f} mm, height {rms[1]:.3f} -> "
        f"{rms[3]:.3f} mm; apply with --config (after the cell's configuration)"])
    return write_fragment(out, text, "calibrate beads")


def _report(reference: str | Path, best: Fit, tried: list, terms: tuple[str, ...]
            ) -> list[float]:
    """Print the fit; return the width and height RMS before and after."""
    print(f"# {reference}: {len(best.beads)} reference beads, offset + "
          f"{' + '.join(terms) or 'nothing'} fitted by least squares for each shape tried")
    for t in tried:
        if isinstance(t, Fit):
            print(f"  shape {t.shape:10} RMS after the fit: width "
                  f"{np.sqrt(np.mean(residuals(t.beads, t.sensor)[:, 0] ** 2)):.3f} mm, height "
                  f"{np.sqrt(np.mean(residuals(t.beads, t.sensor)[:, 1] ** 2)):.3f} mm"
                  f"{'   <- kept' if t is best else ''}")
        else:
            print(f"  {t} (skipped)")
    before, after = residuals(best.beads, SensorParams()), residuals(best.beads, best.sensor)
    print(f"  residuals (measured minus reference, mm), profiler.shape {best.shape}:")
    print(f"  {'frame':40} {'width':>7} {'height':>7}  {'width before':>12} {'after':>7}  "
          f"{'height before':>13} {'after':>7}")
    for b, r0, r1 in zip(best.beads, before, after, strict=True):
        name = str(b.ref.frame)
        name = name if len(name) <= 40 else "..." + name[-37:]
        print(f"  {name:40} {b.ref.width_mm:7.2f} {b.ref.height_mm:7.2f}  {r0[0]:+12.3f} "
              f"{r1[0]:+7.3f}  {r0[1]:+13.3f} {r1[1]:+7.3f}")
    rms = [float(np.sqrt(np.mean(r[:, i] ** 2))) for r in (before, after) for i in (0, 1)]
    print(f"  {'RMS':40} {'':7} {'':7}  {rms[0]:12.3f} {rms[2]:7.3f}  {rms[1]:13.3f} "
          f"{rms[3]:7.3f}")
    for name in ("width", "height"):
        t = getattr(best.sensor, name)
        print(f"  {name} = {t.offset_mm:+.4f} mm + {t.gain:.4f} x measured "
              f"{t.across_mm:+.4f} mm x sin^2(baseline, bead) "
              f"{t.distance_mm:+.4f} mm x (distance / 100 mm - 1)")
    a0, a1 = area_residuals(best.beads, SensorParams()), area_residuals(best.beads, best.sensor)
    if a0.size:  # the reference areas were given: the area has its own correction
        a = best.sensor.area
        print(f"  area = {a.offset_mm2:+.4f} mm^2 + {a.gain:.4f} x measured; residual RMS "
              f"{np.sqrt(np.mean(a0 ** 2)):.2f} % -> {np.sqrt(np.mean(a1 ** 2)):.2f} %")
    else:
        print("  area: follows the width and height (no reference areas: give area_mm2, "
              "weighed, to correct it too)")
    print(f"  profiler.sensor.noise_mm = {best.sensor.noise_mm:g} (the camera's depth noise "
          "of one point on the plate beside the beads, median: a later layer's least)")
    _report_walls(best)
    return rms


def _report_walls(best: Fit) -> None:
    """The beads on a layer: the smear they chose, and their width through the fit."""
    if not best.walls:
        print(f"  profiler.sensor.smear_px: {best.sensor.smear_px:g} as configured (no bead "
              "on a layer: give on_layer_mm on a few two-layer walls to choose it)")
        return
    tried = ", ".join(f"{k:g} px {v:.3f}" for k, v in best.smear_rms_mm.items())
    print(f"  beads on a layer: width RMS through the fit at each smear: {tried}")
    print(f"  profiler.sensor.smear_px = {best.sensor.smear_px:g} (the least RMS)")
    before = residuals(best.walls_before, best.sensor)[:, 0]
    after = residuals(best.walls, best.sensor)[:, 0]
    print(f"  {'frame (on a layer)':40} {'width':>7} {'on':>7}  {'width before':>12} {'after':>7}")
    for b, r0, r1 in zip(best.walls, before, after, strict=True):
        name = str(b.ref.frame)
        name = name if len(name) <= 40 else "..." + name[-37:]
        print(f"  {name:40} {b.ref.width_mm:7.2f} {b.ref.on_layer_mm:7.2f}  {r0:+12.3f} "
              f"{r1:+7.3f}")
    print(f"  {'RMS':40} {'':7} {'':7}  {np.sqrt(np.mean(before ** 2)):12.3f} "
          f"{np.sqrt(np.mean(after ** 2)):7.3f}")
