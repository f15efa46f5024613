"""What the profiler returns for one slice."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

Fill = Literal["under", "normal", "over", "single"]


@dataclass(slots=True)
class SliceProfile:
    """Geometry of one bead slice, in the bead frame (x across, y along travel, z up), in mm.

    When `ok` is false the geometry fields are None and `reason` says why: the profiler never
    reports a made-up width. (Not frozen: a frozen dataclass's __init__ costs microseconds
    that a 0.3 ms budget notices; treat it as a value all the same.)
    """

    ok: bool
    reason: str | None = None
    width_mm: float | None = None
    height_mm: float | None = None
    mean_height_mm: float | None = None
    centre_mm: float | None = None
    left_edge_mm: float | None = None
    right_edge_mm: float | None = None
    area_mm2: float | None = None
    fill: Fill | None = None
    fill_ratio: float | None = None
    neighbour_side: Literal["left", "right"] | None = None
    neighbour_centre_mm: float | None = None
    y_mm: float | None = None
    method: str = "fit"
    shape: str | None = None
    yaw_deg: float | None = None
    residual_mm: float | None = None
    n_points: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    # the binned cross-section (x across, z of the surface, both mm in the slice frame), for
    # whoever compares it with the surface before the bead (capture/surface.py); not output
    section: tuple[Any, Any] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: floats rounded to micrometres, never NaN (None becomes null); `extra`
        merged in as it is (copied). Field by field, not dataclasses.asdict: asdict deep-copies
        everything and cost 45 us of every slice's path to the valve."""
        out: dict[str, Any] = {}
        for key in _OUTPUT_FIELDS:
            value = getattr(self, key)
            if isinstance(value, float):
                value = round(value, 4) if math.isfinite(value) else None
            out[key] = value
        for key, value in self.extra.items():
            out[key] = copy.deepcopy(value) if isinstance(value, dict | list) else value
        return out


_OUTPUT_FIELDS = tuple(f.name for f in fields(SliceProfile) if f.name not in ("extra", "section"))


def failed(reason: str, *, method: str, n_points: int = 0, y_mm: float | None = None) -> SliceProfile:
    return SliceProfile(ok=False, reason=reason, method=method, n_points=n_points, y_mm=y_mm)
