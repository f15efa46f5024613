"""Point spacing of a slice, from its extent and count (works for grids, scattered points and
single laser lines alike)."""

from __future__ import annotations

import math

# Below this the points carry no cross-section (a nanometre: far under any depth camera's
# resolution), and 1 / spacing would overflow in the binning.
MIN_SPACING_MM = 1e-6


def point_spacing(n: int, px: float, py: float) -> float:
    """Solve (px + s)(py + s) = N s^2 for s, where px, py are the slice's extents in x and y.

    For a regular grid this is exactly its pitch; for a single row (py = 0) it is px/(N-1).
    """
    if n < 2 or px <= 0:
        return 0.0
    b = px + py
    return (b + math.sqrt(b * b + 4.0 * (n - 1) * px * py)) / (2.0 * (n - 1))
