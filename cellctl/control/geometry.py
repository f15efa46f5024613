"""Corrections from the part's geometry: they scale the area the flow controller holds.

The flow controller (flow.py) holds the target cross-section against the process's drift
within one bead. Two errors it cannot see are here, and each scales the target area of the
bead being laid.

Layer to layer: iterative learning on height. This is Heralic et al.'s idea for laser
metal-wire deposition: the height error of layer n at a place is corrected by layer n+1 at
the same place. Every measured slice leaves its crest's absolute z. The next layer's target
area at a point is scaled so that its bead rises by the missing height, times a learning
gain L: with the section's aspect kept, the height goes as the square root of the area, so
A = A* ((h* + L d) / h*)^2, with d = nominal top minus measured top of the layer below. A low
spot gets more material, a high spot less, within [min_scale, max_scale]. Borish et al.
(ORNL) corrected -100 % to +50 % height deviations to within 10 % of a layer in two layers
this way on a large-scale extruder.

From the as-built map (asbuilt/next_layer.py), where it covers: the map knows all of layer n,
not only each slice's crest, so a groove between two beads or a bead's overfilled end counts.
Before layer n+1, each of its beads gets an area factor along its path (the one that brings
its lane's top nearest the design, under the bead model); it replaces the slices' height term
where it is known, and the slices' term stands wherever it is not (no map, no planned job, a
bead off the plan).

Beside the neighbour: fill (fill.py). Where the bead being laid lies further from the bead
before it than planned (a gap) or closer (crowding), or beside a neighbour laid wide or thin,
its section is changed there by the space that differs: found from the surface the
neighbour's slices measured, at the place the material commanded now will land, so without
the look-behind's dead time. Nothing carries on to the next bead, which has a pitch of its
own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellctl.capture.layer_tops import LayerTops
from cellctl.capture.nearest import NearestPoints
from cellctl.capture.surface import SurfaceMemory
from cellctl.config.schema import Settings
from cellctl.control.fill import FillParams, PitchReference, fill_scale, neighbour_crest
from cellctl.control.slices import Ahead, target_section_mm2

ACROSS_MM = 0.1  # the spacing of the neighbour's surface sampled across the path
REFRESH_MM = 0.5  # the fill prediction is made again once the nozzle has moved this far
CREST_WINDOW = 5  # crest readings (every REFRESH_MM of travel) a correction stands on
RECORD_STEP = 0.02  # a fill factor that moved this much since the last record is recorded
MAP_REACH_MM = 1.0  # a map factor further than this from the point asked for is not used
MAP_RECORD_STEP = 0.05  # a map factor that moved this much since the last record is recorded


@dataclass
class GeometryParams:
    learning_gain: float = 1.0  # L: the share of the layer below's error the next layer fixes
    min_scale: float = 0.5
    max_scale: float = 3.0
    fill: FillParams | None = None  # None: no fill correction


@dataclass
class _Bead:
    """What the fill correction learns from the bead being laid, for the one after it."""

    bead_id: int
    layer: int
    target_width: float
    target_area: float
    pitches: list[float] = field(default_factory=list)
    factors: list[float] = field(default_factory=list)  # the fill factors it was laid with
    start_xy: tuple[float, float] | None = None  # where its first prediction was made


@dataclass
class GeometryCorrection:
    params: GeometryParams = field(default_factory=GeometryParams)
    heights: LayerTops = field(default_factory=LayerTops)  # here: height missing, per layer
    surface: SurfaceMemory | None = None  # the neighbour's surface (the capture pipeline's)
    layer_to_layer: bool = True
    current_layer: int = 0
    target_width_mm: float = 1.0
    target_height_mm: float = 1.0
    laying: bool = False
    fill_factor: float = 1.0  # the fill correction in force
    pitch: PitchReference | None = None
    # what the fill correction laid the previous bead of the layer with beyond its target
    neighbour_excess_mm2: float = 0.0
    # fill corrections as they change (cause, factor, why), for the store: drained by the owner
    corrections: list[tuple[str, float, str]] = field(default_factory=list)
    # the layer-to-layer factors read from the as-built map, per bead id (use_map)
    map_factors: dict[int, NearestPoints] = field(default_factory=dict)
    map_factor: float | None = None  # the one in force (None: the slices' term is)
    _bead: _Bead | None = None
    _fill_at: tuple[float, float] | None = None
    _recorded: float = 1.0  # the fill factor last recorded
    _map_recorded: float = 1.0  # the map factor last recorded

    def __post_init__(self) -> None:
        if self.params.fill is not None and self.pitch is None:
            self.pitch = PitchReference(self.params.fill.pitch_mm)

    def start_bead(self, bead_id: int, layer: int, target_width_mm: float,
                   target_height_mm: float) -> None:
        self._finish_bead(layer)
        self.current_layer = layer
        self.target_width_mm = target_width_mm
        self.target_height_mm = target_height_mm
        self.laying = True
        self.fill_factor, self._fill_at = 1.0, None
        self._bead = _Bead(bead_id, layer, target_width_mm,
                           target_section_mm2(target_width_mm, target_height_mm))

    def end_bead(self) -> None:
        self.laying = False
        self.fill_factor, self._fill_at = 1.0, None

    def _finish_bead(self, next_layer: int) -> None:
        """The bead before this one: its pitch for the reference, the fill it was given for
        the bead beside it."""
        bead, self._bead = self._bead, None
        self.neighbour_excess_mm2 = 0.0
        if bead is None or bead.layer != next_layer:
            return
        fill = self.params.fill
        if bead.pitches and self.pitch is not None and fill is not None:
            self.pitch.learn(float(np.median(bead.pitches)), fill.dead_band * bead.target_width)
        if bead.factors:
            self.neighbour_excess_mm2 = (float(np.median(bead.factors)) - 1.0) * bead.target_area

    def new_job(self) -> None:
        """JOB_START: the map's factors were for the last job's beads (ids repeat)."""
        self.map_factors.clear()
        self.map_factor = None

    def use_map(self, layer: int, bead_id: np.ndarray, xy: np.ndarray, k: np.ndarray) -> None:
        """Take `layer`'s factors from the map of the layer below (asbuilt/next_layer.py: per
        sample its bead id, (x, y) mm and factor); they replace the slices' height term along
        those beads."""
        for bead in np.unique(bead_id):
            on = bead_id == bead
            points = NearestPoints()
            points.extend(xy[on], k[on])
            self.map_factors[int(bead)] = points
        self.corrections.append((
            "layer_map", float(np.median(k)),
            f"layer {layer}: section factors from layer {layer - 1}'s as-built map along "
            f"{len(np.unique(bead_id))} beads, median x{np.median(k):.3f} "
            f"(x{k.min():.2f} to x{k.max():.2f})"))

    def _from_map(self, at: Ahead) -> float | None:
        """The map's factor for the bead being laid where its material lands, or None."""
        bead = self._bead
        points = self.map_factors.get(bead.bead_id) if bead is not None else None
        found = points.nearest(at.x, at.y) if points is not None else None
        k = found[1] if found is not None and found[0] <= MAP_REACH_MM else None
        if k is not None and abs(k - self._map_recorded) >= MAP_RECORD_STEP:
            self._map_recorded = k
            self.corrections.append((
                "layer_map", k, f"bead {bead.bead_id}: section x{k:.3f} at ({at.x:.1f}, "  # type: ignore[union-attr]
                f"{at.y:.1f}) mm, from the as-built map of layer {self.current_layer - 1}"))
        self.map_factor = k
        return k

    def on_slice(self, record: dict) -> None:
        """Learn from a measured slice: its height error, for the next layer."""
        if not record.get("ok"):
            return
        top = record.get("top_z_mm")
        if top is not None:
            self.heights.add(record["layer"], record["x_mm"], record["y_mm"],
                             record["z_mm"] - top)  # the nozzle path is the layer's top

    def scale_at(self, at: Ahead, *, refresh: bool = True) -> float:
        """The factor on the target area where the material commanded now will land.
        `refresh=False` keeps the fill factor last read (a step that must write at once;
        the next tick reads the neighbour again)."""
        p = self.params
        scale = 1.0
        k = None
        if self.layer_to_layer and self.current_layer > 0:
            k = self._from_map(at)
            d = self.heights.value(self.current_layer - 1, at.x, at.y) if k is None else None
            if k is not None:
                scale *= k
            elif d is not None:
                h = self.target_height_mm
                scale *= max(h + p.learning_gain * d, 0.0) ** 2 / h**2
        scale *= self._fill(at) if refresh or self._fill_at is None else self.fill_factor
        return min(max(scale, p.min_scale), p.max_scale)

    def _fill(self, at: Ahead) -> float:
        fill, surface, bead = self.params.fill, self.surface, self._bead
        if fill is None or surface is None or bead is None or not self.laying \
                or at.heading == (0.0, 0.0):
            return 1.0
        if self._fill_at is not None and np.hypot(at.x - self._fill_at[0],
                                                  at.y - self._fill_at[1]) < REFRESH_MM:
            return self.fill_factor
        self._fill_at = (at.x, at.y)
        w, h = self.target_width_mm, self.target_height_mm
        if bead.start_xy is None:
            bead.start_xy = (at.x, at.y)
        if np.hypot(at.x - bead.start_xy[0], at.y - bead.start_xy[1]) < w:
            # the bead's start cap, and a heading still partly the travel move's: the
            # neighbour would be sampled along, not across (as usable_for_control skips it)
            return 1.0
        u = np.arange(-2.0 * w, 2.0 * w + 0.5 * ACROSS_MM, ACROSS_MM)
        across = np.array([at.heading[1], -at.heading[0]])
        xy = np.array([at.x, at.y]) + np.outer(u, across)
        before = surface.before_at(self.current_layer, xy) - (at.z - h)  # over the base
        crest = neighbour_crest(u, before, w, h)
        self.fill_factor = 1.0
        if crest is None:
            return 1.0
        bead.pitches.append(crest)
        # a pitch error is steady along the bead: the last CREST_WINDOW readings must agree
        # within the dead band, so an odd one (the neighbour's end cap, a shadow, the ahead
        # point past the bead's end) does not move the valve
        recent = bead.pitches[-CREST_WINDOW:]
        crest = float(np.median(recent))
        steady = len(recent) == CREST_WINDOW and max(recent) - min(recent) <= fill.dead_band * w
        planned = self.pitch.pitch_mm if self.pitch is not None else None
        if planned is not None and steady:
            self.fill_factor = fill_scale(crest, planned, self.neighbour_excess_mm2, w, h,
                                         bead.target_area, fill)
        bead.factors.append(self.fill_factor)
        if abs(self.fill_factor - self._recorded) >= RECORD_STEP:
            self._recorded = self.fill_factor
            self.corrections.append((
                "fill", self.fill_factor,
                f"bead {bead.bead_id}: section x{self.fill_factor:.3f}; neighbour crest "
                f"{crest:.2f} mm away, planned pitch {planned:.2f} mm, neighbour laid "
                f"{self.neighbour_excess_mm2:+.2f} mm^2 beyond its target"))
        return self.fill_factor


def geometry_correction(settings: Settings) -> GeometryCorrection:
    """The corrections `control.*` asks for, with a surface memory of their own (the capture
    pipeline fills it: pass `.surface` to it)."""
    c = settings.control
    fill = (FillParams(max_scale=c.fill_max_scale, pitch_mm=c.fill_pitch_mm)
            if c.fill_correction else None)
    return GeometryCorrection(GeometryParams(fill=fill), surface=SurfaceMemory(),
                              layer_to_layer=c.layer_to_layer)
