"""Calibration of the sensor correction (`profiler.sensor`) against reference beads whose
width and height were measured by hand (issue 13, item 3): read the reference file, measure
each bead as `cellctl profile` does with no correction, fit the correction's terms by least
squares, and give the residuals before and after. Pure numpy; every refusal is a
CalibrationError whose message names what is wrong and what is allowed.

Beads on the plate fit the terms. Beads that stand on a layer (`on_layer_mm`: the top of a
two-layer single-bead wall, its height above the plate) choose the camera's smear instead
(`profiler.sensor.smear_px`, drop_guard.py): how much of a later layer's flank beside the drop
to the plate the profiler leaves out. No plate bead shows it, and it is the camera's: the
sensor model reads walls best at 2.5 px, the stereo pair at 1.5 (docs/profiler.md). The walls
do not enter the terms' fit: their reading is offset from a plate bead's by an amount that
depends on what stands beside them, so a term fitted on lone walls over-corrects a wall of
many beads (measured: docs/profiler.md, "The smear is the camera's"). The plate beside the
plate beads gives the camera's depth noise (`profiler.sensor.noise_mm`), which a later
layer's slice cannot measure (docs/profiler.md, "Which way the bead ran, and the camera's
noise").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from cellctl.config.errors import ConfigError
from cellctl.config.explain import read_yaml
from cellctl.inputs import InputError, expand_paths, load_frame
from cellctl.profiler.bead import measure_bead
from cellctl.profiler.frame import slice_geometry
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.sensor import (
    AreaTerms,
    SensorParams,
    SensorTerms,
    SensorView,
    corrected_area,
    view_of,
)

WIDTH_RANGE_MM = (1.0, 30.0)
HEIGHT_RANGE_MM = (0.2, 20.0)
AREA_RANGE_MM2 = (0.1, 600.0)
MIN_BEADS = 3
TERMS = ("gain", "across", "distance")  # the offset is always fitted
DEFAULT_TERMS = ("gain",)  # what 12 stereo beads support (docs/profiler.md)
CANDIDATE_SHAPES = ("parabolic", "cosine", "elliptical")  # tried besides the configured one
_ENTRY_KEYS = {"frame", "width_mm", "height_mm"}
_OPTIONAL_KEYS = {"area_mm2", "on_layer_mm"}  # area weighed: mass / (density x length), on
# every bead or none; on_layer_mm: the bead stands on a layer whose top is that high (a wall)
ON_LAYER_RANGE_MM = (0.2, 500.0)
SMEAR_CANDIDATES_PX = tuple(0.5 * i for i in range(9))  # 0 .. 4 px: what the walls choose from


class CalibrationError(Exception):
    """A reason to refuse the calibration (and write nothing)."""


@dataclass(frozen=True)
class ReferenceBead:
    frame: Path
    width_mm: float
    height_mm: float
    where: str  # file:line of the entry
    area_mm2: float | None = None
    on_layer_mm: float | None = None  # the top of the layer it stands on (None: the plate)


@dataclass(frozen=True)
class MeasuredBead:
    ref: ReferenceBead
    width_mm: float  # as measured, uncorrected (mean over a directory's frames)
    height_mm: float
    view: SensorView
    area_mm2: float = math.nan
    noise_mm: float = math.nan  # the depth noise of one point, from the plate beside the bead


def read_reference(path: str | Path) -> list[ReferenceBead]:
    """The beads of a reference file, each checked: a frame path (relative to the file's
    folder) and hand-measured width_mm and height_mm within the allowed ranges."""
    path = Path(path)
    try:
        data, lines = read_yaml(path, what="reference beads")
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    beads = data.get("beads")
    if not isinstance(beads, list) or set(data) != {"beads"}:
        raise CalibrationError(f"{path}: expected one key, 'beads': a list of entries "
                               "{frame: PATH, width_mm: MM, height_mm: MM}")
    out = []
    for i, entry in enumerate(beads):
        where = f"{path}:{lines.get(f'beads.{i}', '?')}"
        if (not isinstance(entry, dict) or not _ENTRY_KEYS <= set(entry)
                or set(entry) - _ENTRY_KEYS - _OPTIONAL_KEYS):
            got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
            raise CalibrationError(f"{where}: beads[{i}] must have the keys frame, width_mm, "
                                   f"height_mm and may have area_mm2, on_layer_mm; got {got}")
        frame = entry["frame"]
        if not isinstance(frame, str) or not frame:
            raise CalibrationError(f"{where}: beads[{i}].frame must be a path (a .npz depth "
                                   f"frame or a directory of one bead's frames); got {frame!r}")
        sizes = []
        for key, (lo, hi), unit in (("width_mm", WIDTH_RANGE_MM, "mm"),
                                    ("height_mm", HEIGHT_RANGE_MM, "mm"),
                                    ("area_mm2", AREA_RANGE_MM2, "mm^2"),
                                    ("on_layer_mm", ON_LAYER_RANGE_MM, "mm")):
            value = entry.get(key)
            if value is None and key in _OPTIONAL_KEYS:
                sizes.append(None)
                continue
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value) or not lo <= value <= hi):
                raise CalibrationError(f"{where}: beads[{i}].{key} = {value!r}: must be a "
                                       f"number of {unit} from {lo:g} to {hi:g}")
            sizes.append(float(value))
        frame_path = Path(frame) if Path(frame).is_absolute() else path.parent / frame
        out.append(ReferenceBead(frame_path, sizes[0], sizes[1], where, sizes[2], sizes[3]))
    walls = [b for b in out if b.on_layer_mm is not None]
    out = [b for b in out if b.on_layer_mm is None] + walls  # the plate's first
    if walls and len(walls) < MIN_BEADS:
        raise CalibrationError(f"{walls[0].where}: {len(walls)} bead(s) on a layer "
                               f"(on_layer_mm); choosing the camera's smear needs at least "
                               f"{MIN_BEADS}, or none")
    with_area = [b.area_mm2 is not None for b in out if b.on_layer_mm is None]
    if any(with_area) and not all(with_area):
        first = out[with_area.index(not with_area[0])].where
        raise CalibrationError(f"{first}: area_mm2 is given on some beads and not on others; "
                               "give it on every bead (it fits the area's own correction) or "
                               "on none")
    plate = len(out) - len(walls)
    if plate < MIN_BEADS:
        raise CalibrationError(f"{path}: {plate} reference bead(s) on the plate; a "
                               f"calibration needs at least {MIN_BEADS}")
    return out


def measure_reference(bead: ReferenceBead, params: ProfilerParams,
                      plane_correction: np.ndarray, smear_px: float | None = None
                      ) -> MeasuredBead:
    """The bead measured as `cellctl profile` reads its frame(s) (a bead on a layer as the
    daemon reads a later layer's, with the smear guard at `smear_px`, default the
    configured), with no sensor correction (the fit replaces any correction, it does not
    compose with it)."""
    smear = params.sensor.smear_px if smear_px is None else smear_px
    raw = params.model_copy(update={"sensor": SensorParams(smear_px=smear,
                                                           noise_mm=params.sensor.noise_mm)})
    frames = []
    for path, kind in expand_paths([str(bead.frame)]):
        if kind != "frame":
            reason = kind.removeprefix("error:") if kind.startswith("error:") else \
                f"{path}: a {kind}, not a depth frame (.npz)"
            raise CalibrationError(f"{bead.where}: {reason}")
        try:
            frames.append(load_frame(path))
        except InputError as exc:
            raise CalibrationError(f"{bead.where}: {exc}") from None
    profiles = measure_bead(frames, raw, plane_correction, on_layer_mm=bead.on_layer_mm)
    bad = [(f.source, p.reason) for f, p in zip(frames, profiles, strict=True) if not p.ok]
    if bad:
        source, reason = bad[0]
        raise CalibrationError(f"{bead.where}: frame {source} measures nothing ({reason}); "
                               "every reference frame must show its bead")
    views = [_view(f, raw, plane_correction) for f in frames]
    return MeasuredBead(bead, float(np.mean([p.width_mm for p in profiles])),
                        float(np.mean([p.height_mm for p in profiles])),
                        SensorView(float(np.mean([v.across for v in views])),
                                   float(np.mean([v.distance_mm for v in views]))),
                        float(np.mean([p.area_mm2 for p in profiles])),
                        float(np.mean([p.extra.get("noise_mm", math.nan) for p in profiles])))


def _view(frame, params: ProfilerParams, plane_correction: np.ndarray) -> SensorView:
    T = np.asarray(plane_correction, dtype=np.float64) @ frame.T_world_camera
    geom = slice_geometry(T, travel_dir=frame.travel_dir, roi=frame.roi,
                          span_mm=params.span_mm, slice_mm=params.slice_mm)
    return view_of(T, geom.along, geom.origin)  # a frame that measured has a geometry


def fit(beads: list[MeasuredBead], terms: tuple[str, ...] = DEFAULT_TERMS) -> SensorParams:
    """Least squares, per quantity, of the hand-measured value on the measured one and the
    view: q_ref = offset + gain q + across sin^2(theta) + distance (d/100 - 1)."""
    unknown = set(terms) - set(TERMS)
    if unknown:
        raise CalibrationError(f"unknown term(s) {sorted(unknown)}; allowed: {', '.join(TERMS)}")
    if len(beads) < max(MIN_BEADS, len(terms) + 2):
        raise CalibrationError(f"{len(beads)} usable beads cannot fit offset + "
                               f"{' + '.join(terms) or 'nothing'}: need at least "
                               f"{max(MIN_BEADS, len(terms) + 2)}")
    fitted = {}
    for name in ("width", "height"):
        q = np.array([getattr(b, f"{name}_mm") for b in beads])
        ref = np.array([getattr(b.ref, f"{name}_mm") for b in beads])
        cols = {"offset_mm": np.ones_like(q)}
        if "gain" in terms:
            cols["gain"] = q
        if "across" in terms:
            cols["across_mm"] = np.array([b.view.across for b in beads])
        if "distance" in terms:
            cols["distance_mm"] = np.array([b.view.distance_term for b in beads])
        A = np.column_stack(list(cols.values()))
        if np.linalg.matrix_rank(A) < A.shape[1]:
            raise CalibrationError(
                f"the reference beads cannot separate the terms {list(cols)}: they need "
                "different sizes, and for 'across' both baseline orientations, for "
                "'distance' different distances")
        target = ref if "gain" in terms else ref - q
        coef = np.linalg.lstsq(A, target, rcond=None)[0]
        values = {k: round(float(v), 5) for k, v in zip(cols, coef, strict=True)}
        try:
            fitted[name] = SensorTerms(**values)
        except ValidationError as exc:
            raise CalibrationError(f"the {name} fit {values} is outside what the correction "
                                   f"allows ({exc.errors()[0]['msg']}): check the reference "
                                   "values and frames") from None
    if all(b.ref.area_mm2 is not None for b in beads):
        fitted["area"] = _fit_area(beads, "gain" in terms)
    return SensorParams(**fitted)


def _fit_area(beads: list[MeasuredBead], gain: bool) -> AreaTerms:
    """The area's offset (and gain) on the reference areas, from the raw measured areas."""
    q = np.array([b.area_mm2 for b in beads])
    ref = np.array([b.ref.area_mm2 for b in beads])
    if gain and np.ptp(q) > 0:
        coef = np.linalg.lstsq(np.column_stack([np.ones_like(q), q]), ref, rcond=None)[0]
        values = {"offset_mm2": round(float(coef[0]), 4), "gain": round(float(coef[1]), 5)}
    else:
        values = {"offset_mm2": round(float(np.mean(ref - q)), 4)}
    try:
        return AreaTerms(**values)
    except ValidationError as exc:
        raise CalibrationError(f"the area fit {values} is outside what the correction allows "
                               f"({exc.errors()[0]['msg']}): check the reference areas") from None


def area_residuals(beads: list[MeasuredBead], sensor: SensorParams) -> np.ndarray:
    """Corrected minus reference area, % of the reference (empty without reference areas)."""
    if not beads or any(b.ref.area_mm2 is None for b in beads):
        return np.array([])
    out = []
    for b in beads:
        rw = sensor.width.apply(b.width_mm, b.view) / b.width_mm
        rh = sensor.height.apply(b.height_mm, b.view) / b.height_mm
        a = corrected_area(sensor, b.area_mm2, rw, rh)
        out.append(100.0 * (a - b.ref.area_mm2) / b.ref.area_mm2)
    return np.array(out)


def residuals(beads: list[MeasuredBead], sensor: SensorParams) -> np.ndarray:
    """(n, 2) corrected minus hand-measured width and height, mm."""
    return np.array([(sensor.width.apply(b.width_mm, b.view) - b.ref.width_mm,
                      sensor.height.apply(b.height_mm, b.view) - b.ref.height_mm)
                     for b in beads])


@dataclass(frozen=True)
class Fit:
    shape: str  # the profiler.shape the beads were measured with
    beads: list[MeasuredBead]  # on the plate: what the terms are fitted on
    sensor: SensorParams
    walls: list[MeasuredBead] = field(default_factory=list)  # on a layer, at sensor.smear_px
    walls_before: list[MeasuredBead] = field(default_factory=list)  # at the configured smear
    smear_rms_mm: dict[float, float] = field(default_factory=dict)  # candidate -> walls' RMS

    @property
    def score(self) -> float:
        """Mean squared residual after the fit, width and height together (mm^2)."""
        return float(np.mean(residuals(self.beads, self.sensor) ** 2))


def calibrate(refs: list[ReferenceBead], params: ProfilerParams, plane_correction: np.ndarray,
              terms: tuple[str, ...] = DEFAULT_TERMS,
              shapes: tuple[str, ...] = CANDIDATE_SHAPES) -> tuple[Fit, list[Fit | str]]:
    """The best fit over the cross-section families tried (the configured profiler.shape
    first, then `shapes`): a stereo camera's bead reads more repeatably through a pinned
    family than through one learnt per frame (docs/profiler.md). The configured shape must
    measure every bead (else CalibrationError naming the frame); another family that cannot
    is skipped, its reason in the list of every attempt."""
    tried: list[Fit | str] = []
    order = [params.shape] + [s for s in shapes if s != params.shape]
    plate = [r for r in refs if r.on_layer_mm is None]
    walls = [r for r in refs if r.on_layer_mm is not None]
    for shape in order:
        p = params.model_copy(update={"shape": shape})
        try:
            beads = [measure_reference(r, p, plane_correction) for r in plate]
            sensor = fit(beads, terms).model_copy(update={"smear_px": params.sensor.smear_px})
            tried.append(Fit(shape, beads, sensor))
        except CalibrationError as exc:
            if shape == params.shape:
                raise
            tried.append(f"shape {shape}: {exc}")
    best = min((t for t in tried if isinstance(t, Fit)), key=lambda t: t.score)
    best = replace(best, sensor=best.sensor.model_copy(update={"noise_mm": camera_noise(best)}))
    if walls:
        on_walls = params.model_copy(update={
            "shape": best.shape,
            "sensor": params.sensor.model_copy(update={"noise_mm": best.sensor.noise_mm})})
        best = _choose_smear(best, walls, on_walls, plane_correction)
        tried = [best if isinstance(t, Fit) and t.shape == best.shape else t for t in tried]
    return best, tried


def camera_noise(fit_: Fit) -> float:
    """The camera's depth noise of one point: the median over the plate beads of the noise
    their slices measured on the plate beside them (binning.py's substrate line). A later
    layer's slice cannot measure it (no substrate shows) and takes it as its least noise."""
    noise = [b.noise_mm for b in fit_.beads if math.isfinite(b.noise_mm)]
    return round(float(np.median(noise)), 4) if noise else 0.0


def _choose_smear(best: Fit, walls: list[ReferenceBead], params: ProfilerParams,
                  plane_correction: np.ndarray) -> Fit:
    """The smear the walls read best with, through the plate's fit: the least width RMS over
    SMEAR_CANDIDATES_PX (the smaller on a tie). A wall that measures nothing at a candidate
    rules the candidate out; one that measures nothing at every candidate is refused."""
    measured: dict[float, list[MeasuredBead]] = {}
    rms: dict[float, float] = {}
    reasons = []
    for smear in SMEAR_CANDIDATES_PX:
        try:
            got = [measure_reference(w, params, plane_correction, smear) for w in walls]
        except CalibrationError as exc:
            reasons.append(str(exc))
            continue
        measured[smear] = got
        rms[smear] = float(np.sqrt(np.mean(residuals(got, best.sensor)[:, 0] ** 2)))
    if not rms:
        raise CalibrationError(f"no bead on a layer measures at any smear: {reasons[0]}")
    chosen = min(rms, key=lambda k: (round(rms[k], 4), k))
    before = measured.get(params.sensor.smear_px) or [
        measure_reference(w, params, plane_correction) for w in walls]
    return replace(best, sensor=best.sensor.model_copy(update={"smear_px": chosen}),
                   walls=measured[chosen], walls_before=before, smear_rms_mm=rms)


def calibration_yaml(sensor: SensorParams, shape: str, header: list[str]) -> str:
    """The configuration fragment: `profiler.shape` and `profiler.sensor`, every term
    written out."""
    body = {"profiler": {"shape": shape, "sensor": sensor.model_dump()}}
    comments = "".join(f"# {line}\n" for line in header)
    return comments + yaml.safe_dump(body, sort_keys=False, default_flow_style=False)
