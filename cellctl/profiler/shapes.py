"""Cross-section shape family used by the `fit` method.

Inside the contact edges, with t in [-1, 1] across the bead:

    h(t) = a * (1 - t^2)^q * (1 + kappa * t^2 + skew * t)

- q sets how the surface meets the substrate: q = 1 at a finite contact angle (parabolic,
  cosine, circular-cap beads), q = 1/2 with a vertical tangent (elliptical), q = 0 a wall
  (the thesis's rectangular test line);
- kappa shapes the body: 0 is the parabola, -0.223 the cosine (max error 0.09 % of the
  height), +0.09..0.25 circular caps up to half-round;
- skew tilts the body (asymmetric beads: leaning on a neighbour, a tilted nozzle).

(q, kappa, skew) is the bead's *shape*, learnt along the bead (learner.py); per slice only the
edges and the amplitude a are fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class BeadShape:
    name: str
    q: float
    kappa: float
    skew: float = 0.0

    def integral_weights(self) -> tuple[float, float]:
        """(I0, I2): integrals over t of (1-t^2)^q and t^2 (1-t^2)^q, for the area."""
        if self.q == 1.0:
            return 4.0 / 3.0, 4.0 / 15.0
        if self.q == 0.5:
            return math.pi / 2.0, math.pi / 8.0
        return 2.0, 2.0 / 3.0


PARABOLIC = BeadShape("parabolic", 1.0, 0.0)
COSINE = BeadShape("cosine", 1.0, -0.2232)
ELLIPTICAL = BeadShape("elliptical", 0.5, 0.0)
BOX = BeadShape("box", 0.0, 0.0)

PRESETS: dict[str, BeadShape] = {s.name: s for s in (PARABOLIC, COSINE, ELLIPTICAL, BOX)}


def describe(q: float, kappa: float) -> str:
    """Name a fitted (q, kappa) by the nearest preset, for logs and reports."""
    if q == 0.0:
        return "box"
    if q == 0.5:
        return "elliptical" if abs(kappa) < 0.1 else f"elliptical(kappa={kappa:+.2f})"
    if abs(kappa) < 0.06:
        return "parabolic"
    if abs(kappa - COSINE.kappa) < 0.06:
        return "cosine"
    return f"rounded(kappa={kappa:+.2f})"
