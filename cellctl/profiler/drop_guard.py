"""Where a depth camera's smear corrupts a bead's flank: beside a drop below its substrate.

A bead of a later layer stands on the top of the layer below, and beside it the surface can
fall away: the gap between two beads of the layer below. A depth camera smears depth across
such a step (a stereo matcher's window, a time-of-flight pixel's mixed return: the "flying
pixels"), by a few pixels either side, so the last fraction of a millimetre of the bead's
flank reads low, and a fit through it puts the contact edge inside the bead (the simulated
cell's sensor model, 1 px of blur: layer-1 beads read 0.13 mm narrow). On the bead's own
layer-0 foot there is no drop (the substrate meets the flank), so nothing changes there.

The guard takes those bins out of the fit: bins within `guard_mm` of a point that lies a
gap's depth below the held substrate (`CrossSection.low`: binning.DROP_MM), themselves above
it. The low bins stay: they say where the bead is not, and without them a stereo frame's fit
ran out over the gap (layer 1 through the stereo camera: +1.2 mm on one slice in nine; a
smeared point just inside the edge that reads low costs 0.02-0.05 mm instead). The learnt or
pinned cross-section family then places the edge from the flank the camera saw cleanly, as
it does on the side a neighbour hides. `guard_mm` is the camera's smear, `profiler.sensor.smear_px`,
at the slice's distance (profile_frame converts it).
"""

from __future__ import annotations

import numpy as np

from cellctl.profiler.binning import CrossSection


def guarded_weights(cs: CrossSection, xs: np.ndarray, guard_mm: float) -> np.ndarray:
    """The profile's bin weights with the bins the smear reaches set to 0: a bin within
    `guard_mm` of a low point that holds none itself (a low bin stays: it says where the bead
    is not). `xs`: the points' across positions as binned (de-yawed or not)."""
    w = cs.profile.w
    if guard_mm <= 0.0 or cs.low is None:
        return w
    drops = np.sort(xs[cs.low & cs.keep])
    if drops.size == 0:
        return w
    x = cs.profile.x
    i = np.searchsorted(drops, x)
    left = drops[np.maximum(i - 1, 0)]
    right = drops[np.minimum(i, drops.size - 1)]
    dist = np.minimum(np.abs(x - left), np.abs(x - right))
    smeared = (dist <= guard_mm) & (dist > 0.5 * cs.profile.bin_width)
    return np.where(smeared, 0.0, w) if smeared.any() else w
