"""The next layer's section, read from the map of the layer it is laid on (issue 15).

The slices' layer-to-layer correction (control/geometry.py) knows layer n only at each
slice's crest, under its bead's path: a groove between two beads, or a foot laid thin, lies
under no slice. The map knows all of layer n. So, before layer n+1 is laid, each of its beads
gets an area factor k along its path, every STEP_MM, chosen as follows.

- Across the bead, its lane is sampled: the points nearer its path than any other path of
  layer n+1, up to LANE_WIDTHS of its width from it. A groove between two beads of layer n
  falls in the lanes of the beads of layer n+1 beside it.
- A bead laid with factor k stands on the surface under its path, as the process lays one.
  Its parabolic section is sqrt(k) wider and higher than the target; the profiler and the
  process simulator share that model. Where the surface beside it is higher, that surface
  stays.
- k is the factor that brings the lane's top nearest, in least squares, to the part as
  designed after layer n+1. Where the design has nothing, the target is what stands there, so
  spreading onto bare plate counts against k.
- Then k is shrunk towards 1 by the learning gain (on sqrt k, as the slices' correction is on
  height), and bounded.

The lanes come from the job the robot runs, since that is where the beads will lay. The
targets come from the part as designed. So a bead laid off its pitch is not pulled back:
its neighbours and itself fill what the design wanted in their lanes.

Pure numpy, once per layer, in the fusion worker (about 0.1 s for the simulated cell's
layer). The loop only looks each factor up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cellctl.asbuilt.fusion import HeightFusion
from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.plan import planned_surfaces
from cellctl.link.motion import Trajectory, path_length, points_along
from cellctl.physics.beads import unit_section

STEP_MM = 0.5  # along each bead
ACROSS_MM = 0.25  # across it
LANE_WIDTHS = 1.5  # a lane reaches at most this many bead widths from its path
K_STEP = 0.01  # the factors tried, min_scale..max_scale
SMOOTH = 5  # samples (STEP_MM apart) of the running median along a bead: one cell's noise
# in the map must not move the valve


@dataclass
class LayerScales:
    """Area factors along the beads of one layer: bead ids, (x, y) and k of each sample."""

    layer: int
    bead_id: np.ndarray
    xy: np.ndarray  # (N, 2) mm
    k: np.ndarray
    from_layer: int  # the map they were read from


def _sample_path(path_xy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` of arc length along a polyline and the unit tangent at each."""
    return points_along(path_xy, np.arange(0.0, path_length(path_xy) + 1e-9, step))


def best_factor(built: np.ndarray, target: np.ndarray, u: np.ndarray, width: float,
                height: float, ks: np.ndarray, under_weight: float = 1.0) -> np.ndarray:
    """Per row (a sample along the bead), the k of `ks` whose bead brings the lane's top
    nearest the target. `built`, `target`: (N, M) heights across the lane at offsets `u` (M),
    NaN outside the lane; the bead stands on built[:, centre]."""
    centre = int(np.argmin(np.abs(u)))
    base = built[:, centre]
    r = np.sqrt(ks)[:, None, None]  # (K, 1, 1)
    section = height * r * unit_section("parabolic", 2.0 * u[None, None, :] / (width * r))
    top = np.maximum(built[None], base[None, :, None] + section)  # (K, N, M)
    err = np.where(np.isfinite(top - target[None]), top - target[None], 0.0)
    cost = np.where(err < 0.0, under_weight, 1.0) * err**2
    return ks[np.argmin(cost.sum(axis=2), axis=0)]


def _running_median(v: np.ndarray, n: int) -> np.ndarray:
    """The median of each sample's `n` neighbours along the bead (fewer at its ends)."""
    half = n // 2
    padded = np.pad(v, half, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, n), axis=1)


def layer_scales(below: LayerGrid, designed_next: np.ndarray, jobs: Trajectory, layer: int, *,
                 gain: float = 1.0, min_scale: float = 0.5, max_scale: float = 3.0,
                 under_weight: float = 1.0) -> LayerScales | None:
    """The factors for `layer`'s beads of `jobs` (the job the robot runs) from the map of the
    layer below (`below`, its `planned` the design's top of that layer) and the design's top
    after `layer` on the same grid (`designed_next`, NaN where it has nothing). None: the job
    has no bead in `layer`."""
    index = [i for i, b in enumerate(jobs.beads) if b.layer == layer]
    if not index:
        return None
    paths = [jobs.bead_path(i)[:, :2] for i in index]
    dense = [_sample_path(p, ACROSS_MM)[0] for p in paths]
    owner = np.concatenate([np.full(len(d), n) for n, d in enumerate(dense)])
    tree = cKDTree(np.vstack(dense))
    # what each place should be after this layer: the design's top, else its top below,
    # else what stands there now (nothing was designed: spreading there is an error)
    planned_below = below.planned if below.planned is not None else np.full(below.shape, np.nan)
    target_grid = np.where(np.isfinite(designed_next), designed_next,
                           np.where(np.isfinite(planned_below), planned_below, np.nan))
    ks = np.arange(min_scale, max_scale + 0.5 * K_STEP, K_STEP)
    ids, xys, factors = [], [], []
    for n, (i, path) in enumerate(zip(index, paths, strict=True)):
        bead = jobs.beads[i]
        xy, tangent = _sample_path(path, STEP_MM)
        if not len(xy):
            continue
        reach = LANE_WIDTHS * bead.width_mm
        u = np.arange(-reach, reach + 0.5 * ACROSS_MM, ACROSS_MM)
        u -= u[np.argmin(np.abs(u))]  # one offset on the path itself
        normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
        pts = xy[:, None, :] + u[None, :, None] * normal[:, None, :]  # (N, M, 2)
        _, nearest = tree.query(pts.reshape(-1, 2))
        lane = (owner[nearest] == n).reshape(pts.shape[:2])
        built = np.where(lane, below.sample(below.height, pts), np.nan)
        target = np.where(lane, below.sample(target_grid, pts), np.nan)
        centre = int(np.argmin(np.abs(u)))
        seen = np.isfinite(built[:, centre])
        if not seen.any():
            continue
        k = _running_median(best_factor(built[seen], target[seen], u, bead.width_mm,
                                        bead.height_mm, ks, under_weight), SMOOTH)
        k = np.clip((1.0 + gain * (np.sqrt(k) - 1.0)) ** 2, min_scale, max_scale)
        ids.append(np.full(len(k), bead.id))
        xys.append(xy[seen])
        factors.append(k)
    if not factors:
        return None
    return LayerScales(layer, np.concatenate(ids), np.vstack(xys), np.concatenate(factors),
                       layer - 1)


def next_layer_scales(fusion: HeightFusion | None,
                      plans: tuple[Trajectory, Trajectory] | None, layer: int,
                      **params: float) -> LayerScales | str:
    """`layer`'s factors from the fused map of the layer below (`plans`: the design and the
    job the robot runs), or why there are none, in words (for the log)."""
    if plans is None:
        return "no planned job (control.plan_job): where the next layer's beads lay is unknown"
    design, jobs = plans
    if not any(b.layer == layer for b in jobs.beads):
        return f"the job has no bead in layer {layer}"
    below = (fusion.layers() if fusion is not None else {}).get(layer - 1)
    if below is None:
        return f"no map of layer {layer - 1}: no frame of it was fused"
    try:
        planned = planned_surfaces(design, below, [layer - 1, layer])
        grid = LayerGrid(below.x0_mm, below.y0_mm, below.cell_mm, below.height, below.count,
                         planned[layer - 1])
        scales = layer_scales(grid, planned[layer], jobs, layer, **params)
    except Exception as exc:  # noqa: BLE001 - a bug here must not take the map down with it
        return f"the factors could not be computed ({type(exc).__name__}: {exc})"
    return (scales if scales is not None
            else f"the map of layer {layer - 1} saw none of layer {layer}'s paths")
