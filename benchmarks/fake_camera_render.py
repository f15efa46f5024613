"""Fake depth camera speed: a 2-layer print patch rendered into a D405 848x480 depth frame.

Target (the fake camera device): render + SensorModel.apply <= 10 ms median per frame, on
this machine's 2 cores and pinned to one (reported both; OpenCV runs 1 thread when pinned,
as oversubscribing one core only adds switches), against the exact renderer
(cellctl.physics.depth_render.ray_depths, timed here on the same raster). Also: painting a
2.5 mm increment of a bead <= 1 ms median. Scene: 6 beads 6 x 2 mm at 5.5 mm pitch, 60 mm
long, and a second layer of 4 beads (the last one 25 mm laid), on a 0.1 mm raster covering
both cameras' footprints; the camera 120 mm above the top layer, looking straight down or
tilted 20 deg. Distributions are of one process's consecutive calls (median, p90, p99).
Run: .venv/bin/python benchmarks/fake_camera_render.py
"""

from __future__ import annotations

import gc
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import (  # noqa: E402
    check,
    hiccups,
    machine,
    numpy_op_us,
    pin_one_core,
    summary,
    timings_us,
    unpin,
)

from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics, ray_depths  # noqa: E402
from cellctl.physics.heightmap import HeightMap, deposit_bead  # noqa: E402
from cellctl.physics.heightmap_render import HeightMapRenderer  # noqa: E402
from cellctl.physics.sensor_model import sensor_model_for  # noqa: E402

W, H = 848, 480
RES_MM = 0.1
WIDTH_MM, HEIGHT_MM, PITCH_MM, LENGTH_MM = 6.0, 2.0, 5.5, 60.0
LAYER_MM = (2.0 / 3.0) * WIDTH_MM * HEIGHT_MM / PITCH_MM  # parabolic area / pitch: 1.45 mm
TOP_MM = LAYER_MM + HEIGHT_MM
STANDOFF_M = 0.120
TARGET_MS = 10.0


def cameras() -> dict[str, np.ndarray]:
    h = 1e-3 * TOP_MM + STANDOFF_M
    centre_y = 1e-3 * LENGTH_MM / 2
    tilt = 20.0
    return {
        "straight down": camera_looking_down(h, y_m=centre_y),
        "tilted 20 deg": camera_looking_down(h, y_m=centre_y - h * math.tan(math.radians(tilt)),
                                             tilt_deg=tilt),
    }


def footprint_mm(K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Where the image corners' rays meet z = 0 (mm), (4, 2)."""
    corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], float)
    w = (corners @ np.linalg.inv(K).T) @ T[:3, :3].T
    c = T[:3, 3]
    return 1e3 * (c[:2] + (-c[2] / w[:, 2])[:, None] * w[:, :2])


def paint(hm: HeightMap, step_mm: float = 2.5) -> np.ndarray:
    """The patch, laid in increments as a printer would; returns the increments' times (us)."""
    times = []
    layers = [(0.0, [(i - 2.5) * PITCH_MM for i in range(6)], [LENGTH_MM] * 6),
              (LAYER_MM, [(i - 1.5) * PITCH_MM for i in range(4)], [LENGTH_MM] * 3 + [25.0])]
    for base, centres, lengths in layers:
        for x, length in zip(centres, lengths, strict=True):
            path = np.array([[x, 0.0], [x, LENGTH_MM]])
            s = 0.0
            while s < length:
                t0 = time.perf_counter()
                deposit_bead(hm, path, s, min(s + step_mm, length), base, WIDTH_MM, HEIGHT_MM)
                times.append(time.perf_counter() - t0)
                s += step_mm
    return 1e6 * np.array(times)


def march_first_hit(hm: HeightMap, K: np.ndarray, T: np.ndarray, rows: np.ndarray,
                    cols: np.ndarray, z_max: float) -> np.ndarray:
    """Camera depth (m) of the first crossing down each pixel's ray: 20 um steps from above
    the top, then bisection in the first step that ends in the material."""
    w = np.stack([cols, rows, np.ones_like(rows)], -1).astype(float) @ np.linalg.inv(K).T
    w = w @ T[:3, :3].T
    c = 1e3 * T[:3, 3]
    dx, dy = w[:, 0] / w[:, 2], w[:, 1] / w[:, 2]
    x0, y0 = c[0] - c[2] * dx, c[1] - c[2] * dy

    def sunk(z: np.ndarray) -> np.ndarray:
        return hm.z_at(x0[:, None] + z * dx[:, None], y0[:, None] + z * dy[:, None]) >= z

    z = np.arange(z_max + 0.01, -0.05, -0.02)[None, :]
    first = np.argmax(sunk(z), axis=1)
    hi, lo = z[0, first - 1], z[0, first]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        down = sunk(mid[:, None])[:, 0]
        lo, hi = np.where(down, mid, lo), np.where(down, hi, mid)
    return 1e-3 * (0.5 * (lo + hi) - c[2]) / w[:, 2]


def _report(name: str, t_us: np.ndarray) -> tuple[float, float, float]:
    med, p90, p99 = (float(np.percentile(t_us, q)) / 1000 for q in (50, 90, 99))
    print(f"  {name:52} median {med:6.2f} ms  p90 {p90:6.2f}  p99 {p99:6.2f}  ({t_us.size} calls)")
    return med, p90, p99


def run(label: str, hm: HeightMap, K: np.ndarray, poses: dict[str, np.ndarray], calls: int,
        exact_ms: dict[str, float]) -> None:
    renderer = HeightMapRenderer(K, W, H)
    sensor = sensor_model_for("d405")
    rng = np.random.default_rng(3)
    depth = np.empty((H, W), np.float32)
    units = np.empty((H, W), np.uint16)
    for pose, T in poses.items():
        render_us = timings_us(lambda T=T: renderer.render(hm, T, out=depth), calls)
        _report(f"{label}, {pose}: render", render_us)
        frame = depth.copy()
        sensor_us = timings_us(lambda f=frame: sensor.apply(f, K, rng, out=units), calls)
        _report(f"{label}, {pose}: sensor alone", sensor_us)
        both_us = timings_us(lambda T=T: sensor.apply(renderer.render(hm, T, out=depth), K, rng,
                                                      out=units), calls)
        med, _, p99 = _report(f"{label}, {pose}: render + sensor", both_us)
        check(f"{label}, {pose}: render + sensor <= {TARGET_MS:.0f} ms median", med <= TARGET_MS,
              f"{med:.2f} ms median, {p99:.2f} ms p99; {exact_ms[pose] / med:.0f}x faster than "
              f"ray_depths' {exact_ms[pose]:.0f} ms (render alone)")


def main(calls: int = 300) -> int:
    gc.collect()
    gc.freeze()
    print(f"== fake camera render on {machine()}")
    op = numpy_op_us()
    print(f"  yardstick: one small numpy operation costs {op:.2f} us here")
    K = d405_intrinsics(W, H)
    poses = cameras()
    feet = np.concatenate([footprint_mm(K, T) for T in poses.values()])
    lo, hi = feet.min(0) - 2.0, feet.max(0) + 2.0
    hm = HeightMap.empty((lo[0], hi[0]), (lo[1], hi[1]), RES_MM)
    inc_us = paint(hm)
    ny, nx = hm.shape
    print(f"  scene: {ny} x {nx} raster at {RES_MM} mm ({hm.heights_mm.nbytes / 2**20:.0f} MB), "
          f"top layer at {TOP_MM:.2f} mm; camera {1e3 * STANDOFF_M:.0f} mm above it")
    med, _, p99 = _report("deposit a 2.5 mm increment (6 x 2 mm bead)", inc_us)
    check("2.5 mm increment <= 1 ms median", med <= 1.0, f"{1e3 * med:.0f} us median, "
          f"{1e3 * p99:.0f} us p99 over {inc_us.size} increments")

    renderer = HeightMapRenderer(K, W, H)
    exact_ms = {}
    for pose, T in poses.items():  # the fast render against an exact cast of the same raster
        fast = renderer.render(hm, T).astype(float)
        t0 = time.perf_counter()
        ref = ray_depths(hm.z_at, K, T, W, H)
        exact_ms[pose] = 1e3 * (time.perf_counter() - t0)
        # ray_depths starts on z = 0 and does not see occluders (nor converge on cliffs):
        # where the two disagree, a march down the ray decides
        disputed = ~((np.abs(fast - ref) <= 5e-6) | (np.isnan(fast) & np.isnan(ref)))
        rows, cols = np.nonzero(disputed)
        marched = march_first_hit(hm, K, T, rows, cols, float(hm.heights_mm.max()))
        fast_right = int((np.abs(fast[rows, cols] - marched) <= 5e-6).sum())
        ref[rows, cols] = marched
        both = np.isfinite(fast) & np.isfinite(ref)
        err = np.abs(fast - ref)[both]
        print(f"  {pose}: vs an exact cast of the raster: max {1e6 * err.max():.2f} um, "
              f"RMS {1e6 * np.sqrt(np.mean(err**2)):.3f} um over {both.sum()} pixels "
              f"({int((np.isfinite(fast) != np.isfinite(ref)).sum())} differ in validity); "
              f"ray_depths missed {rows.size} first hits (occluded or unconverged), "
              f"the march confirms {fast_right} of the fast render's; "
              f"ray_depths took {exact_ms[pose]:.0f} ms")

    rate, longest, lost = hiccups(2.0)
    print(f"  noise floor: {rate:.0f} hold-ups > 1 ms a second, longest {longest:.1f} ms, "
          f"{100 * lost:.1f}% of the time lost")
    threads = cv2.getNumThreads()
    run(f"{len(os.sched_getaffinity(0))} cores", hm, K, poses, calls, exact_ms)
    print(f"  {pin_one_core()}")
    cv2.setNumThreads(1)
    try:
        run("1 core", hm, K, poses, calls, exact_ms)
    finally:
        cv2.setNumThreads(threads)
        unpin()
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
