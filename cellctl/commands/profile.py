"""`cellctl profile PATH...`: measure beads in point clouds and depth frames.

Clouds (.npy/.pcd/.ply, metres, bead frame) are tiled into slices along y; a frame (.npz)
gives the slice at its roi or at the optical axis; a directory is a sequence of frames in
name order (a recording: one bead). Each PATH is measured on its own: the slices of one
cloud, or the frames of one directory, share a learnt bead shape (`profiler.shape: auto`),
but nothing carries from one PATH to the next, so `profile a.npz b.npz` reads each frame as
`profile a.npz` and `profile b.npz` would. A file that cannot be read is reported and
skipped; the others are still measured.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cellctl.config import Settings
from cellctl.inputs import InputError, expand_paths, load_cloud, load_frame
from cellctl.log import get_logger
from cellctl.profiler import ProfilerParams, SliceProfile, profile_slices, tile_slices
from cellctl.profiler.bead import measure_bead

log = get_logger("cellctl.profile")

COLUMNS = ("y_mm", "width_mm", "height_mm", "centre_mm", "area_mm2", "fill")


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("profile", parents=[parent], help="measure beads in clouds and frames",
                       description=__doc__)
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help=".npy/.pcd/.ply cloud, .npz depth frame, or a directory of frames "
                   "(one bead); each PATH is measured on its own")
    p.add_argument("--method", choices=("fit", "gradient"), default=None,
                   help="edge method (default: profiler.method from the configuration)")
    p.add_argument("--slice-mm", type=float, default=None,
                   help="slice length along travel (default: profiler.slice_mm)")
    p.add_argument("--neighbour-mm", type=float, default=None, metavar="X",
                   help="expected centre of the neighbouring bead across the bead axis, mm "
                   "(lets fill be judged where no groove is left)")
    p.add_argument("--json", action="store_true", help="one JSON object per slice per line")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    params = settings.profiler
    update: dict[str, object] = {}
    if args.method:
        update["method"] = args.method
    if args.slice_mm is not None:
        if not 0 < args.slice_mm <= 50:
            print(f"cellctl: --slice-mm {args.slice_mm}: must be > 0 and <= 50", file=sys.stderr)
            return 2
        update["slice_mm"] = args.slice_mm
    if update:
        params = params.model_copy(update=update)
    correction = np.asarray(settings.camera.plane_correction, dtype=float)
    failures = 0
    frames: list[Path] = []
    if not args.json:
        print(f"{'source':40} " + " ".join(f"{c:>10}" for c in COLUMNS) + "  reason")

    def flush_frames() -> None:
        nonlocal failures
        if frames:
            failures += _profile_frames(frames, params, correction, args)
            frames.clear()

    # one PATH at a time: a directory's frames are one bead, separate files are not (a
    # shape learnt from one file must not measure the next: issue 13)
    for raw in args.paths:
        for path, kind in expand_paths([raw]):
            if kind.startswith("error:"):
                _report_error(kind.removeprefix("error:"))
                failures += 1
                continue
            if kind == "frame":
                frames.append(path)
                continue
            try:
                pts_m = load_cloud(path)
            except InputError as exc:
                _report_error(str(exc))
                failures += 1
                continue
            slices = tile_slices(pts_m * 1000.0, params.slice_mm)
            _emit(str(path), profile_slices(slices, params,
                                            neighbour_hint_mm=args.neighbour_mm), args.json)
        flush_frames()
    return 1 if failures else 0


def _profile_frames(paths: list[Path], params: ProfilerParams, correction: np.ndarray,
                    args: argparse.Namespace) -> int:
    """One PATH's frames in order, as one bead (`measure_bead`)."""
    loaded, failures = [], 0
    for path in paths:
        try:
            loaded.append(load_frame(path))
        except InputError as exc:
            _report_error(str(exc))
            failures += 1
    for frame, prof in zip(loaded, measure_bead(loaded, params, correction,
                                                args.neighbour_mm), strict=True):
        _emit(frame.source, [prof], args.json)
    return failures


def _emit(source: str, profiles: list[SliceProfile], as_json: bool) -> None:
    for prof in profiles:
        if as_json:
            row = prof.to_dict()
            row["source"] = source
            print(json.dumps(row, allow_nan=False))
        else:
            d = prof.to_dict()
            cells = " ".join(_cell(d.get(c)) for c in COLUMNS)
            print(f"{_short(source):40} {cells}  {d['reason'] or ''}")
    sys.stdout.flush()


def _cell(value: object) -> str:
    if value is None:
        return f"{'-':>10}"
    if isinstance(value, float):
        return f"{value:10.3f}"
    return f"{value!s:>10}"


def _short(source: str) -> str:
    return source if len(source) <= 40 else "..." + source[-37:]


def _report_error(message: str) -> None:
    print(f"cellctl: {message}", file=sys.stderr)
    log.warning("input_rejected", detail=message)
