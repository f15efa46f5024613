"""The thesis's synthetic test lines (Sandnes 2018, section 3.3 and Appendix A), regenerated.

A rectangular line 3 mm high seen from above, sampled on a grid aligned with x = 0 at 0.5 or
0.25 mm, ten 2.5 mm slices per case:
- straight: 7 mm wide, centred (its edges fall exactly on sample columns);
- offset: 7 mm wide, centre moved 0.125 mm per slice;
- width: 6 mm + 0.25 mm per slice (at 0.25 mm spacing: 7 mm + 0.5 mm per slice, as in A.12).
"With noise" adds N(0, 0.1 mm) to the centre seen by each point and to each point's height,
as the thesis describes ("applied as an offset to the centre point and to the height value
of each point"). A sample exactly on a wall reads half its height (the ray grazes the wall;
the thesis's own edge-aligned case needs one convention, and this is the symmetric one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HEIGHT_MM = 3.0
SLICE_MM = 2.5
SPAN_MM = 15.0


@dataclass(frozen=True)
class ThesisSlice:
    points: np.ndarray  # (N, 3) mm, bead frame
    y_mm: float
    true_width_mm: float
    true_centre_mm: float
    true_height_mm: float


def case_parameters(case: str, spacing_mm: float, k: int) -> tuple[float, float]:
    """(width, centre) of slice k of a case."""
    if case == "straight":
        return 7.0, 0.0
    if case == "offset":
        return 7.0, 0.125 * k
    if case == "width":
        return (6.0 + 0.25 * k, 0.0) if spacing_mm >= 0.5 else (7.0 + 0.5 * k, 0.0)
    raise ValueError(f"unknown thesis case {case!r}; allowed: straight, offset, width")


def thesis_slices(
    case: str, spacing_mm: float, noisy: bool, rng: np.random.Generator, *, noise_mm: float = 0.1,
    slices: int = 10,
) -> list[ThesisSlice]:
    cols = np.arange(-round(SPAN_MM / spacing_mm), round(SPAN_MM / spacing_mm) + 1) * spacing_mm
    rows_per = round(SLICE_MM / spacing_mm)
    out = []
    for k in range(slices):
        width, centre = case_parameters(case, spacing_mm, k)
        ys = (k * rows_per + np.arange(rows_per)) * spacing_mm
        gx, gy = np.meshgrid(cols, ys)
        gx, gy = gx.ravel(), gy.ravel()
        seen_centre = centre + (rng.normal(0.0, noise_mm, gx.size) if noisy else 0.0)
        dist = np.abs(gx - seen_centre) - width / 2.0
        z = np.where(dist < -1e-9, HEIGHT_MM, np.where(dist <= 1e-9, HEIGHT_MM / 2.0, 0.0))
        if noisy:
            z = z + rng.normal(0.0, noise_mm, z.size)
        pts = np.column_stack([gx, gy, z])
        out.append(ThesisSlice(points=pts, y_mm=float(ys.mean()), true_width_mm=width,
                               true_centre_mm=centre, true_height_mm=HEIGHT_MM))
    return out
