"""What a simulated run's process really laid, as rows of the run database's `laid` table.

Why: the measured slices are only worth what they agree with. In a simulated run the truth is
known (the process simulator's `BeadRecord`s), so it is stored beside the slices: anyone can
then compare measured and laid width at the same arc length, and the report draws both.
One row every STEP_MM from each bead's start (s = 0) to its end (the last s the process laid),
the end itself included. Width and height are of what is there (`BeadRecord.footprint_at`:
the pieces the fake camera's scene painted, a start blob's rounded cap reaching over the first
mm of its bead), the area the process's section: a slice is compared with the surface it
sees, not with the section the flow laid at its s alone (CI: a 6.9 mm reading at s = 2.5 mm
over a start blob, against a section of 6.0).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.link.jobs import Bead
from cellctl.physics.process import BeadRecord
from cellctl.store import write_laid

STEP_MM = 0.5


def laid_samples(beads: Iterable[Bead], laid: dict[int, BeadRecord],
              step_mm: float = STEP_MM) -> list[dict[str, Any]]:
    """Rows for every bead of the job the process laid anything on (a bead never reached, a
    run cut short, has none). `beads` gives each bead's layer (the trajectory's beads)."""
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise ValueError(f"step_mm {step_mm!r}: must be a positive number of mm")
    layers = {b.id: b.layer for b in beads}
    unknown = sorted(set(laid) - set(layers))
    if unknown:
        raise ValueError(f"laid beads {unknown} are not in the job (its beads: "
                         f"{sorted(layers)}): no layer to store them on")
    rows: list[dict[str, Any]] = []
    for bead_id in sorted(laid):
        rec = laid[bead_id]
        n = min(len(rec.s), len(rec.width), len(rec.height), len(rec.area))
        if n == 0:
            continue
        end = float(rec.s[n - 1])
        s = np.arange(0.0, end + 1e-9, step_mm)
        if end - s[-1] > 1e-6:
            s = np.append(s, end)
        width, height = rec.footprint_at(s)
        area = np.interp(s, rec.s[:n], rec.area[:n])
        rows += [{"bead_id": bead_id, "layer": layers[bead_id], "s_mm": float(si),
                  "width_mm": float(w), "height_mm": float(h), "area_mm2": float(a)}
                 for si, w, h, a in zip(s, width, height, area, strict=True)]
    return rows


def store_laid(db_path: str | Path, run_id: int, beads: Iterable[Bead],
               laid: dict[int, BeadRecord], step_mm: float = STEP_MM) -> int:
    """Write the run's `laid` rows (replacing any); returns how many."""
    return write_laid(db_path, run_id, laid_samples(beads, laid, step_mm))
