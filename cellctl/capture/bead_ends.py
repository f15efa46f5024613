"""A slice near a bead's start or end: the section that is there, or no section at all.

A slice averages the bead over its rectangle (`profiler.slice_mm` along the path). Within a
bead width of either end the laid section changes fast along it: the start's blob where the
flow met a tool still at rest, the narrow stretch while the flow came up, the end's blob as
the tool stopped with the hose still running. The slice at an end mark also reaches past
the path into the rounded cap (or before the start). Measured as it was, such a slice read
a width nobody laid: +1.9 mm on average over the last slices of a bead, +16 mm at worst
(issue 14), and 1-4 mm off at the marks a bead width in.

So near an end:
1. a slice whose rectangle reaches before the bead's start or past its end is `ok: false`,
   its reason naming the cap (`past_end`). Its part on the path could be measured, but what
   is there is the blob's rounded cap, painted over the narrow stretch beside it; no width
   that a cross-section would give is a width that was laid there;
2. a slice within a bead width of an end is measured whole and in its two halves along;
   when the halves disagree by more than `UNIFORM_MM` in width (or one of them fails), the
   section is not uniform along the slice and the slice comes back `ok: false` with a reason
   naming the end (`uniform_reason`). A uniform one is the section that is there.
3. a slice within a bead width of an end whose section reaches past the midline to the bead
   beside it (`beside_reason`) is `ok: false`: where a serpentine turns, this bead's end
   and the blob at the other's end (or its own blob and the other's end) have run together,
   and the width is of both (flow-drift: 8.4 mm read at s = 2.5 mm where this bead laid
   6.95, the bead beside ending in an 8.65 mm blob 7 mm away; its halves agreed, both
   merged).
Away from the ends nothing changes (and nothing extra is computed: the halves cost two more
profiles, paid only within a bead width of an end).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cellctl.profiler.frame import SliceGeometry
from cellctl.profiler.result import SliceProfile

UNIFORM_MM = 0.3  # the halves of a slice may differ this much in width and still be one section


def near_end(s_mm: float, to_end_mm: float | None, width_mm: float) -> str | None:
    """Which end a mark lies within a bead width of ("start", "end"), or None."""
    if width_mm <= 0:
        return None
    if s_mm < width_mm:
        return "start"
    if to_end_mm is not None and to_end_mm < width_mm:
        return "end"
    return None


def past_end(geometry: SliceGeometry, s_mm: float, length_mm: float | None,
             end: str) -> str | None:
    """Why a slice's rectangle is not on the bead alone: it reaches before the start or past
    the end (None: it lies on the path)."""
    half = geometry.half_along_m * 1000.0
    if end == "start" and s_mm - half < -1e-6:
        return (f"bead start: the slice reaches {half - s_mm:.2f} mm before the bead's start "
                f"(the start cap, not a section)")
    if end == "end" and length_mm is not None and s_mm + half > length_mm + 1e-6:
        return (f"bead end: the slice reaches {s_mm + half - length_mm:.2f} mm past the "
                f"bead's end (the end cap, not a section)")
    return None


def along_part(geometry: SliceGeometry, a_mm: float, b_mm: float) -> SliceGeometry:
    """The rectangle from a_mm to b_mm along (from the slice's centre), as wide as before."""
    shift = 0.5 * (a_mm + b_mm) / 1000.0
    origin = np.asarray(geometry.origin, float) + shift * np.asarray(geometry.along, float)
    return replace(geometry, origin=origin, half_along_m=0.5 * (b_mm - a_mm) / 1000.0)


def halves(geometry: SliceGeometry) -> tuple[SliceGeometry, SliceGeometry]:
    half = geometry.half_along_m * 1000.0
    return along_part(geometry, -half, 0.0), along_part(geometry, 0.0, half)


def uniform_reason(end: str, first: SliceProfile, second: SliceProfile) -> str | None:
    """None when the two halves measure one section; else why the slice is not one."""
    if not (first.ok and second.ok) or first.width_mm is None or second.width_mm is None:
        failed = first if not first.ok else second
        return (f"bead {end}: half of the slice measures no section ({failed.reason}); "
                f"the {end} cap, not the bead")
    dw = abs(float(first.width_mm) - float(second.width_mm))
    if dw > UNIFORM_MM:
        return (f"bead {end}: the section changes along the slice ({first.width_mm:.2f} -> "
                f"{second.width_mm:.2f} mm wide over its halves, allowed {UNIFORM_MM:g} mm); "
                f"the {end}'s blob or cap, not one section")
    return None


def beside_reason(end: str, profile: SliceProfile, neighbour_mm: float | None) -> str | None:
    """None unless the section's edge on the neighbour's side (`neighbour_mm`: the bead
    beside, across the slice) lies past the midline between the two paths: then it is not
    this bead's section alone."""
    if neighbour_mm is None or not profile.ok or profile.left_edge_mm is None \
            or profile.right_edge_mm is None:
        return None
    edge = float(profile.right_edge_mm) if neighbour_mm > 0 else -float(profile.left_edge_mm)
    midline = 0.5 * abs(neighbour_mm)
    if edge <= midline:
        return None
    return (f"bead {end}: the section reaches {edge - midline:.2f} mm past the midline to the "
            f"bead beside it ({abs(neighbour_mm):.1f} mm away): the two have run together "
            f"here (a blob at an end), not this bead's section alone")
