"""The daemon's as-built map: each frame, after its control step, fused into the layer laid.

Where: after the slices and the control step of a frame (CaptureService.run), so the valve's
write never waits for it; what it costs is measured per frame (`ms`). Which pixels: those
that can see where the tool laid lately (its last RECENT_POSES positions while laying, one
a frame, and the bead starts and ends, grown by `asbuilt.margin_mm`), from the plate to 10 mm
above the tool: what changes is behind the nozzle, and the cost must not grow with the part. Which layer:
the one the robot announced last (LAYER_START, BEAD_START); frames in the travel after a
layer's last bead still add to it.
"""

from __future__ import annotations

import queue
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from cellctl.asbuilt.fusion import HeightFusion
from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.next_layer import LayerScales, next_layer_scales
from cellctl.asbuilt.plan import planned_surfaces
from cellctl.asbuilt.worker import FusionWorker
from cellctl.config.schema import AsbuiltSection
from cellctl.link.motion import Trajectory
from cellctl.link.pose_buffer import PoseBuffer
from cellctl.link.protocol import BeadEnd, BeadStart, JobStart, LayerStart, Message

RECENT_POSES = 90  # a second of frames at 90 fps: ~25 mm of path at 25 mm/s


def fusion_options(cfg: AsbuiltSection) -> dict[str, Any]:
    """HeightFusion's keyword arguments from the `asbuilt` settings."""
    return {"cell_mm": cfg.cell_mm, "extent_mm": cfg.extent_mm, "stride": cfg.stride,
            "average_frames": cfg.average_frames, "edge_slope": cfg.edge_slope,
            "edge_weight": cfg.edge_weight, "still_mm": cfg.still_mm,
            "still_deg": cfg.still_deg, "still_weight": cfg.still_weight}


class LiveFusion:
    def __init__(self, cfg: AsbuiltSection, buffer: PoseBuffer) -> None:
        self.cfg = cfg
        self.buffer = buffer
        # made at the job's first bead start: in a worker process (asbuilt.worker), or here
        self.fusion: FusionWorker | HeightFusion | None = None
        self._grid = fusion_options(cfg)
        # the worker is spawned now, with the daemon, not at the first bead: spawning takes
        # tens of milliseconds of the loop's time
        self._worker = FusionWorker(cpus=cfg.worker_cpus, **self._grid) if cfg.worker else None
        self.layer: int | None = None
        self._laying = False
        self._recent: deque[tuple[float, float, float]] = deque(maxlen=RECENT_POSES)
        self._top_mm = 0.0
        self.ms: deque[float] = deque(maxlen=5000)  # per fused frame
        # the next layer's factors from the map of the one below (next_layer.py): asked for
        # at each layer's first bead, handed to `on_scales` (the geometry correction) in the
        # loop when they come; `scale_params` are its gain and bounds
        self.on_scales: Callable[[int, LayerScales | str], None] | None = None
        self.scale_params: dict[str, float] = {}
        self._plans: tuple[Trajectory, Trajectory] | None = None
        self._asked: set[int] = set()
        self._answers: queue.SimpleQueue[tuple[int, LayerScales | str]] = queue.SimpleQueue()
        self.factors: dict[int, float | str] = {}  # per layer asked: median factor, or why none

    def wait_ready(self) -> bool:
        """Block until the fusion worker (if one) has started; False if it did not
        (worker.START_TIMEOUT_S)."""
        return self._worker is None or self._worker.wait_ready()

    def snapshot(self) -> dict[str, object]:
        """For `cellctl status`: the layer being mapped, the frames fused and skipped (a busy
        worker), the fusion's cost per frame, and each layer's next-layer factors."""
        ms = np.asarray(self.ms) if self.ms else None
        worker = self.fusion if isinstance(self.fusion, FusionWorker) else None
        fused = self.fusion.frames if isinstance(self.fusion, HeightFusion) else 0
        return {"layer": self.layer, "frames": fused if worker is None else worker.sent,
                "skipped": worker.skipped if worker is not None else 0,
                "ms_p50": None if ms is None else round(float(np.percentile(ms, 50)), 2),
                "ms_p99": None if ms is None else round(float(np.percentile(ms, 99)), 2),
                "next_layer": dict(self.factors)}

    def plans(self, design: Trajectory | None, jobs: Trajectory | None) -> None:
        """The part as designed and the job the robot runs: with both, each layer's beads get
        their factors from the map of the layer below."""
        if design is None or jobs is None:
            return
        self._plans = design, jobs
        if self._worker is not None:
            self._worker.plans(design, jobs)

    def on_event(self, msg: Message) -> None:
        if isinstance(msg, JobStart):  # a new job's layers are asked for again
            self._asked.clear()
        elif isinstance(msg, LayerStart):
            self.layer = msg.layer
        elif isinstance(msg, BeadStart):
            self.layer = msg.layer
            self._laying = True
            if self.fusion is None:  # the grid is placed where the job began
                if self._worker is not None:
                    self._worker.start_grid((msg.x, msg.y))
                    self.fusion = self._worker
                else:
                    self.fusion = HeightFusion((msg.x, msg.y), **self._grid)
            self._grow(msg.position_mm)
            if msg.layer > 0 and msg.layer not in self._asked:
                self._ask(msg.layer)
        elif isinstance(msg, BeadEnd):
            self._grow(msg.position_mm)
            self._laying = False

    def _ask(self, layer: int) -> None:
        """Ask for `layer`'s factors. The worker answers once the frames sent before are
        fused: at a layer's first bead the one below has been seen to its last end."""
        self._asked.add(layer)
        if self.on_scales is None or self._plans is None:
            return
        if isinstance(self.fusion, FusionWorker):
            self.fusion.request_scales(layer, **self.scale_params)
        else:  # in the loop: asbuilt.worker false (tests, the benchmark's one core)
            self._answers.put((layer, next_layer_scales(self.fusion, self._plans, layer,
                                                        **self.scale_params)))

    def poll(self) -> None:
        """Hand the answers that came to `on_scales` (called in the loop, each frame)."""
        if self.on_scales is None:
            return
        answers = self._worker.scales if isinstance(self.fusion, FusionWorker) else self._answers
        while True:
            try:
                layer, answer = answers.get_nowait()
            except queue.Empty:
                return
            self.factors[layer] = (answer if isinstance(answer, str)
                                   else round(float(np.median(answer.k)), 3))
            self.on_scales(layer, answer)

    def _grow(self, p: tuple[float, float, float] | np.ndarray) -> None:
        x, y, z = (float(v) for v in p[:3])
        self._recent.append((x, y, z))
        self._top_mm = max(self._top_mm, z)

    def on_frame(self, depth: np.ndarray, depth_scale_m: float | None, K: np.ndarray,
                 T_world_camera: np.ndarray | None) -> None:
        if self.fusion is None or self.layer is None or T_world_camera is None:
            return
        self.poll()
        t0 = time.perf_counter()
        if self._laying:
            pose = self.buffer.latest()
            if pose is not None:
                self._grow(pose.position)
        if not self._recent:
            return
        m = self.cfg.margin_mm
        xy = np.asarray(self._recent)[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        roi = (lo[0] - m, hi[0] + m, lo[1] - m, hi[1] + m, -5.0, self._top_mm + 10.0)
        self.fusion.add(depth, depth_scale_m, K, T_world_camera, self.layer, roi_mm=roi)
        self.ms.append((time.perf_counter() - t0) * 1000.0)

    def maps(self, design: Trajectory | None) -> dict[int, LayerGrid]:
        """Every layer's map, with its planned surface when the design is known; the worker
        is stopped."""
        if self.fusion is None:
            if self._worker is not None:
                self._worker.close()
            return {}
        maps = self.fusion.layers()
        if design is None or not maps:
            return maps
        # one planned painting for every layer, on the union of the maps (all cropped from
        # the same grid, so their cells line up), cut to each
        cell = self.cfg.cell_mm
        x0, y0 = min(g.x0_mm for g in maps.values()), min(g.y0_mm for g in maps.values())
        nx = max(round((g.x0_mm - x0) / cell) + g.shape[1] for g in maps.values())
        ny = max(round((g.y0_mm - y0) / cell) + g.shape[0] for g in maps.values())
        union = LayerGrid.empty(x0, y0, cell, (ny, nx))
        planned = planned_surfaces(design, union, sorted(maps))
        for layer, grid in maps.items():
            j, i = round((grid.x0_mm - x0) / cell), round((grid.y0_mm - y0) / cell)
            grid.planned = planned[layer][i:i + grid.shape[0], j:j + grid.shape[1]]
        return maps
