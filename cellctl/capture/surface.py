"""The bead's own cross-section: the surface after it, minus the surface that was there before.

Beside a neighbour the profiler's area is not the bead's own: its segment ends in the groove,
so the neighbour's flank inside it counts and the new material that flowed over the flank
does not (docs/control.md, fill). But the previous bead's slices measured that very surface
before this bead was laid: their cross-sections span +-`profiler.span_mm` across, over where
this bead now lies. So each finished bead's sections are kept in world coordinates, and a
slice of the next bead subtracts them, bin by bin, over a window around its centre; where they
saw nothing, the surface before is interpolated between what they did see. The difference integrates the
material this bead added, which is what the flow put there.

Only the previous bead of the layer is kept: the one before it was measured before the
previous bead existed, and would be a stale "before" where the two overlap. Its end caps (a
bead width at each end) are left out: there it is no full section (rounded, and laid narrow
while the flow came up), and a slice there reads the cap, not a section. Beside them a bead
falls back to the profiler's own area, and the fill correction sees no neighbour: a cap
read as the neighbour's crest moved the valve for nobody's pitch error (CI, nominal, the
ahead point past a bead's end over the next bead's start).
"""

from __future__ import annotations

import numpy as np

from cellctl.capture.nearest import NearestPoints
from cellctl.profiler.frame import SliceGeometry

MATCH_MM = 1.5  # a remembered point this close counts (slices are 2.5 mm apart along travel)
# beyond the profiler's edges: far enough for what flows over a neighbour's flank, near enough
# that the neighbour, seen now from another place than when it was measured, adds little
REACH_MM = 1.5


def section_world(geometry: SliceGeometry, x_mm: np.ndarray, z_mm: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A slice-frame cross-section (x across, z up, mm) as world xy (mm) and world z (mm)."""
    origin = 1000.0 * np.asarray(geometry.origin, float)
    across = np.asarray(geometry.across, float)[:2]
    xy = origin[:2] + np.outer(x_mm, across)
    return xy, origin[2] + np.asarray(z_mm, float)


class SurfaceMemory:
    """Feed `add` per measured slice and `close(bead)` when the next bead starts; ask
    `own_area` for a slice of the bead being laid."""

    def __init__(self) -> None:
        self._pending: dict[int, list[tuple[float | None, np.ndarray, np.ndarray]]] = {}
        self._before: dict[int, NearestPoints] = {}  # per layer: the previous bead's surface
        self._layer_of: dict[int, int] = {}

    def add(self, bead_id: int, layer: int, geometry: SliceGeometry,
            section: tuple[np.ndarray, np.ndarray], s_mm: float | None = None) -> None:
        """A measured slice of `bead_id`, `s_mm` along it (None: not known, never a cap)."""
        xy, z = section_world(geometry, section[0], section[1])
        self._pending.setdefault(bead_id, []).append((s_mm, xy, z))
        self._layer_of[bead_id] = layer

    def close(self, bead_id: int, *, length_mm: float | None = None, cap_mm: float = 0.0) -> None:
        """The bead is finished: its surface is what the next bead of its layer lies beside,
        less its slices within `cap_mm` of either end (its start, and `length_mm`)."""
        rows = self._pending.pop(bead_id, None)
        layer = self._layer_of.pop(bead_id, None)
        if not rows or layer is None:
            return
        points = NearestPoints()
        for s, xy, z in rows:
            if s is not None and (s < cap_mm or (length_mm is not None and s > length_mm - cap_mm)):
                continue
            points.extend(xy, z)
        self._before[layer] = points

    def own_area(self, layer: int, geometry: SliceGeometry, section: tuple[np.ndarray, np.ndarray],
                 edges_mm: tuple[float, float], reach_mm: float = REACH_MM) -> float | None:
        """mm^2 this slice's bead added between its edges and `reach_mm` beyond them (where it
        flowed over the neighbour's flank, past the groove its segment ends in), or None when
        no earlier bead of the layer was measured here (the profiler's own area stands)."""
        if layer not in self._before:
            return None
        x, z = (np.asarray(a, float) for a in section)
        inside = (x >= edges_mm[0] - reach_mm) & (x <= edges_mm[1] + reach_mm)
        if inside.sum() < 4:
            return None
        x, z = x[inside], z[inside]
        xy, _ = section_world(geometry, x, z)
        zb = self.before_at(layer, xy)
        hit = np.isfinite(zb)
        # the earlier frames must have seen both sides of where this bead lies; held across
        # it from one side only, the surface before would be a guess
        if hit.sum() < 2 or x[hit].min() > edges_mm[0] or x[hit].max() < edges_mm[1]:
            return None
        # where the previous bead's frames did not see (its stereo shadow, which falls where
        # the next bead goes when the row is laid towards it), the surface before is
        # interpolated between what they saw, and held beyond it; the substrate line the
        # profiler fits now is no substitute: the neighbour tilts it
        z_before = np.interp(x, x[hit], zb[hit] - 1000.0 * float(geometry.origin[2]))
        return float(np.trapezoid(z - z_before, x))

    def before_at(self, layer: int, xy_mm: np.ndarray) -> np.ndarray:
        """The surface the previous bead of `layer` left, world z (mm) at each (x, y) point;
        NaN where its slices saw nothing within `MATCH_MM` (or no bead was measured yet)."""
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        before = self._before.get(layer)
        if before is None:
            return np.full(len(xy), np.nan)
        d, z = before.nearest_many(xy)
        return np.where(d <= MATCH_MM, z, np.nan)

