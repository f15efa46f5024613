"""Each layer's planned surface, from the job: its beads' paths, planned width and height,
laid on the layer below (`Bead.base_z_mm`), and the true surface of a simulated run on the
same grid. Both are painted on a fine raster (0.1 mm, parabolic sections: the process
simulator's shape) and averaged over each grid cell, as the fused map is."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cellctl.asbuilt.grid import LayerGrid
from cellctl.link.motion import Trajectory
from cellctl.physics.heightmap import HeightMap, deposit_bead

FINE_MM = 0.1


def _fine(grid: LayerGrid) -> tuple[HeightMap, int]:
    k = max(int(round(grid.cell_mm / FINE_MM)), 1)
    ny, nx = grid.shape
    half = 0.5 * grid.cell_mm - 0.5 * grid.cell_mm / k
    xs = (grid.x0_mm - half, grid.x0_mm - half + (nx * k - 1) * grid.cell_mm / k)
    ys = (grid.y0_mm - half, grid.y0_mm - half + (ny * k - 1) * grid.cell_mm / k)
    return HeightMap.empty(xs, ys, grid.cell_mm / k), k


def _cell_mean(fine: np.ndarray, k: int, shape: tuple[int, int]) -> np.ndarray:
    ny, nx = shape
    return fine[: ny * k, : nx * k].reshape(ny, k, nx, k).mean(axis=(1, 3))


def planned_surfaces(traj: Trajectory, grid: LayerGrid, layers: list[int]
                     ) -> dict[int, np.ndarray]:
    """Per layer in `layers`, the part's planned top after that layer, on `grid`'s cells; NaN
    where no planned bead of that layer or below lies (the bare plate)."""
    hm, k = _fine(grid)
    covered = np.zeros(hm.heights_mm.shape, bool)
    out = {}
    order = sorted(range(len(traj.beads)), key=lambda i: traj.beads[i].layer)
    done = 0
    for layer in sorted(layers):
        while done < len(order) and traj.beads[order[done]].layer <= layer:
            bead = traj.beads[order[done]]
            path = traj.bead_path(order[done])[:, :2]
            before = hm.heights_mm.copy()
            deposit_bead(hm, path, 0.0, np.inf, bead.base_z_mm, bead.width_mm, bead.height_mm,
                         "parabolic")
            covered |= hm.heights_mm > before
            done += 1
        top = _cell_mean(hm.heights_mm, k, grid.shape)
        share = _cell_mean(covered.astype(float), k, grid.shape)
        out[layer] = np.where(share >= 0.5, top, np.nan)  # a cell mostly in a bead's footprint
    return out


def surface_on(grid: LayerGrid, heights: Callable[[np.ndarray, np.ndarray], np.ndarray],
               above_mm: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A surface z(x, y) (mm) averaged over each of `grid`'s cells (the truth's format), how
    many of each cell's fine samples lie above `above_mm` (k * k: a cell covered whole), and
    how far the surface rises within each cell (max - min of its samples, mm: a wall)."""
    hm, k = _fine(grid)
    ny, nx = hm.heights_mm.shape
    xs = hm.origin_mm[0] + hm.resolution_mm * np.arange(nx)
    ys = hm.origin_mm[1] + hm.resolution_mm * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    z = heights(gx.ravel(), gy.ravel()).reshape(gx.shape)
    above = _cell_mean((z > above_mm).astype(float), k, grid.shape) * k * k
    cells = z[: grid.shape[0] * k, : grid.shape[1] * k].reshape(grid.shape[0], k, grid.shape[1], k)
    span = cells.max(axis=(1, 3)) - cells.min(axis=(1, 3))
    return _cell_mean(z, k, grid.shape), np.rint(above).astype(np.int64), span
