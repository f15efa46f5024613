"""Issue 15's map, one fusion setting against another on the same frames: a simulated run's
fusion inputs recorded once, then replayed through HeightFusion with other `asbuilt.*` values.

Why: a simulated run is in real time and never sends the same frames twice. The map's layer-1
RMS moves by about 0.02 mm from run to run, as much as most changes to the fusion, so two
runs cannot tell two settings apart. A replay can: its frames, poses and layers are the run's.

  record DIR [--sensor model|stereo] [--scenario nominal|underfill]
      the run (asbuilt on, fused in this process) and, in DIR, what the fusion was given
      (frames.pkl: each frame cropped as the worker is sent it), the truth (truth/) and the
      run's maps (maps/, for their planned surfaces). About a minute; 0.1-0.3 GB.
  replay DIR [--variant "asbuilt.KEY=VALUE,..."] ...
      each variant (none: the defaults) against the truth, per layer: the whole-cell RMS, the
      part and wall cells' RMS, the planned cells seen (asbuilt/truth.py map_vs_truth). All
      variants in one pass over the frames. Seconds.
Run: .venv/bin/python benchmarks/asbuilt_replay.py record /tmp/rec-model
     .venv/bin/python benchmarks/asbuilt_replay.py replay /tmp/rec-model \\
         --variant "" --variant "asbuilt.edge_slope=null,asbuilt.still_weight=1"
"""

from __future__ import annotations

import argparse
import asyncio
import json
import pickle
import sys
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import machine  # noqa: E402

from cellctl.asbuilt import fusion as fusion_module  # noqa: E402
from cellctl.asbuilt.fusion import HeightFusion, image_box  # noqa: E402
from cellctl.asbuilt.grid import LayerGrid  # noqa: E402
from cellctl.asbuilt.live import fusion_options  # noqa: E402
from cellctl.asbuilt.truth import map_vs_truth  # noqa: E402
from cellctl.config import load_settings  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402
from cellctl.store import layer_map_blobs  # noqa: E402


def record(out: Path, sensor: str, scenario: str) -> int:
    out.mkdir(parents=True, exist_ok=True)
    settings = load_settings(None, [f"camera.fake.sensor={sensor}", "logging.level=error",
                                    "asbuilt.enabled=true", "asbuilt.worker=false"])
    sink = (out / "frames.pkl").open("wb")
    fuse = HeightFusion.add

    def add(self, depth, depth_scale_m, K, T, layer, roi_mm=None, *, crop_at=(0, 0),
            frame_shape=None):
        if not getattr(self, "_told", False):  # the run's one fusion: its grid first
            self._told = True
            pickle.dump(("grid", self.x0_mm, self.y0_mm, self.n, self.cell_mm), sink)
        shape = frame_shape or depth.shape
        box = image_box(roi_mm, K, T, shape) if roi_mm is not None else None
        if box is None:  # sees nothing, but still a view (HeightFusion's still camera)
            crop, at = np.array(depth[:1, :1]), (0, 0)
        elif crop_at == (0, 0) and depth.shape == tuple(shape):
            rows, cols = box  # what the worker would be sent
            crop, at = depth[rows, cols].copy(), (rows.start, cols.start)
        else:
            crop, at = np.array(depth), crop_at
        pickle.dump(("frame", crop, depth_scale_m, np.array(K), np.array(T), layer, roi_mm,
                     at, tuple(shape)), sink)
        return fuse(self, depth, depth_scale_m, K, T, layer, roi_mm, crop_at=crop_at,
                    frame_shape=frame_shape)

    fusion_module.HeightFusion.add = add
    try:
        result = asyncio.run(simulate(settings, scenario, db_path=out / "runs.sqlite",
                                      truth_dir=out / "truth"))
    finally:
        fusion_module.HeightFusion.add = fuse
        sink.close()
    for layer, blob in layer_map_blobs(out / "runs.sqlite", result.run_id).items():
        LayerGrid.from_bytes(blob).save(out / "maps" / f"layer-{layer}.npz")
    (out / "run.json").write_text(json.dumps({"sensor": sensor, "scenario": scenario}))
    print(f"recorded {sensor} {scenario} in {out}: the run's own map against the truth:")
    _print({"(the run)": result.map_vs_truth})
    return 0


def _frames(path: Path) -> Iterator[tuple]:
    with path.open("rb") as f:
        while True:
            try:
                yield pickle.load(f)
            except EOFError:
                return


def replay(out: Path, variants: list[str]) -> int:
    configure_logging("json", "error")
    fusions: dict[str, HeightFusion] = {}
    for item in _frames(out / "frames.pkl"):
        if item[0] == "grid":
            _, x0, y0, n, cell = item
            centre = (x0 + 0.5 * n * cell, y0 + 0.5 * n * cell)  # the recorded grid exactly
            for v in variants:
                sets = [s for s in v.split(",") if s.strip()]
                cfg = load_settings(None, sets).asbuilt
                fusions[v] = HeightFusion(centre, **fusion_options(cfg))
            continue
        _, crop, scale, K, T, layer, roi, at, shape = item
        for f in fusions.values():
            f.add(crop, scale, K, T, layer, roi, crop_at=at, frame_shape=shape)
    truth = {int(p.stem.split("-")[1]): LayerGrid.load(p)
             for p in sorted((out / "truth").glob("layer-*.npz"))}
    planned = {int(p.stem.split("-")[1]): LayerGrid.load(p).planned  # read once, not per variant
               for p in (out / "maps").glob("layer-*.npz")}
    runs = {}
    for v, f in fusions.items():
        runs[v or "(defaults)"] = map_vs_truth(_on(f.layers(), truth, planned), truth)
    what = json.loads((out / "run.json").read_text())
    print(f"== {what['sensor']} camera, {what['scenario']}, replayed, {machine()}")
    _print(runs)
    return 0


def _on(maps: dict[int, LayerGrid], truth: dict[int, LayerGrid],
        planned: dict[int, np.ndarray | None]) -> dict[int, LayerGrid]:
    """Each layer's map on its truth's cells, with the run's planned surface (the grids share
    their lattice: the truth was made on the run's maps)."""
    placed = {}
    for layer, g in maps.items():
        t = truth.get(layer)
        if t is None:
            continue
        xs, ys = t.centres()
        at = np.stack(np.meshgrid(xs, ys), axis=-1)
        count = g.sample(g.count.astype(float), at)
        placed[layer] = LayerGrid(t.x0_mm, t.y0_mm, t.cell_mm, g.sample(g.height, at),
                                  np.nan_to_num(count).astype(np.int64), planned.get(layer))
    return placed


def _print(runs: dict[str, dict[int, dict[str, float]]]) -> None:
    print("| variant | layer | whole cells RMS / mean mm | part and wall cells RMS mm | "
          "planned cells seen |")
    print("| --- | --- | --- | --- | --- |")
    for name, rows in runs.items():
        for layer, r in sorted(rows.items()):
            seen = r.get("planned_covered")
            print(f"| {name} | {layer} | {r['rms_mm']:.4f} / {r['mean_mm']:+.4f} | "
                  f"{r['edge_rms_mm']:.3f} | "
                  + (f"{100 * seen:.1f} % |" if seen is not None else "- |"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("dir", type=Path)
    rec.add_argument("--sensor", default="model", choices=("model", "stereo"))
    rec.add_argument("--scenario", default="nominal", choices=("nominal", "underfill"))
    rep = sub.add_parser("replay")
    rep.add_argument("dir", type=Path)
    rep.add_argument("--variant", action="append", default=None,
                     help='comma-separated asbuilt.KEY=VALUE settings; "" for the defaults')
    args = ap.parse_args(argv)
    if args.what == "record":
        configure_logging("json", "error")
        return record(args.dir, args.sensor, args.scenario)
    return replay(args.dir, args.variant if args.variant is not None else [""])


if __name__ == "__main__":
    raise SystemExit(main())
