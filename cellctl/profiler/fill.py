"""Fill state against the neighbouring bead, from the groove between the two crests."""

from __future__ import annotations

from cellctl.profiler.params import FillParams
from cellctl.profiler.result import Fill
from cellctl.profiler.segment import Neighbour


def classify_fill(
    neighbour: Neighbour | None, crest_h: float, params: FillParams
) -> tuple[Fill, float | None]:
    """(state, ratio): ratio is the groove bottom over the lower of the two crest heights.

    under <= params.under_max (a gap or a deep groove) < normal < params.over_min <= over (no
    groove left); `single` when no neighbour is in view.
    """
    if neighbour is None:
        return "single", None
    lower = min(crest_h, neighbour.crest_h)
    if lower <= 0:
        return "single", None
    ratio = min(max(neighbour.valley_h, 0.0) / lower, 1.5)
    if ratio <= params.under_max:
        return "under", ratio
    if ratio >= params.over_min:
        return "over", ratio
    return "normal", ratio


def fill_fields(neighbour: Neighbour | None, crest_h: float, params: FillParams) -> dict:
    """The SliceProfile fields about the neighbour, the same for every method."""
    fill, ratio = classify_fill(neighbour, crest_h, params)
    return {
        "fill": fill,
        "fill_ratio": ratio,
        "neighbour_side": None if neighbour is None else (
            "left" if neighbour.side < 0 else "right"),
        "neighbour_centre_mm": None if neighbour is None else neighbour.crest_x,
    }
