"""Fill beside the neighbour, corrected on the bead being laid: the space the neighbour left.

A pitch error (the path a millimetre or two off) leaves a gap between two beads (`under`) or
crowds them (`over`, the surplus piles up in the groove). Measured on the bead being laid,
that state arrives a look-behind distance late, and the error belongs to this bead alone: the
next one is laid at its own pitch, so an integral carried from bead to bead made the row
worse (docs/control.md). But the neighbour's surface was measured before this bead began
(the previous bead's slices, capture/surface.py). So at each tick, where the material
commanded now will land, the neighbour's crest is found across the path, and the bead's
section is changed by the space that differs from the plan, a strip of the layer's height:

    extra area = h (p - p*) - (A_n - A*) / 2

p is the distance to the neighbour's crest there and p* the planned pitch; A_n - A* is what
this correction laid the neighbour with beyond its target (half of it lies on this side: a
neighbour widened to close a gap has already filled part of this bead's place). A neighbour
thin or wide for another cause (a clog) is the flow loop's business, not a pitch error, and
is not passed on. The second term also damps the correction
along the row: a bead widened to close a gap makes the next one narrower by half as much, the
one after wider by a quarter. Pitch errors within a dead band are left alone.

The planned pitch is `control.fill_pitch_mm`, or learned: the first bead laid beside a
neighbour sets it, and each later bead within the dead band of it refines it (a median); a
bead off by more is the defect being corrected, not the plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FillParams:
    dead_band: float = 0.15  # pitch errors within this share of the target width: left alone
    min_scale: float = 0.5
    max_scale: float = 1.6  # a gap wider than this closes over the layers above, not in one bead
    pitch_mm: float | None = None  # the planned pitch; None: learned from the beads


def neighbour_crest(u: np.ndarray, before: np.ndarray, width: float, height: float
                    ) -> float | None:
    """Distance (mm, across the path) from the path to the crest of the nearest neighbour
    beside it: the first top climbing away from the path (beads further out, seen in the same
    slices, are not this bead's neighbour however tall). `u` ascending
    across offsets, `before` the surface there over this bead's base (NaN unseen). None: no
    neighbour standing within reach, or it stands on the path (a crossing)."""
    seen = np.isfinite(before)
    standing = seen & (np.where(seen, before, 0.0) > 0.3 * height)
    idx = np.flatnonzero(standing)
    if len(idx) < 3:
        return None
    near = int(idx[np.argmin(np.abs(u[idx]))])
    # climb away from the path, on the surface smoothed over 0.5 mm (noise makes false tops),
    # to the first top: the neighbour's crest, not a taller bead beyond it
    step = 1 if u[near] > 0 else -1
    z = np.convolve(np.where(seen, before, 0.0), np.ones(5) / 5.0, mode="same")
    i = near
    while 0 <= i + step < len(u) and standing[i + step] and z[i + step] >= z[i]:
        i += step
    # a full section's top, seen falling away beyond it: not a rounded end cap, nor the edge
    # of what the neighbour's frames saw
    beyond = u[seen] if step > 0 else -u[seen]
    far = before[seen][(beyond > step * u[i]) & (beyond <= step * u[i] + 0.5 * width)]
    if before[i] < 0.7 * height or not (far < before[i] - 0.1 * height).any():
        return None
    crest = abs(float(u[i]))
    return crest if crest >= 0.5 * width else None


@dataclass
class PitchReference:
    """The planned pitch, as the beads laid so far show it (or as configured)."""

    configured_mm: float | None = None
    _beads: list[float] = field(default_factory=list)  # per-bead median pitches, plan-like

    @property
    def pitch_mm(self) -> float | None:
        if self.configured_mm is not None:
            return self.configured_mm
        return float(np.median(self._beads)) if self._beads else None

    def learn(self, bead_pitch_mm: float, dead_band_mm: float) -> None:
        """A finished bead's median pitch: plan-like, within `dead_band_mm` of the reference
        (refines it), or a defect."""
        ref = self.pitch_mm
        if ref is None or abs(bead_pitch_mm - ref) <= dead_band_mm:
            self._beads.append(bead_pitch_mm)


def fill_scale(pitch_mm: float, planned_mm: float, neighbour_excess_mm2: float,
               width: float, height: float, target_area: float, params: FillParams) -> float:
    """The factor on this bead's section beside a neighbour at `pitch_mm`."""
    off = pitch_mm - planned_mm
    strip = height * off if abs(off) > params.dead_band * width else 0.0
    extra = strip - 0.5 * neighbour_excess_mm2
    return min(max(1.0 + extra / target_area, params.min_scale), params.max_scale)
