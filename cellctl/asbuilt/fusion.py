"""Every depth frame, with the pose at its exposure, fused into a height map of each layer.

Why a running average and not the last look: a cell stays in a D405's view for ~100 mm of
travel behind and beside the nozzle (seconds, hundreds of frames), and one look at a 0.5 mm
cell is one or two pixels of noisy depth. Why not a plain mean over the layer: the surface
under a cell changes while the layer is laid (a bead lands on it), so old looks must give
way. Each cell keeps a mean over its last `average_frames` looks (an exponential average
once it has that many), and a look `rise_mm` above that mean starts it again: a bead laid on
the cell replaces the surface below at the first look, and the layer's map ends as the average
of its last looks.

Why a pixel hanging off its neighbours counts for little (`edge_weight`): a camera blurs
depth across a drop (a bead's edge over the plate, an end cap over the layer below), and those
pixels' points hang in the air between the top and the floor; binned, they pull the cell beside
the drop toward the floor, or the floor toward the top. A pixel whose depth differs from both
its neighbours of a row or of a column by more than `edge_slope` x its footprint is weighed
`edge_weight`. The top and the foot of a sharp cliff each have a near neighbour, and keep
their weight. Not left out: a cell only such pixels see (an end cap's rim seen once) still
gets their mean, so nothing planned goes unseen.

Why a frame from a camera that has not moved counts a tenth (`still_weight`): the robot waits
at a bead's end, between layers and at the job's end, and a camera at 90 fps then sends the
same view hundreds of times (in the simulated cell, 46 % of the frames come from a camera
standing still). Each look would count as new, and the average would end as that one view's,
with its one-sided errors at every edge. Still frames are not left out: the scene may change
under a camera that waits. They do not start a cell's average again (a look `rise_mm` above
it): from the job's end, 50 mm from a layer's far end caps, the blur across each cap's far
edge put points of its top in the cells beyond it, 2 mm above the floor there, frame after
frame. A bead laid under a waiting camera starts the cell again at the first frame after the
camera moves.

Frames while layer n is laid build layer n's map; cells never seen during it stay unseen
(NaN, count 0). The grid is the job's frame (the poses' work object) around where the job
began: `asbuilt.extent_mm` square, `asbuilt.cell_mm` cells. Pure numpy; a few milliseconds a
frame (benchmarks/asbuilt_map.py).
"""

from __future__ import annotations

import numpy as np

from cellctl.asbuilt.grid import LayerGrid
from cellctl.profiler.frame import SliceGeometry, crop_box


class HeightFusion:
    """`add(depth, scale, K, T_world_camera, layer)` per frame; `layers()` the maps so far."""

    def __init__(self, centre_xy_mm: tuple[float, float], *, cell_mm: float = 0.5,
                 extent_mm: float = 500.0, stride: int = 1, average_frames: int = 20,
                 z_range_mm: tuple[float, float] = (-20.0, 500.0), rise_mm: float = 0.5,
                 edge_slope: float | None = 2.0, edge_weight: float = 0.05,
                 still_mm: float = 0.3, still_deg: float = 0.5, still_weight: float = 0.1
                 ) -> None:
        n = int(np.ceil(extent_mm / cell_mm))
        self.cell_mm = float(cell_mm)
        self.x0_mm = float(centre_xy_mm[0]) - 0.5 * n * cell_mm
        self.y0_mm = float(centre_xy_mm[1]) - 0.5 * n * cell_mm
        self.n = n
        self.stride = int(stride)
        self.average_frames = int(average_frames)
        self.z_range_mm = z_range_mm
        self.rise_mm = float(rise_mm)
        self.edge_slope = None if edge_slope is None else float(edge_slope)
        self.edge_weight = float(edge_weight)
        self.still_mm, self.still_deg = float(still_mm), float(still_deg)
        self.still_weight = float(still_weight)
        self._last_view: np.ndarray | None = None  # T_world_camera of the last frame that moved
        self.frames = 0
        self._done: dict[int, LayerGrid] = {}
        self._layer: int | None = None
        self._mean = np.full((n, n), np.nan)
        self._count = np.zeros((n, n), np.int64)
        self._weight = np.zeros((n, n))  # the looks' weight since the cell's average (re)started
        self._rays: tuple[tuple[int, ...], np.ndarray, np.ndarray] | None = None

    def _ray_slopes(self, shape: tuple[int, int], K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = (*shape, *np.asarray(K).ravel().tolist())
        if self._rays is None or self._rays[0] != key:
            s = self.stride
            xr = (np.arange(0, shape[1], s) - K[0, 2]) / K[0, 0]
            yr = (np.arange(0, shape[0], s) - K[1, 2]) / K[1, 1]
            self._rays = (key, *np.meshgrid(xr, yr))
        return self._rays[1], self._rays[2]

    def add(self, depth: np.ndarray, depth_scale_m: float | None, K: np.ndarray,
            T_world_camera: np.ndarray, layer: int,
            roi_mm: tuple[float, float, float, float, float, float] | None = None, *,
            crop_at: tuple[int, int] = (0, 0), frame_shape: tuple[int, int] | None = None
            ) -> int:
        """Fuse one frame (raw units with `depth_scale_m`, else metres) seen from
        T_world_camera (metres) while `layer` is laid; returns the points fused. `roi_mm`
        (x_min, x_max, y_min, y_max, z_min, z_max, world mm): only the pixels that can see
        that box are looked at (the part, not the whole plate: a tenth of the frame).
        `depth` may be a crop of a `frame_shape` frame whose first pixel is `crop_at`."""
        if layer != self._layer:
            self._finish_layer()
            self._layer = layer
        s = self.stride
        T = np.asarray(T_world_camera, dtype=np.float64)
        view = self._view_weight(T)
        shape = frame_shape or depth.shape
        r0, c0 = crop_at
        rows, cols = slice(r0, r0 + depth.shape[0]), slice(c0, c0 + depth.shape[1])
        if roi_mm is not None:
            box = image_box(roi_mm, K, T, shape)
            if box is None:
                return 0
            rows = slice(max(rows.start, box[0].start), min(rows.stop, box[0].stop))
            cols = slice(max(cols.start, box[1].start), min(cols.stop, box[1].stop))
            if rows.start >= rows.stop or cols.start >= cols.stop:
                return 0
        xr_all, yr_all = self._ray_slopes(shape, K)
        r = slice(-(-rows.start // s), -(-rows.stop // s))  # the stride's samples inside
        c = slice(-(-cols.start // s), -(-cols.stop // s))
        d = np.asarray(depth)[r.start * s - r0:rows.stop - r0:s, c.start * s - c0:cols.stop - c0:s]
        xr, yr = xr_all[r, c][: d.shape[0], : d.shape[1]], yr_all[r, c][: d.shape[0], : d.shape[1]]
        valid = d > 0 if depth_scale_m is not None else np.isfinite(d) & (d > 0)
        z = d[valid].astype(np.float64) * (depth_scale_m or 1.0)
        if z.size == 0:
            return 0
        weight = np.ones(z.size)
        if self.edge_slope is not None:  # a pixel's footprint: depth x stride / focal length
            at_jump = depth_jumps(np.where(valid, d, 0), self.edge_slope * s / float(K[0, 0]))
            weight[at_jump[valid]] = self.edge_weight
        cam = np.stack([xr[valid] * z, yr[valid] * z, z])  # (3, N) metres
        world = (T[:3, :3] @ cam + T[:3, 3:4]) * 1000.0
        j = np.floor((world[0] - self.x0_mm) / self.cell_mm + 0.5).astype(np.int64)
        i = np.floor((world[1] - self.y0_mm) / self.cell_mm + 0.5).astype(np.int64)
        zw = world[2]
        keep = ((i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)
                & (zw > self.z_range_mm[0]) & (zw < self.z_range_mm[1]))
        if not keep.any():
            return 0
        i, j, zw, weight = i[keep], j[keep], zw[keep], weight[keep]
        i0, j0 = int(i.min()), int(j.min())
        h, w = int(i.max()) - i0 + 1, int(j.max()) - j0 + 1
        local = (i - i0) * w + (j - j0)
        counts = np.bincount(local, minlength=h * w).reshape(h, w)
        weights = np.bincount(local, weights=weight, minlength=h * w).reshape(h, w)
        sums = np.bincount(local, weights=zw * weight, minlength=h * w).reshape(h, w)
        seen = (weights > 0) if view > 0 else np.zeros(weights.shape, bool)  # weight 0: unseen
        look = np.divide(sums, weights, out=np.zeros_like(sums), where=seen)
        # a look counts as much as its pixels are trusted (1 when none hangs off its
        # neighbours) and as its view is new
        trust = np.divide(weights, counts, out=np.zeros_like(sums), where=seen) * view
        mean = self._mean[i0:i0 + h, j0:j0 + w]
        count = self._count[i0:i0 + h, j0:j0 + w]
        so_far = self._weight[i0:i0 + h, j0:j0 + w]
        # a look this far above the cell's mean is material laid since: the average starts
        # again from it (printing only adds; a camera that sees the cell seldom, a stereo
        # pair at a few frames a second, would otherwise keep the surface below for many).
        # Not from a camera that waits: from afar its one view puts a wall's top in the cell
        # beyond, again and again; what was laid under it starts the cell when it moves on
        risen = seen & (so_far > 0) & (look > mean + self.rise_mm) & (view == 1.0)
        so_far[risen] = 0
        n = np.minimum(so_far + trust, self.average_frames)
        first = seen & (so_far == 0)
        mean[first] = look[first]
        again = seen & ~first
        mean[again] += (look[again] - mean[again]) * trust[again] / n[again]
        so_far[seen] = n[seen]
        count[seen] += 1
        self.frames += 1
        return int(zw.size)

    def _view_weight(self, T: np.ndarray) -> float:
        """1 for a camera that moved `still_mm` or turned `still_deg` since the last frame
        that did, else `still_weight`."""
        last = self._last_view
        if last is not None:
            moved = 1000.0 * float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
            cos = 0.5 * (float(np.trace(last[:3, :3].T @ T[:3, :3])) - 1.0)
            turned = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
            if moved < self.still_mm and turned < self.still_deg:
                return self.still_weight
        self._last_view = T.copy()
        return 1.0

    def _finish_layer(self) -> None:
        if self._layer is None or not (self._count > 0).any():
            return
        self._done[self._layer] = self._current().cropped()
        self._mean = np.full((self.n, self.n), np.nan)
        self._count = np.zeros((self.n, self.n), np.int64)
        self._weight = np.zeros((self.n, self.n))

    def _current(self) -> LayerGrid:
        return LayerGrid(self.x0_mm, self.y0_mm, self.cell_mm, self._mean.copy(),
                         self._count.copy())

    def layers(self) -> dict[int, LayerGrid]:
        """Every layer's map so far (the one being laid included), cropped to what was seen."""
        out = dict(self._done)
        if self._layer is not None and (self._count > 0).any():
            out[self._layer] = self._current().cropped()
        return out


def depth_jumps(z: np.ndarray, slope_per_px: float) -> np.ndarray:
    """The pixels whose depth differs from both neighbours of a row, or both of a column, by
    more than `slope_per_px` x their depth: a point hanging between a top and a floor (a blur
    or a matcher's ramp across a drop), or a spike. The top of a sharp cliff and its foot each
    have one near neighbour, and are kept. z: 0 where there is none (a hole is no jump).
    float32 and one difference per neighbour pair: about 1 ms for a 300 x 420 crop."""
    z = np.asarray(z, dtype=np.float32)
    out = np.zeros(z.shape, bool)
    has = z > 0
    limit = np.float32(slope_per_px) * z
    for axis in (0, 1):
        n = z.shape[axis]
        a, b, before, after = ([slice(None)] * 2 for _ in range(4))
        a[axis], b[axis] = slice(0, n - 1), slice(1, n)
        before[axis], after[axis] = slice(0, n - 2), slice(1, n - 1)
        a, b = tuple(a), tuple(b)
        far = (np.abs(z[b] - z[a]) > limit[a]) & has[a] & has[b]  # pair k: pixels k, k + 1
        out[b][tuple(before)] |= far[tuple(before)] & far[tuple(after)]  # pixel k + 1's two
    return out


def image_box(roi_mm: tuple[float, ...], K: np.ndarray, T: np.ndarray,
              shape: tuple[int, ...]) -> tuple[slice, slice] | None:
    """The image rows and columns that can see the world box (None: none can): the
    profiler's slice crop (profiler.frame.crop_box) of the box as an axis-aligned slice."""
    x0, x1, y0, y1, z0, z1 = (float(v) / 1000.0 for v in roi_mm)
    box = SliceGeometry(np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), z0]),
                        np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]),
                        0.5 * (y1 - y0), 0.5 * (x1 - x0))
    got = crop_box(box, K, T, shape, z_max_mm=1000.0 * (z1 - z0), margin_px=0)
    return None if isinstance(got, str) else got
