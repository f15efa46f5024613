"""A simulated run's true surface per layer (`truth/layer-N.npz`, the maps' grid format).

What the fake camera's scene painted (each BeadRecord's pieces, the same the `laid` table
comes from) is painted again, up to each layer's last bead, and averaged over the cells of
that layer's map (or, without one, a grid over the part)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.plan import FINE_MM, surface_on
from cellctl.link.motion import Trajectory
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.process import BeadRecord
from cellctl.physics.scene import surface_along

MARGIN_MM = 10.0
MATERIAL_MM = 0.05  # a true surface this far above the plate is material laid
# a cell whose true surface rises more than this within it holds a wall: a bead's end cap
# standing on the layer below, the step beside a layer-1 bead. A bead's own flank rises at
# most 4 h / w across a cell's width (0.67 mm for 6 x 2 mm in 0.5 mm cells); a 2.5D map's one
# height per cell cannot describe a wall, and its pixels' mean leans to the top the camera
# sees (up to 2 mm above the cell's area mean), so such cells are scored apart
WALL_MM = 1.0


def truth_layers(traj: Trajectory, laid: dict[int, BeadRecord],
                 grids: dict[int, LayerGrid] | None = None, cell_mm: float = 0.5
                 ) -> dict[int, LayerGrid]:
    """Per layer with anything laid, the true top after it, on `grids[layer]`'s cells (else
    a grid over the part). The pieces the scene painted (`BeadRecord.painted`: their width
    and height as painted, spread beside a neighbour, a start blob included) are painted
    again in the order laid, each on the surface below its bead as that bead began."""
    lo = traj.position[:, :2].min(axis=0) - MARGIN_MM
    hi = traj.position[:, :2].max(axis=0) + MARGIN_MM
    hm = HeightMap.empty((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), 0.1)
    last_of_layer = {b.layer: i for i, b in enumerate(traj.beads)}
    out = {}
    for i, bead in enumerate(traj.beads):
        rec = laid.get(bead.id)
        if rec is not None and rec.painted is not None and len(rec.painted):
            path = traj.bead_path(i)[:, :2]
            base_s, _, _, base_z = surface_along(hm, path, bead.base_z_mm)  # as the scene does
            for s0, s1, w, h in rec.painted:
                base = float(np.interp(0.5 * (s0 + s1), base_s, base_z))
                deposit_bead(hm, path, s0, s1, base, w, h, "parabolic")
        if last_of_layer[bead.layer] != i or not any(
                laid.get(b.id) is not None for b in traj.beads if b.layer == bead.layer):
            continue
        grid = (grids or {}).get(bead.layer)
        if grid is None:
            n = np.ceil((hi - lo) / cell_mm).astype(int) + 1
            grid = LayerGrid.empty(float(lo[0]), float(lo[1]), cell_mm, (int(n[1]), int(n[0])))
        height, material, span = surface_on(grid, hm.z_at, MATERIAL_MM)
        out[bead.layer] = LayerGrid(grid.x0_mm, grid.y0_mm, grid.cell_mm, height, material,
                                    span=span)
    return out


def write_truth(out_dir: str | Path, layers: dict[int, LayerGrid]) -> list[Path]:
    out = Path(out_dir)
    return [grid.save(out / f"layer-{layer}.npz") for layer, grid in sorted(layers.items())]




def map_vs_truth(maps: dict[int, LayerGrid], truth: dict[int, LayerGrid]
                 ) -> dict[int, dict[str, float]]:
    """Per layer mapped, against the truth: the RMS, mean and max over the cells beads cover
    whole (every fine sample of the cell on material, and no wall in it: WALL_MM), and beside
    it the RMS over the cells they cover in part or that hold a wall (a bead's foot, an end cap
    on the layer below, a step: no one height describes such a cell); the share of the
    covered cells the map saw, and of the planned bead cells (when planned)."""
    out = {}
    for layer, m in sorted(maps.items()):
        t = truth.get(layer)
        if t is None or t.shape != m.shape or not (t.count > 0).any():
            continue
        whole = t.count >= round(t.cell_mm / FINE_MM) ** 2
        if t.span is not None:
            whole &= t.span <= WALL_MM
        part = (t.count > 0) & ~whole
        seen = (m.count > 0) & np.isfinite(m.height)
        e = m.height - t.height
        full = whole & seen
        if not full.any():
            continue
        edge = part & seen
        row = {"rms_mm": float(np.sqrt(np.mean(e[full] ** 2))), "mean_mm": float(e[full].mean()),
               "max_abs_mm": float(np.abs(e[full]).max()),
               "edge_rms_mm": float(np.sqrt(np.mean(e[edge] ** 2))) if edge.any() else float("nan"),
               "edge_share": float(part.sum() / (part.sum() + whole.sum())),
               "covered": float(full.sum() / whole.sum())}
        if m.planned is not None and np.isfinite(m.planned).any():
            planned = np.isfinite(m.planned)
            row["planned_covered"] = float((planned & seen).sum() / planned.sum())
        out[layer] = row
    return out
