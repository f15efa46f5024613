"""Issue 15's numbers: the as-built map against the true surface, and what fusing costs.

1. Fusion speed on one core: the simulated cell's part (5 beads, 2 layers, the model camera)
   seen by the camera as the tool lays each layer-1 bead, every frame fused in this process
   (pinned to one core, as `asbuilt.worker: false` would): ms per frame, against the 11.1 ms
   between frames at 90 fps.
2. The simulated cell, nominal and underfill, with `asbuilt.enabled: true`, through the model
   camera and the stereo camera: per layer, the map against the true surface
   (truth/layer-N.npz: what the scene painted) over the cells beads cover whole (targets: RMS
   <= 0.1 mm model, <= 0.25 mm stereo), with the cells they cover in part or that hold a wall
   (a bead's foot, an end cap standing on the layer below, the steps between layer-1 beads:
   no one height describes such a cell; asbuilt/truth.py WALL_MM) beside it; and the share of
   the planned bead cells the map saw (>= 98 %).
3. The groove: underfill's third bead is laid 1.5 mm off the pitch the part was designed
   with; the deviation map (as built minus the design) shows it as an underfilled region,
   where it is, on layer 0 and on layer 1.
4. The next layer corrected from the map (control.layer_from_map): the part as laid (the
   truth) against the design, per layer, with the correction off (the slices' crests only),
   on, and on with control.map_under_weight 3 (stock to machine), on nominal and underfill
   through the model camera: whole-layer RMS, the bead ends, the area under and over the
   design by more than asbuilt.tolerance_mm, and the groove (the cells beside the off-pitch
   bead that layer 0 left more than the tolerance low) on each layer.
The frame-to-valve p99 with fusion on: benchmarks/daemon_latency.py --set asbuilt.enabled=true.
Run: .venv/bin/python benchmarks/asbuilt_map.py [--sensors model,stereo] [--skip-next-layer]
(about 3 minutes, 6 more for the next layer)
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, machine, numpy_op_us, pin_one_core, summary, unpin  # noqa: E402

from cellctl.asbuilt.deviation import LayerDeviation, deviation  # noqa: E402
from cellctl.asbuilt.fusion import HeightFusion  # noqa: E402
from cellctl.config import load_settings  # noqa: E402
from cellctl.link.motion import TOOL_DOWN  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.physics.heightmap import HeightMap, deposit_bead  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402
from devices.fake_sensor import fake_intrinsics, frame_sensor_for  # noqa: E402
from devices.mount import CameraMount  # noqa: E402

TARGET_MM = {"model": 0.1, "stereo": 0.25}
COVERED = 0.98
FRAME_BUDGET_MS = 1000.0 / 90.0


def fusion_speed() -> None:
    settings = load_settings(None, ["logging.level=error"])
    cam = settings.camera
    sensor, K, mount = frame_sensor_for(cam), fake_intrinsics(cam), CameraMount(cam)
    hm = HeightMap.empty((-80, 110), (-80, 130), 0.1)
    for layer in range(2):
        for k in range(5):
            deposit_bead(hm, np.array([[7.0 * k, 0], [7.0 * k, 50]]), 0, 50, 2.0 * layer, 6.0,
                         2.0, "parabolic")
    rng = np.random.default_rng(0)
    frames = []
    for k in range(5):
        for y in np.arange(0.0, 50.0, 25.0 / 90.0 * 3):  # every third frame at 25 mm/s
            T = mount.uncorrected(np.array([7.0 * k, y, 4.0]), TOOL_DOWN)
            frames.append((sensor.frame(hm, T, rng), T, (7.0 * k, y)))
    fusion = HeightFusion((14.0, 25.0), cell_mm=settings.asbuilt.cell_mm)
    margin = settings.asbuilt.margin_mm
    where = pin_one_core()
    ms = []
    try:
        for depth, T, (x, y) in frames:
            roi = (x - margin, x + margin, y - 25.0 - margin, y + 25.0 + margin, -5.0, 14.0)
            t0 = time.perf_counter()
            fusion.add(depth, sensor.depth_scale_m, K, T, 1, roi_mm=roi)
            ms.append((time.perf_counter() - t0) * 1000.0)
        yard = numpy_op_us()
    finally:
        unpin()
    ms = np.array(ms)
    p50, p99 = np.percentile(ms, [50, 99])
    print(f"  fusion, one core ({where}), {ms.size} frames of the cell's part: p50 {p50:.2f} ms, "
          f"p99 {p99:.2f} ms, max {ms.max():.2f} ms ({p50 * 1000 / yard:.0f} numpy-op "
          f"yardsticks of {yard:.2f} us)")
    check("fusion keeps up with 90 fps on one core", p99 <= FRAME_BUDGET_MS,
          f"p99 {p99:.2f} ms per frame against {FRAME_BUDGET_MS:.1f} ms between frames")


def cell_runs(sensors: list[str], tmp: Path) -> None:
    print("| camera | scenario | layer | whole cells RMS / mean / max mm | part and wall cells "
          "RMS mm (share) | planned cells seen | fusion ms p50 / p99 | frame-valve p99 ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    grooves = {}
    for sensor in sensors:
        for scenario in ("nominal", "underfill"):
            settings = load_settings(None, [f"camera.fake.sensor={sensor}", "logging.level=error",
                                            "asbuilt.enabled=true"])
            out = tmp / f"{sensor}-{scenario}"
            result = asyncio.run(simulate(settings, scenario, db_path=out / "runs.sqlite",
                                          truth_dir=out / "truth"))
            rows = result.map_vs_truth
            for layer, r in sorted(rows.items()):
                print(f"| {sensor} | {scenario} | {layer} | {r['rms_mm']:.3f} / "
                      f"{r['mean_mm']:+.3f} / {r['max_abs_mm']:.2f} | {r['edge_rms_mm']:.3f} "
                      f"({100 * r['edge_share']:.0f} %) | {100 * r.get('planned_covered', 0):.1f} "
                      f"% | {result.fusion_ms_p50:.2f} / {result.fusion_ms_p99:.2f} | "
                      f"{result.latency_p99_ms:.1f} |")
            for layer, r in sorted(rows.items()):
                check(f"{sensor}, {scenario}, layer {layer}: map vs truth RMS <= "
                      f"{TARGET_MM[sensor]:g} mm over the cells beads cover",
                      r["rms_mm"] <= TARGET_MM[sensor], f"{r['rms_mm']:.3f} mm")
                check(f"{sensor}, {scenario}, layer {layer}: >= 98 % of the planned bead cells",
                      r.get("planned_covered", 0.0) >= COVERED,
                      f"{100 * r.get('planned_covered', 0.0):.1f} %")
            if scenario == "underfill":
                grooves[sensor] = _groove(out, result.run_id, settings.asbuilt.tolerance_mm)
    for sensor, lines in grooves.items():
        print(f"  the groove ({sensor}): underfill's bead 2 laid at x = 15.5 mm, designed at 14 "
              f"(its foot 1.5 mm off the design's, at x = 11-12.5)")
        for line in lines:
            print(f"    {line}")


def _groove(out: Path, run_id: int, tolerance_mm: float) -> list[str]:
    from cellctl.asbuilt.grid import LayerGrid
    from cellctl.store import layer_map_blobs

    lines = []
    for layer, blob in layer_map_blobs(out / "runs.sqlite", run_id).items():
        dev = deviation(LayerGrid.from_bytes(blob), layer, tolerance_mm)
        if not isinstance(dev, LayerDeviation):
            lines.append(dev)
            continue
        near = [r for r in dev.regions if r.kind == "under" and 9.0 < r.x_mm < 13.5
                and 5.0 < r.y_mm < 45.0]
        what = (", ".join(f"{r.area_mm2:.0f} mm² at x {r.x_mm:.1f} mm, {r.extreme_mm:+.2f} mm"
                          for r in near) or "none beyond the tolerance")
        lines.append(f"layer {layer}: underfilled beside the off-pitch bead: {what}")
    return lines


NEXT_LAYER = {"off": ["control.layer_from_map=false"], "on": [],
              "on, under x3": ["control.map_under_weight=3"]}


def next_layer(tmp: Path) -> None:
    """The part as laid against the design, with and without the map's next-layer factors."""
    from cellctl.asbuilt.grid import LayerGrid
    from cellctl.asbuilt.plan import planned_surfaces
    from cellctl.link.motion import plan_job
    from cellctl.sim.scenarios import cell_job

    design = plan_job(cell_job(0.0))
    print("| scenario | next layer | layer | RMS mm | ends RMS / mean mm | under / over area "
          "mm² | groove mean / min mm |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    scores: dict[tuple[str, str], dict[int, dict[str, float]]] = {}
    for scenario in ("nominal", "underfill"):
        groove = None
        for name, extra in NEXT_LAYER.items():
            settings = load_settings(None, ["logging.level=error", "asbuilt.enabled=true",
                                            *extra])
            out = tmp / f"next-{scenario}-{name.replace(' ', '').replace(',', '-')}"
            asyncio.run(simulate(settings, scenario, db_path=out / "runs.sqlite",
                                 truth_dir=out / "truth"))
            tol = settings.asbuilt.tolerance_mm
            scores[scenario, name] = {}
            for layer in (0, 1):
                truth = LayerGrid.load(out / "truth" / f"layer-{layer}.npz")
                dev = truth.height - planned_surfaces(design, truth, [layer])[layer]
                if groove is None:  # layer 0 of the first run: beside the off-pitch bead
                    groove = _world_mask(truth, dev < -tol, (9.0, 14.0, 5.0, 45.0))
                r = _laid_vs_design(dev, truth, design, tol, groove(truth))
                scores[scenario, name][layer] = r
                print(f"| {scenario} | {name} | {layer} | {r['rms']:.3f} | {r['ends_rms']:.2f} "
                      f"/ {r['ends_mean']:+.2f} | {r['under']:.0f} / {r['over']:.0f} | "
                      + (f"{r['groove_mean']:+.2f} / {r['groove_min']:+.2f} |"
                         if scenario == "underfill" else "- |"))
    for scenario in ("nominal", "underfill"):
        off, on = scores[scenario, "off"][1], scores[scenario, "on"][1]
        check(f"{scenario}: layer 1 laid nearer the design with the map's factors",
              on["rms"] < off["rms"], f"RMS {off['rms']:.3f} -> {on['rms']:.3f} mm")
    g0 = scores["underfill", "off"][0]["groove_mean"]
    for name in ("on", "on, under x3"):
        g_off, g_on = (scores["underfill", n][1]["groove_mean"] for n in ("off", name))
        check(f"underfill, {name}: the groove deepens less on layer 1",
              g_on > g_off, f"layer 0 {g0:+.2f} mm; layer 1 {g_off:+.2f} mm off, "
              f"{g_on:+.2f} mm {name}: {100 * (g_on - g_off) / (g0 - g_off):.0f} % of its "
              f"deepening taken up; layer 1's groove {100 * g_on / g0:.0f} % as deep as layer 0's")


def _world_mask(grid, mask: np.ndarray, box: tuple[float, float, float, float]):
    """`mask` of `grid`'s cells inside the world box, as a function giving it on any grid of
    the same cell size (the maps' grids differ from run to run and layer to layer)."""
    xs, ys = grid.centres()
    gx, gy = np.meshgrid(xs, ys)
    x0, x1, y0, y1 = box
    keep = mask & (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1)

    def on(other) -> np.ndarray:
        ox, oy = other.centres()
        centres = np.stack(np.meshgrid(ox, oy), axis=-1)
        return grid.sample(keep.astype(float), centres) > 0.5  # NaN (outside): False

    return on


def _laid_vs_design(dev: np.ndarray, truth, design, tol: float, groove: np.ndarray
                    ) -> dict[str, float]:
    """Scores of one layer as laid minus the design: over every cell either has material,
    at the bead ends (within a bead width of an end point), and over the groove's cells."""
    xs, ys = truth.centres()
    gx, gy = np.meshgrid(xs, ys)
    ends = np.zeros(dev.shape, bool)
    for i, bead in enumerate(design.beads):
        for x, y in design.bead_path(i)[[0, -1], :2]:
            ends |= np.hypot(gx - x, gy - y) < bead.width_mm
    m = np.isfinite(dev)
    area = truth.cell_mm**2
    g = groove & m
    return {"rms": float(np.sqrt(np.mean(dev[m] ** 2))),
            "ends_rms": float(np.sqrt(np.mean(dev[m & ends] ** 2))),
            "ends_mean": float(np.mean(dev[m & ends])),
            "under": float((dev[m] < -tol).sum() * area), "over": float((dev[m] > tol).sum() * area),
            "groove_mean": float(dev[g].mean()) if g.any() else float("nan"),
            "groove_min": float(dev[g].min()) if g.any() else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensors", default="model,stereo")
    ap.add_argument("--skip-next-layer", action="store_true")
    args = ap.parse_args(argv)
    configure_logging("json", "error")
    print(f"== the as-built map, {machine()}")
    fusion_speed()
    with tempfile.TemporaryDirectory() as tmp:
        cell_runs(args.sensors.split(","), Path(tmp))
        if not args.skip_next_layer:
            next_layer(Path(tmp))
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
