"""Learns a bead's cross-section family from its slices.

The contact edge sits where the bead's height has sunk into the noise, so where it is
depends on how the flank approaches the substrate (finite angle or vertical tangent) and on
the body's fullness. One 2.5 mm slice carries too little data to learn that and the size at
once (a free fit doubles the width error, docs/profiler.md); the family, however, is a
property of the material and the process, the same along a bead. So the family is pooled
over many slices, and each slice fits only its edges and amplitude against it.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from cellctl.profiler.result import SliceProfile
from cellctl.profiler.shapes import BeadShape, describe

_CAP = 5.0


class ShapeLearner:
    """Pooled model selection over the last `window` slices of a bead.

    Each freely-fitted slice reports, for every family it tried (q = 1, 1/2, 0), its
    penalised cost and fitted body. The family with the lowest median excess cost over the
    slices' own best wins (ties: the lowest capped sum): pooled evidence, robust to a few bad
    slices. Its body (kappa, skew) is the median of that family's fits."""

    def __init__(self, *, window: int = 40, min_slices: int = 3):
        self._obs: deque[dict[str, list[float]]] = deque(maxlen=window)
        self.min_slices = min_slices

    def observe(self, profile: SliceProfile) -> None:
        families = profile.extra.get("families") if profile.ok else None
        if families:
            self._obs.append(families)

    def __len__(self) -> int:
        return len(self._obs)

    def shape(self) -> BeadShape | None:
        if len(self._obs) < self.min_slices:
            return None
        keys = set.intersection(*(set(o) for o in self._obs))
        if not keys:
            return None
        # Each slice's penalised cost relative to its own best family. The family whose
        # median excess is lowest wins, ties broken by the capped sum: a slice whose fit of
        # one family went astray (a wild point, a local minimum) cannot overturn what the
        # other slices agree on.
        excess: dict[str, list[float]] = {k: [] for k in keys}
        for o in self._obs:
            floor = min(o[k][0] for k in keys)
            for k in keys:
                excess[k].append(o[k][0] - floor)
        totals = {k: (float(np.median(v)), float(np.minimum(v, _CAP).sum()))
                  for k, v in excess.items()}
        best = min(totals, key=totals.__getitem__)
        q = float(best)
        body = np.array([o[best][1:] for o in self._obs])
        kappa = 0.0 if q == 0.0 else float(np.median(body[:, 0]))
        skew = float(np.median(body[:, 1]))
        return BeadShape(describe(q, kappa), q, kappa, skew)
