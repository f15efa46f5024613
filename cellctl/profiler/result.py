"""What the profiler returns for one slice."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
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
        """JSON-ready: floats rounded to micrometres, never NaN (None becomes null)."""
        section, self.section = self.section, None  # arrays: not JSON, and asdict copies them
        try:
            out = asdict(self)
        finally:
            self.section = section
        out.pop("section")
        extra = out.pop("extra")
        for key, value in list(out.items()):
            if isinstance(value, float):
                out[key] = round(value, 4) if math.isfinite(value) else None
        out.update(extra)
        return out


def failed(reason: str, *, method: str, n_points: int = 0, y_mm: float | None = None) -> SliceProfile:
    return SliceProfile(ok=False, reason=reason, method=method, n_points=n_points, y_mm=y_mm)
