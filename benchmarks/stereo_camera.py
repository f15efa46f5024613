"""The stereo camera in the fake camera (issue 13, item 1): what a frame costs, and what the
profiler reads through it before any calibration.

(a) ms per 848x480 D405 frame on one core (pinned, OpenCV on 1 thread), the scene of
benchmarks/fake_camera_render.py (a 2-layer bead patch, the camera 120 mm above the top
layer, straight down): today's model (ray cast + SensorModel.apply) and the stereo sensor
(both views ray cast, IR images, StereoSGBM, the sub-pixel refinement, disparity to depth)
with matcher blocks 5 and 7;
median and p90 of consecutive calls, with the stereo sensor's two halves (views, matcher).
(b) held-out stereo frames (cellctl.evaluation.stereo_beads.benchmark_cases: parabolic,
cosine and elliptical beads 5-10 mm wide, 2-4.5 mm high, 9-14 cm away, baseline across and
along the bead, blocks 5 and 7), each measured as `cellctl profile FRAME.npz` measures one
file with the default configuration: width, height and area errors against what was laid
(RMS, mean, by baseline direction and by block). No calibration: these are the figures a
calibration has to correct (the issue's: width RMS 1.27 mm, height 0.40 mm low, area 14 %).
Targets: every held-out frame measures a bead; the model stays the default while the stereo
sensor cannot render a frame within the camera's frame period.
Run: .venv/bin/python benchmarks/stereo_camera.py [--beads N]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import check, machine, numpy_op_us, pin_one_core, summary, timings_us, unpin  # noqa: E402
from fake_camera_render import RES_MM, cameras, footprint_mm, paint  # noqa: E402

from cellctl.config import Settings  # noqa: E402
from cellctl.evaluation.stereo_beads import benchmark_cases, measure, render_case  # noqa: E402
from cellctl.physics.depth_render import d405_intrinsics  # noqa: E402
from cellctl.physics.heightmap import HeightMap  # noqa: E402
from cellctl.physics.heightmap_render import HeightMapRenderer  # noqa: E402
from cellctl.physics.sensor_model import sensor_model_for  # noqa: E402
from cellctl.physics.stereo import StereoParams, StereoSensor, refine_disparity  # noqa: E402

W, H = 848, 480


def _dist(name: str, t_us: np.ndarray) -> float:
    med, p90 = (float(np.percentile(t_us, q)) / 1000 for q in (50, 90))
    print(f"  {name:44} median {med:7.2f} ms  p90 {p90:7.2f}  ({t_us.size} calls)")
    return med


def speed(model_calls: int, stereo_calls: int) -> dict[str, float]:
    K = d405_intrinsics(W, H)
    T = cameras()["straight down"]
    lo, hi = footprint_mm(K, T).min(0) - 2.0, footprint_mm(K, T).max(0) + 2.0
    hm = HeightMap.empty((lo[0], hi[0]), (lo[1], hi[1]), RES_MM)
    paint(hm)
    rng = np.random.default_rng(3)
    out = np.empty((H, W), np.uint16)
    renderer, model = HeightMapRenderer(K, W, H), sensor_model_for("d405")
    depth = np.empty((H, W), np.float32)
    medians = {"model": _dist("model: render + sensor model", timings_us(
        lambda: model.apply(renderer.render(hm, T, out=depth), K, rng, out=out), model_calls))}
    for block in (5, 7):
        s = StereoSensor(K, W, H, StereoParams(block=block))
        views = timings_us(lambda s=s: s.views(hm, T, rng), stereo_calls, warmup=2)
        left, right = (v.copy() for v in s.views(hm, T, rng))
        match = timings_us(lambda s=s, a=left, b=right: s.depth_from_disparity(
            s.matcher.compute(a, b), out=out), stereo_calls, warmup=2)
        disp = s.matcher.compute(left, right).astype(np.float32) / 16.0
        refine = timings_us(lambda a=left, b=right, d=disp, k=block: refine_disparity(
            a, b, d, k), stereo_calls, warmup=2)
        whole = timings_us(lambda s=s: s.frame(hm, T, rng, out=out), stereo_calls, warmup=2)
        _dist(f"stereo block {block}: 2 views (render + IR)", views)
        _dist(f"stereo block {block}: SGBM + depth", match)
        _dist(f"stereo block {block}: sub-pixel refinement", refine)
        medians[f"stereo {block}"] = _dist(f"stereo block {block}: whole frame", whole)
    return medians


def _stats(err: np.ndarray) -> str:
    if not err.size:
        return "none"
    return f"RMS {np.sqrt(np.mean(err ** 2)):.3f}, mean {err.mean():+.3f}"


def accuracy(n: int) -> bool:
    params = Settings().profiler
    rows, failed = [], []
    t0 = time.perf_counter()
    for case in benchmark_cases(n):
        prof = measure(render_case(case), params)
        if not prof.ok:
            failed.append(f"{case}: {prof.reason}")
            continue
        rows.append((case, prof.width_mm - case.width_mm, prof.height_mm - case.height_mm,
                     100.0 * (prof.area_mm2 / case.area_mm2 - 1.0)))
    print(f"  {n} held-out frames rendered and measured in {time.perf_counter() - t0:.0f} s "
          f"(default profiler, shape learnt per frame, no calibration)")
    groups = {"all": rows}
    for key, pick in (("baseline", lambda c: c.baseline), ("block", lambda c: c.block),
                      ("shape", lambda c: c.shape)):
        for value in sorted({pick(r[0]) for r in rows}, key=str):
            groups[f"{key} {value}"] = [r for r in rows if pick(r[0]) == value]
    print(f"  {'':18} {'n':>3}  {'width (mm)':26} {'height (mm)':26} {'area (%)':26}")
    for name, sel in groups.items():
        w, h, a = (np.array([r[i] for r in sel]) for i in (1, 2, 3))
        print(f"  {name:18} {len(sel):3}  {_stats(w):26} {_stats(h):26} {_stats(a):26}")
    w = np.array([r[1] for r in rows])
    if w.size:
        print(f"  width error range {w.min():+.2f} .. {w.max():+.2f} mm; the issue's (another "
              f"renderer): RMS 1.27 mm, height 0.40 mm low, area 14 % RMS")
    for line in failed:
        print(f"  not measured: {line}")
    return check("every held-out stereo frame measures a bead", not failed,
                 f"{len(rows)} of {n} measured")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beads", type=int, default=48, help="held-out frames (default 48)")
    ap.add_argument("--calls", type=int, default=20, help="stereo frames timed per block")
    args = ap.parse_args([] if argv is None else argv)
    gc.collect()
    gc.freeze()
    print(f"== stereo camera on {machine()}")
    print(f"  yardstick: one small numpy operation costs {numpy_op_us():.2f} us here")
    threads = cv2.getNumThreads()
    print(f"  (a) per 848x480 frame, {pin_one_core()}, OpenCV on 1 thread")
    cv2.setNumThreads(1)
    try:
        med = speed(5 * args.calls, args.calls)
    finally:
        cv2.setNumThreads(threads)
        unpin()
    period_ms = 1000.0 / Settings().camera.fps
    for name, ms in med.items():
        print(f"  [INFO] {name}: {ms:.1f} ms a frame, {1000.0 / ms:.0f} fps on one core "
              f"({ms / med['model']:.1f}x the model; the camera's period {period_ms:.1f} ms)")
    slow = min(med["stereo 5"], med["stereo 7"]) > period_ms
    default = Settings().camera.fake.sensor
    check("the model stays the default while stereo cannot keep the frame rate",
          default == "model" or not slow,
          f"default camera.fake.sensor: {default}; stereo {med['stereo 5']:.0f} ms against "
          f"{period_ms:.1f} ms a frame")
    print("  (b) held-out stereo frames, uncalibrated")
    accuracy(args.beads)
    return summary()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
