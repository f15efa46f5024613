"""Does the camera see the plate where the robot's path puts it?

The layer-to-layer correction (cellctl.control.geometry) compares each layer's measured top
with the nozzle path: an absolute z, not a height. A camera whose depth is off by a little at
its stand-off (a stereo matcher's sub-pixel bias, a hand-eye error in z, a plane correction
made for another mount) reads every layer that much low or high, and the next layer is laid
with ((h + d) / h)^2 the section. The simulated D405 reads the bare plate 0.029 mm low;
without `cellctl calibrate plane`, its layer-0 tops stood 0.040 mm below the path, and layer 1
was asked for a 4 % larger section where nothing was wrong. A camera 0.1 mm off its mount
laid layer 1 at 5.77 mm for 6 (tests/scenarios/plate-offset.yaml).

Layer 0's slices measure the plate anyway: the substrate line beside each bead, under its
crest (`top_z_mm - height_mm`), against the plate the path implies (the nozzle's z less the
bead's target height: the correction's own reference, "the nozzle path is the layer's top").
Once `SLICES` of them are in, their median is the camera's plate offset. `observe` returns it
once a job; the capture service raises CAMERA_PLATE_OFFSET when it is beyond the tolerance and
clearly more than the slices' scatter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

SLICES = 40  # layer-0 slices the check stands on (two beads of the simulated job)
MAD_SIGMA = 1.4826  # a normal scatter's standard deviation per median absolute deviation
MEDIAN_SE = 1.2533  # a median's standard error per (sigma / sqrt(n)), normal scatter


@dataclass(frozen=True)
class PlateOffset:
    offset_mm: float  # median measured plate z minus the plate the path implies
    scatter_mm: float  # the slices' scatter about it (1.4826 x MAD)
    slices: int
    target_height_mm: float  # the median target height of those beads

    @property
    def standard_error_mm(self) -> float:
        return MEDIAN_SE * self.scatter_mm / np.sqrt(self.slices)

    def beyond(self, tolerance_mm: float) -> bool:
        """Off by more than the tolerance, and by more than three standard errors: a real
        offset, not the slices' noise."""
        off = abs(self.offset_mm)
        return off > tolerance_mm and off > 3.0 * self.standard_error_mm

    def next_layer_section(self) -> float:
        """The factor the layer-to-layer correction (learning gain 1) puts on the next
        layer's section for this offset alone: each top reads `offset` off, `d = -offset`."""
        h = self.target_height_mm
        return max(h - self.offset_mm, 0.0) ** 2 / h**2


class PlateLevel:
    """Feed every slice record; `observe` returns the offset once, when SLICES layer-0
    slices are in. `reset` at a job's start checks again."""

    def __init__(self, slices: int = SLICES) -> None:
        self.slices = slices
        self._readings: list[float] = []
        self._heights: list[float] = []
        self._done = False

    def reset(self) -> None:
        self._readings.clear()
        self._heights.clear()
        self._done = False

    def observe(self, record: dict[str, Any]) -> PlateOffset | None:
        if self._done or record.get("layer") != 0 or not record.get("ok"):
            return None
        top, height = record.get("top_z_mm"), record.get("height_mm")
        z, target = record.get("z_mm"), record.get("target_height_mm")
        if any(v is None or not np.isfinite(v) for v in (top, height, z, target)) \
                or target <= 0:
            return None
        self._readings.append((top - height) - (z - target))
        self._heights.append(target)
        if len(self._readings) < self.slices:
            return None
        self._done = True
        r = np.asarray(self._readings)
        med = float(np.median(r))
        return PlateOffset(round(med, 4), round(MAD_SIGMA * float(np.median(np.abs(r - med))), 4),
                           r.size, float(np.median(self._heights)))
