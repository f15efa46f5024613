"""Issue 13's slices, one profiler setting against another on the same frames: a calibrated
simulated run's profiler inputs recorded once, then re-profiled with other `profiler.*` values
(recalibrated on the same reference beads first) and scored against what the process laid.

Why: a simulated run is in real time and never sends the same frames twice. Through the stereo
camera the calibrated layer-1 width RMS moves 0.22-0.29 mm from run to run with nothing
changed, more than most changes to the profiler, so two runs cannot tell two settings apart.
A replay can: its frames, poses, slice geometries and warm starts are the run's.

  record DIR [--sensor stereo|model] [--scenario nominal|underfill] [--set KEY=VALUE ...]
      the reference beads through that camera, `cellctl calibrate plane` on their plate and
      `cellctl calibrate beads` on them, as benchmarks/sim_cell_calibrated.py does (DIR/ref,
      DIR/plane.yaml, DIR/cal.yaml), then the job with both, every profile_frame call of the
      capture pipeline kept with its depth crop (DIR/calls.pkl) and the run database with the
      truth (DIR/run.sqlite). Under a minute; a few MB.
  replay DIR [--variant "profiler.KEY=VALUE,..."] ... [--no-recalibrate]
      each variant (none: the defaults) calibrated again on DIR/ref with its settings (unless
      --no-recalibrate: the run's cal.yaml as it is), then every recorded call profiled again,
      each slice warm-started from the replayed slice the run warm-started it from. Scored as
      the report scores a run (report.summary.laid_summaries, on a copy of the run database
      with the replayed sizes): per layer, measured minus laid width and height, a bead width
      in from each end. Seconds.
  mirror DIR
      every recorded call profiled twice with the run's own settings: as the run did, and
      with the bead frame turned 180 degrees (along and across negated, the neighbour hint
      and the warm start mirrored): the same world data, so the widths must agree. Per bead,
      the mean of measured minus laid both ways; per layer, the RMS of the per-slice
      difference. Session 17 found layer 1 off by up to 0.16 mm per bead this way (a tie
      broken to the left in segment.py).
What a replay cannot change: which frames the run took (capture timing), what the flow loop
did with the run's own widths (the laid beads are the run's), and the shape a bead learnt
when the profiler learns it (`profiler.shape: auto`: the run's learnt shape is replayed; a
variant that pins a shape uses that). The bead ends' extra checks (capture/bead_ends.py) are
not replayed: the score leaves the ends out, as the issue's figure does.
Check, printed first: the run's own settings reproduce the run's recorded widths exactly.
Run: .venv/bin/python benchmarks/slice_replay.py record /tmp/rec-slices
     .venv/bin/python benchmarks/slice_replay.py replay /tmp/rec-slices \\
         --variant "" --variant "profiler.sensor.smear_px=2.5"
"""

from __future__ import annotations

import argparse
import asyncio
import json
import pickle
import shutil
import sqlite3
import sys
import tempfile
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import machine  # noqa: E402
from sim_cell_calibrated import calibrate_on, level_on, overrides, write_references  # noqa: E402

from cellctl.capture import pipeline as pipeline_module  # noqa: E402
from cellctl.config import load_settings  # noqa: E402
from cellctl.config.loader import default_config_path  # noqa: E402
from cellctl.evaluation.reference_beads import PLATE_FRAME  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.profiler.frame import SliceGeometry, crop_box, profile_frame  # noqa: E402
from cellctl.profiler.params import ProfilerParams  # noqa: E402
from cellctl.profiler.result import SliceProfile  # noqa: E402
from cellctl.profiler.slice import fixed_shape  # noqa: E402
from cellctl.report.data import RunData, load_run  # noqa: E402
from cellctl.report.summary import LaidSummary, laid_errors, laid_summaries, mean, rms  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402

PLANE = "plane.yaml"  # a recording's camera.plane_correction (session 19 on)

_PAD_PX = 2  # around the slice's crop: profile_frame computes the same box on the crop


@dataclass
class Call:
    """One profile_frame call of the run: its inputs (the depth cropped to the slice's box,
    K moved to the crop) and, for the call a slice's record came from, which slice it was."""

    seq: int
    depth: np.ndarray
    K: np.ndarray
    T: np.ndarray
    kwargs: dict[str, Any]  # profile_frame's keywords but `previous`
    previous_seq: int | None  # the call whose result warm-started this one
    recorded: SliceProfile
    slice_key: tuple[int, int] | None = None  # (bead_id, mark index) of a slice's own call


def load_calls(out: Path) -> list[Call]:
    """The recorded calls (kept as plain dicts: a class pickled from a script is __main__'s)."""
    return [Call(**c) for c in pickle.loads((out / "calls.pkl").read_bytes())]


class _Recorder:
    """Wraps the pipeline's profile_frame and _measure for one run: the first call inside a
    `_measure` is the one the slice's record holds (capture/pipeline.py); the others are its
    learning fits and an end slice's halves."""

    def __init__(self) -> None:
        self.calls: list[Call] = []
        self._by_result: dict[int, int] = {}
        self._mark: tuple[int, int] | None = None
        self._first = False

    def measure(self, original):
        def wrapped(pipeline, cap, frame, now_pc_t):
            self._mark, self._first = (cap.mark.bead_id, cap.mark.index), True
            try:
                return original(pipeline, cap, frame, now_pc_t)
            finally:
                self._mark = None
        return wrapped

    def profile(self, depth, K, T, params, **kwargs):
        result = profile_frame(depth, K, T, params, **kwargs)
        geometry = kwargs.get("geometry")
        box = (crop_box(geometry, np.asarray(K, float), np.asarray(T, float), depth.shape)
               if geometry is not None else "no geometry")
        if isinstance(box, str):  # the run's own result stands: nothing to profile again
            crop, K_crop = None, np.asarray(K, float)
        else:
            rows, cols = box
            r0, c0 = max(rows.start - _PAD_PX, 0), max(cols.start - _PAD_PX, 0)
            crop = np.array(depth[r0:rows.stop + _PAD_PX, c0:cols.stop + _PAD_PX])
            K_crop = np.array(K, float)
            K_crop[0, 2] -= c0
            K_crop[1, 2] -= r0
        previous = kwargs.pop("previous", None)
        call = Call(len(self.calls), crop, K_crop, np.array(T, float), kwargs,
                    None if previous is None else self._by_result.get(id(previous)), result)
        if self._mark is not None and self._first:
            call.slice_key, self._first = self._mark, False
        self._by_result[id(result)] = call.seq
        self.calls.append(call)
        return result


def record(out: Path, sensor: str, scenario: str, sets: list[str]) -> int:
    configure_logging("json", "error")
    out.mkdir(parents=True, exist_ok=True)
    base = overrides(sensor, sets)
    bare = load_settings(None, base)  # no calibration yet
    ref = write_references(bare, out / "ref")
    level_on(ref.parent / PLATE_FRAME, out / PLANE, bare)  # the plate first, as a user does
    (out / "calibration.txt").write_text(calibrate_on(ref, out / "cal.yaml", load_settings(
        _configs(out), base)))
    settings = load_settings(_configs(out, "cal.yaml"), base)
    recorder = _Recorder()
    original = (pipeline_module.profile_frame, pipeline_module.CapturePipeline._measure)
    pipeline_module.profile_frame = recorder.profile
    pipeline_module.CapturePipeline._measure = recorder.measure(original[1])
    try:
        result = asyncio.run(simulate(settings, scenario, db_path=out / "run.sqlite"))
    finally:
        pipeline_module.profile_frame, pipeline_module.CapturePipeline._measure = original
    with (out / "calls.pkl").open("wb") as f:
        pickle.dump([{k.name: getattr(c, k.name) for k in fields(c)} for c in recorder.calls], f)
    (out / "run.json").write_text(json.dumps({
        "sensor": sensor, "scenario": scenario, "sets": sets, "run_id": result.run_id,
        "reference": str(ref.relative_to(out))}))
    print(f"recorded {sensor} {scenario} in {out}: {len(recorder.calls)} profiler calls")
    _print({"(the run)": laid_summaries(load_run(out / "run.sqlite", result.run_id))})
    return 0


def profile_again(calls: list[Call], params: ProfilerParams) -> dict[int, SliceProfile]:
    """Every call profiled with `params`, warm starts chained through the replayed results."""
    pinned = fixed_shape(params)
    out: dict[int, SliceProfile] = {}
    for c in calls:
        if c.depth is None:
            out[c.seq] = c.recorded
            continue
        previous = out.get(c.previous_seq) if c.previous_seq is not None else None
        kwargs = dict(c.kwargs)
        if pinned is not None and kwargs.get("shape") is not None:
            kwargs["shape"] = pinned
        out[c.seq] = profile_frame(c.depth, c.K, c.T, params, previous=previous, **kwargs)
    return out


def _scored(run_db: Path, run_id: int, calls: list[Call],
            results: dict[int, SliceProfile]) -> list[LaidSummary]:
    """laid_summaries on a copy of the run database with the slices' sizes replaced."""
    return laid_summaries(_replaced(run_db, run_id, calls, results))


def _replaced(run_db: Path, run_id: int, calls: list[Call],
              results: dict[int, SliceProfile]) -> RunData:
    """The run as loaded from a copy of its database with the slices' sizes replaced."""
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "run.sqlite"
        shutil.copyfile(run_db, db)
        con = sqlite3.connect(db)
        with con:
            for c in calls:
                if c.slice_key is None:
                    continue
                p = results[c.seq]
                con.execute("UPDATE slices SET ok = ?, width_mm = ?, height_mm = ?, "
                            "area_mm2 = ?, centre_mm = ? WHERE run_id = ? AND bead_id = ? "
                            "AND idx = ?", (int(p.ok), p.width_mm, p.height_mm, p.area_mm2,
                                            p.centre_mm, run_id, *c.slice_key))
        con.close()
        return load_run(db, run_id)


def _configs(out: Path, *more: str | Path) -> list[Path]:
    """The defaults, the recording's plane.yaml (recordings before session 19 have none),
    then `more` (in `out` unless absolute)."""
    plane = [out / PLANE] if (out / PLANE).exists() else []
    return [default_config_path(), *plane, *(out / m for m in more)]


def _recording(out: Path) -> tuple[dict[str, Any], list[Call], list[str], ProfilerParams]:
    """A recording's run.json, its calls, the run's --set values and its own profiler
    settings (the defaults, its plane.yaml, then its cal.yaml)."""
    what = json.loads((out / "run.json").read_text())
    base = overrides(what["sensor"], what["sets"])
    own = load_settings(_configs(out, "cal.yaml"), base).profiler
    return what, load_calls(out), base, own


def replay(out: Path, variants: list[str], recalibrate: bool) -> int:
    configure_logging("json", "error")
    what, calls, base, own = _recording(out)
    again = profile_again(calls, own)
    same = [abs(again[c.seq].width_mm - c.recorded.width_mm) for c in calls
            if c.recorded.ok and again[c.seq].ok]
    lost = sum(c.recorded.ok != again[c.seq].ok for c in calls)
    print(f"== {what['sensor']} camera, {what['scenario']}, replayed, {machine()}")
    print(f"  check: the run's own settings give the run's widths: max |replayed - recorded| "
          f"{max(same, default=0.0):.2g} mm over {len(same)} calls, {lost} ok flags differ")
    runs = {}
    for v in variants:
        sets = [s for s in v.split(",") if s.strip()]
        settings = load_settings(_configs(out), base + sets)
        cal = out / "cal.yaml"
        with tempfile.TemporaryDirectory() as tmp:
            if recalibrate:
                cal = Path(tmp) / "cal.yaml"
                calibrate_on(out / what["reference"], cal, settings)
            params = load_settings(_configs(out, cal), base + sets).profiler
        label = f"{v or '(defaults)'} [{params.shape}, smear_px {params.sensor.smear_px:g}]"
        runs[label] = _scored(out / "run.sqlite", what["run_id"], calls,
                              profile_again(calls, params))
    _print(runs)
    return 0


def _mirrored_geometry(g: SliceGeometry) -> SliceGeometry:
    return SliceGeometry(g.origin, -np.asarray(g.along), -np.asarray(g.across), g.half_along_m,
                         g.half_across_m)


def _mirrored(p: SliceProfile | None) -> SliceProfile | None:
    """A warm start in the turned frame: the edges swapped and negated, the raw ones too."""
    if p is None or not p.ok or p.left_edge_mm is None:
        return p
    extra = dict(p.extra)
    raw = extra.get("sensor_raw")
    if raw is not None:
        extra["sensor_raw"] = {**raw, "left_edge_mm": -raw["right_edge_mm"],
                               "right_edge_mm": -raw["left_edge_mm"]}
    return replace(p, left_edge_mm=-p.right_edge_mm, right_edge_mm=-p.left_edge_mm,
                   centre_mm=-p.centre_mm, extra=extra)


def mirror(out: Path) -> int:
    configure_logging("json", "error")
    what, calls, _, params = _recording(out)
    as_run, turned = profile_again(calls, params), {}
    for c in calls:
        if c.depth is None:
            turned[c.seq] = c.recorded
            continue
        kwargs = dict(c.kwargs)
        kwargs["geometry"] = _mirrored_geometry(kwargs["geometry"])
        if kwargs.get("neighbour_hint_mm") is not None:
            kwargs["neighbour_hint_mm"] = -kwargs["neighbour_hint_mm"]
        if kwargs.get("shape") is not None and kwargs["shape"].skew:  # a learnt lean turns too
            kwargs["shape"] = replace(kwargs["shape"], skew=-kwargs["shape"].skew)
        previous = _mirrored(turned.get(c.previous_seq)) if c.previous_seq is not None else None
        turned[c.seq] = profile_frame(c.depth, c.K, c.T, params, previous=previous, **kwargs)
    # scored as the report scores: each way's own ok slices, the ends left out
    runs = [_replaced(out / "run.sqlite", what["run_id"], calls, r) for r in (as_run, turned)]
    print(f"== {what['sensor']} camera, {what['scenario']}: the bead frame turned 180 degrees")
    print("| bead | slices | as run: mean / RMS mm | turned: mean / RMS mm |")
    print("| --- | --- | --- | --- |")
    per_layer = []
    for layer in runs[0].layers:
        differences = []
        for bead in runs[0].bead_ids(layer):
            a, b = (laid_errors(run, bead) for run in runs)
            if a is None or b is None:
                continue
            print(f"| {bead} | {len(a[1])} / {len(b[1])} | {mean(a[1]):+.3f} / {rms(a[1]):.3f} | "
                  f"{mean(b[1]):+.3f} / {rms(b[1]):.3f} |")
            _, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
            differences.append(a[1][ia] - b[1][ib])
        if differences:
            d = np.concatenate(differences)
            per_layer.append(f"  layer {layer}: per-slice |as run - turned| RMS {rms(d):.3f} mm "
                             f"over {d.size} slices measured both ways")
    print("\n".join(per_layer))
    return 0


def _print(runs: dict[str, list[LaidSummary]]) -> None:
    print("| variant | layer | slices | width mean / RMS mm | height mean / RMS mm |")
    print("| --- | --- | --- | --- | --- |")
    for label, layers in runs.items():
        for s in layers:
            print(f"| {label} | {s.layer} | {s.slices} | {s.width_mean_mm:+.3f} / "
                  f"{s.width_rms_mm:.3f} | {s.height_mean_mm:+.3f} / {s.height_rms_mm:.3f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="run the calibrated job and keep the profiler's inputs")
    rec.add_argument("dir", type=Path)
    rec.add_argument("--sensor", default="stereo", choices=("stereo", "model"))
    rec.add_argument("--scenario", default="nominal", choices=("nominal", "underfill"))
    rec.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                     help="a setting for the reference beads, the calibration and the run")
    rep = sub.add_parser("replay", help="profile the recorded inputs with other settings")
    rep.add_argument("dir", type=Path)
    rep.add_argument("--variant", action="append", default=None,
                     help='comma-separated KEY=VALUE settings ("": the defaults); repeatable')
    rep.add_argument("--no-recalibrate", dest="recalibrate", action="store_false",
                     help="use the run's cal.yaml as it is instead of calibrating each variant")
    mir = sub.add_parser("mirror", help="the recorded inputs profiled in the turned bead frame")
    mir.add_argument("dir", type=Path)
    args = ap.parse_args(argv)
    if args.command == "record":
        return record(args.dir, args.sensor, args.scenario, args.sets)
    if args.command == "mirror":
        return mirror(args.dir)
    return replay(args.dir, args.variant or [""], args.recalibrate)


if __name__ == "__main__":
    raise SystemExit(main())
