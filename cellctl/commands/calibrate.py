"""`cellctl calibrate plane FRAME.npz`: level the substrate, print the config to paste.

The frame is taken through the *current* camera.plane_correction, and the printed value is
the new correction composed with it, so calibrating again on a corrected cell converges to
the identity change instead of undoing the first calibration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cellctl.bead_calibration import CANDIDATE_SHAPES, DEFAULT_TERMS
from cellctl.commands.fragment import write_fragment
from cellctl.config import Settings
from cellctl.inputs import InputError, load_frame
from cellctl.profiler.frame import deproject

THRESHOLD_MM = 0.5  # the largest distance of a substrate point from the plane, by default


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("calibrate", help="calibrate the cell from a frame",
                       description="Calibrate the cell from recorded depth frames.")
    kinds = p.add_subparsers(dest="calibration", metavar="WHAT", required=True)
    plane = kinds.add_parser(
        "plane", parents=[parent], help="fit the substrate plane and print camera.plane_correction",
        description="Fit the substrate plane (RANSAC) in a depth frame of bare substrate and "
        "print the camera.plane_correction that makes it z = 0 (with --out, also write it as a "
        "configuration fragment). Exit 1 if no plane is found, 2 if the frame cannot be read "
        "or the fragment cannot be written.")
    plane.add_argument("frame", metavar="FRAME.npz", help="a depth frame of bare substrate")
    plane.add_argument("--threshold-mm", type=_positive_float, default=THRESHOLD_MM,
                       metavar="MM", help="largest distance of a substrate point from the "
                       f"plane (default {THRESHOLD_MM:g})")
    plane.add_argument("--out", metavar="PLANE.yaml",
                       help="also write the correction as a configuration fragment, to apply "
                       "with --config (written only if a plane was found)")
    plane.set_defaults(handler=run)
    beads = kinds.add_parser(
        "beads", parents=[parent], help="fit profiler.sensor from hand-measured reference beads",
        description="Measure reference beads (width and height measured by hand, e.g. with "
        "calipers) as `cellctl profile` reads their frames, fit the sensor correction "
        "(profiler.sensor) by least squares, print each bead's residual before and after, and "
        "write the fit as a configuration fragment for --config. Exit 2, writing nothing, if "
        "the reference file or a frame is wrong.")
    beads.add_argument("reference", metavar="REFERENCE.yaml",
                       help="beads: a list of {frame: PATH, width_mm: MM, height_mm: MM}; "
                       "paths relative to the file's folder")
    beads.add_argument("--out", required=True, metavar="CAL.yaml",
                       help="the configuration fragment to write (profiler.sensor)")
    beads.add_argument("--terms", default=",".join(DEFAULT_TERMS), metavar="T,...",
                       help="terms fitted besides the offset, from gain, across, distance "
                       f"(default {','.join(DEFAULT_TERMS)}; '' for the offset alone)")
    beads.add_argument("--shapes", default=",".join(CANDIDATE_SHAPES), metavar="S,...",
                       help="cross-section families tried besides profiler.shape; the best "
                       f"fit is kept (default {','.join(CANDIDATE_SHAPES)}; '' for none)")
    beads.set_defaults(handler=run_beads)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        message = f"expected a number of millimetres, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of millimetres, got {text}")
    return value


def run(args: argparse.Namespace, settings: Settings) -> int:
    return calibrate_plane(args.frame, settings, args.threshold_mm, args.out)


def calibrate_plane(frame_path: str | Path, settings: Settings,
                    threshold_mm: float = THRESHOLD_MM, out: str | Path | None = None) -> int:
    """`cellctl calibrate plane`: the fit and the correction printed (and with `out`, written
    as a fragment); exit 0, 1 if no plane is found, 2 if the frame cannot be read or `out`
    cannot be written."""
    from cellctl.calibration import fit_substrate_plane  # pulls in Open3D only when used

    try:
        frame = load_frame(frame_path)
    except InputError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    current = np.asarray(settings.camera.plane_correction, dtype=np.float64)
    points = _to_world(deproject(frame.depth_m, frame.K), current @ frame.T_world_camera)
    try:
        fit = fit_substrate_plane(points, distance_threshold_m=threshold_mm / 1000.0)
    except ValueError as exc:
        print(f"cellctl: {frame_path}: {exc}", file=sys.stderr)
        return 1
    found = f"tilt {fit.tilt_deg:.4f} deg, offset {round(fit.offset_mm, 4) + 0.0:+.4f} mm"
    print(f"# {frame_path}: substrate plane from {fit.points} points")
    print(f"#   inliers {fit.inlier_fraction:.1%} within {threshold_mm:g} mm, "
          f"rms {fit.rms_mm:.3f} mm")
    print(f"#   {found} (through the current plane_correction)")
    block = correction_yaml(fit.correction @ current)
    if out is None:
        print("# paste into the cell configuration (replaces the current value):")
    print(block)
    if out is None:
        return 0
    return write_fragment(out, (
        f"# cellctl calibrate plane {frame_path}: {found} through the correction it replaces\n"
        "# apply with --config (after the cell's configuration)\n" + block + "\n"),
        "calibrate plane")


def _to_world(points_cam: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return points_cam @ transform[:3, :3].T + transform[:3, 3]


def correction_yaml(matrix: np.ndarray) -> str:
    """The `camera.plane_correction` block, laid out as in config/sim.yaml."""
    rows = [f"    - [{', '.join(_yaml_float(v) for v in row)}]" for row in np.asarray(matrix)]
    return "camera:\n  plane_correction:\n" + "\n".join(rows)


def _yaml_float(value: float) -> str:
    """Round-trip repr that YAML 1.1 also reads as a float (it reads `1e-05` as a string)."""
    text = repr(float(value))
    if "e" in text and "." not in text:
        text = text.replace("e", ".0e", 1)
    return text


def run_beads(args: argparse.Namespace, settings: Settings) -> int:
    """`cellctl calibrate beads`: exit 0 and CAL.yaml written, or 2 and nothing written."""
    from cellctl.commands.calibrate_beads import calibrate_beads

    return calibrate_beads(args.reference, args.out, settings, _listed(args.terms),
                           _listed(args.shapes))


def _listed(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())
