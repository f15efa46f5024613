"""The numbers on the report page: counts, and per layer how far the bead was from target.

Why from the slices and not the run's own summary: the page must agree with the rows an
engineer can export (`cellctl export`), so every number here is recomputed from them: every
measured slice (ok, with a width or height) of a bead with a target counts, bead starts
included.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from cellctl.report.data import RunData


@dataclass(frozen=True)
class LayerSummary:
    layer: int
    beads: int
    slices: int
    ok: int
    gaps: int
    width_rms_mm: float  # NaN when nothing was measured against a target
    width_max_abs_mm: float
    height_rms_mm: float
    height_max_abs_mm: float


def rms(values: np.ndarray) -> float:
    """Root mean square over the finite values; NaN if there are none."""
    v = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(v * v))) if v.size else float("nan")


def max_abs(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(np.max(np.abs(v))) if v.size else float("nan")


def layer_summaries(data: RunData) -> list[LayerSummary]:
    out = []
    for layer in data.layers:
        s = data.slices.where(data.slices["layer"] == layer)
        ok = s.ok
        we, he = s.width_error[ok], s.height_error[ok]
        out.append(LayerSummary(
            layer=layer, beads=len(data.bead_ids(layer)), slices=len(s), ok=int(ok.sum()),
            gaps=sum(1 for g in data.gaps if g["layer"] == layer),
            width_rms_mm=rms(we), width_max_abs_mm=max_abs(we),
            height_rms_mm=rms(he), height_max_abs_mm=max_abs(he)))
    return out


@dataclass(frozen=True)
class LaidSummary:
    """A simulated layer's measured slices against what its process laid at the same arc
    length: the measurement's own error, with the bead's flow taken out."""

    layer: int
    slices: int  # measured slices compared (a bead width in from each end)
    width_mean_mm: float  # measured minus laid; NaN when nothing was compared
    width_rms_mm: float
    height_mean_mm: float
    height_rms_mm: float


def mean(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(np.mean(v)) if v.size else float("nan")


def laid_errors(data: RunData, bead_id: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """One laid bead's measured slices, a bead width (its target, when it has one) in from
    each end of what was laid: their indices, and measured minus laid width and height there
    (None: the process laid nothing of it). The ends are left out as in the issue's figures:
    the start builds up and the end is the blob where the tool stops, where a 2.5 mm slice
    and a 0.5 mm row differ."""
    laid = data.laid.get(bead_id)
    if laid is None or not len(laid["s_mm"]):
        return None
    s = data.slices.where((data.slices["bead_id"] == bead_id) & data.slices.ok)
    margin = np.nan_to_num(s["target_width_mm"], nan=0.0)
    keep = (s["s_mm"] >= margin) & (s["s_mm"] <= laid["s_mm"][-1] - margin)
    at = s["s_mm"][keep]
    return (s["idx"][keep], s["width_mm"][keep] - np.interp(at, laid["s_mm"], laid["width_mm"]),
            s["height_mm"][keep] - np.interp(at, laid["s_mm"], laid["height_mm"]))


def laid_summaries(data: RunData) -> list[LaidSummary]:
    """Per layer with laid rows: `laid_errors` over every laid bead of the layer."""
    out = []
    for layer in data.layers:
        dw, dh = [], []
        for bead_id in data.bead_ids(layer):
            errors = laid_errors(data, bead_id)
            if errors is None:
                continue
            dw.append(errors[1])
            dh.append(errors[2])
        if not dw:
            continue
        w, h = np.concatenate(dw), np.concatenate(dh)
        out.append(LaidSummary(layer=layer, slices=int(np.isfinite(w).sum()),
                               width_mean_mm=mean(w), width_rms_mm=rms(w),
                               height_mean_mm=mean(h), height_rms_mm=rms(h)))
    return out


def fault_counts(data: RunData) -> dict[str, tuple[int, int]]:
    """Per code: the faults logged and the identical repeats folded into them (a repeat
    within the fault log's window is counted on the next row, not stored as its own).
    Codes in order of first appearance."""
    counts: dict[str, tuple[int, int]] = {}
    for f in data.faults:
        logged, folded = counts.get(f["code"], (0, 0))
        counts[f["code"]] = (logged + 1, folded + int(f["repeats"] or 0))
    return counts


def fill_counts(data: RunData, bead_id: int) -> dict[str, int]:
    """A bead's slices by fill state; a failed slice counts as 'failed'."""
    s = data.slices.where(data.slices["bead_id"] == bead_id)
    counts = Counter("failed" if not ok else (fill or "unknown")
                     for ok, fill in zip(s.ok, s["fill"], strict=True))
    return dict(counts)
