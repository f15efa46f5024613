"""What each layer's top measured at each place: the surface the next layer stands on.

Fed with every slice's crest z; asked for the nearest measurement of a layer within
`reach_mm` of a point (a k-d tree per layer: nearest.py). Used twice: the pipeline puts a
bead of layer n on the measured top of layer n - 1, and the layer-to-layer height correction
(cellctl.control.geometry) reads the height missing there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from cellctl.capture.nearest import NearestPoints


@dataclass
class LayerTops:
    reach_mm: float = 3.0
    _layers: dict[int, NearestPoints] = field(default_factory=dict)

    def add(self, layer: int, x_mm: float, y_mm: float, value: float) -> None:
        self._layers.setdefault(layer, NearestPoints()).add(x_mm, y_mm, value)

    def value(self, layer: int, x_mm: float, y_mm: float) -> float | None:
        """The nearest value of `layer` within reach of (x, y), or None."""
        points = self._layers.get(layer)
        found = points.nearest(x_mm, y_mm) if points is not None else None
        if found is None or found[0] > self.reach_mm:
            return None
        return found[1]
