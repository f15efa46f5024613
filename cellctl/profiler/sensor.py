"""A sensor-aware correction of a frame slice's width and height (issue 13, item 2).

A stereo depth camera does not see the surface: its matcher smooths across the bead's foot
and flattens the crest, by amounts that depend on how the camera sees the bead. The
correction is a small linear model per quantity q (width, height), in mm:

    q = offset_mm + gain * q_measured + across_mm * sin^2(theta) + distance_mm * (d / 100 mm - 1)

theta is the angle between the stereo baseline (the camera's x axis) and the bead's axis
(90 degrees: the baseline runs across the bead), d the distance from the camera to the
slice along the optical axis. The defaults (offset 0, gain 1, the rest 0) change nothing;
`cellctl calibrate beads` fits the terms by least squares on reference beads. The mean
height follows the height ratio, the crest's z the height's change, and the area the width
and height ratios (the section keeps its shape), unless the reference beads' areas were known
and the area has its own offset and gain (`area`: a pinned family reads the width best but
carries its own fill factor, and the flow loop controls on area); the edges move
symmetrically about the centre. Why this model: docs/profiler.md.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

REFERENCE_DISTANCE_MM = 100.0  # the distance term is zero here


class SensorTerms(BaseModel):
    """The terms of one quantity's correction (all zero, gain 1: none)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    offset_mm: float = Field(0.0, ge=-20.0, le=20.0, description="constant added, mm")
    gain: float = Field(1.0, ge=0.2, le=5.0, description="factor on the measured value")
    across_mm: float = Field(
        0.0, ge=-10.0, le=10.0,
        description="added times sin^2 of the baseline-to-bead-axis angle (1: baseline across)")
    distance_mm: float = Field(
        0.0, ge=-10.0, le=10.0,
        description="added per 100 mm of camera-to-slice distance beyond 100 mm")

    @property
    def identity(self) -> bool:
        return (self.offset_mm == 0.0 and self.gain == 1.0 and self.across_mm == 0.0
                and self.distance_mm == 0.0)

    def apply(self, measured: float, view: SensorView) -> float:
        return (self.offset_mm + self.gain * measured + self.across_mm * view.across
                + self.distance_mm * view.distance_term)


class AreaTerms(BaseModel):
    """The area's own correction, fitted where the reference beads' areas are known (weighed:
    mass / (density x length)); without it the area follows the width and height ratios."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    offset_mm2: float = Field(0.0, ge=-200.0, le=200.0, description="constant added, mm^2")
    gain: float = Field(1.0, ge=0.2, le=5.0, description="factor on the measured area")

    @property
    def identity(self) -> bool:
        return self.offset_mm2 == 0.0 and self.gain == 1.0

    def apply(self, measured: float) -> float:
        return self.offset_mm2 + self.gain * measured


class SensorParams(BaseModel):
    """`profiler.sensor`: the depth camera's correction of a frame slice (default: none), and
    how far it smears depth across a step (the smear guard, drop_guard.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    width: SensorTerms = SensorTerms()
    height: SensorTerms = SensorTerms()
    area: AreaTerms = AreaTerms()
    smear_px: float = Field(
        2.5, ge=0.0, le=20.0,
        description="how far the camera smears depth across a step, in pixels (a matcher's "
        "half window, flying pixels): on a later layer the fit leaves the flank that close to "
        "a drop below the layer it stands on out (drop_guard.py); 0: off")
    noise_mm: float = Field(
        0.0, ge=0.0, le=5.0,
        description="the camera's depth noise of one point at the working distance (the "
        "calibration measures it on the plate around its reference beads): the least noise a "
        "later layer's slice assumes, where no substrate shows to measure it; 0: the slice's "
        "own estimate alone")

    @property
    def identity(self) -> bool:
        """No correction of the sizes (the smear guard is not a correction: it chooses data)."""
        return self.width.identity and self.height.identity and self.area.identity

    def guard_mm(self, K: np.ndarray, distance_mm: float) -> float:
        """The smear at a slice `distance_mm` along the optical axis: smear_px pixels there."""
        f = float(K[0, 0])
        return self.smear_px * distance_mm / f if f > 0 and distance_mm > 0 else 0.0


@dataclass(frozen=True, slots=True)
class SensorView:
    """How the camera sees a slice: sin^2 of the baseline-to-bead angle, and the distance."""

    across: float  # 1: the baseline runs across the bead, 0: along it
    distance_mm: float

    @property
    def distance_term(self) -> float:
        return self.distance_mm / REFERENCE_DISTANCE_MM - 1.0


def view_of(T_world_camera: np.ndarray, along: np.ndarray, origin_m: np.ndarray) -> SensorView:
    """The view of a slice (bead axis `along`, a world unit vector; centre `origin_m`) from a
    camera at T_world_camera (its x axis is the stereo baseline, z the optical axis)."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    cos = float(T[:3, 0] @ along)
    distance = float((np.asarray(origin_m, dtype=np.float64) - T[:3, 3]) @ T[:3, 2])
    return SensorView(max(0.0, 1.0 - cos * cos), 1000.0 * distance)


def correct(profile, sensor: SensorParams, view: SensorView):
    """The profile with its width and height corrected (in place; returned). A profile that
    measured nothing, or a correction that would make a size not positive, is left as it is
    (the latter with extra['sensor'] saying so). The crest's z (extra['top_z_mm']) moves with
the height: the next layer's base and the layer-to-layer control read it, and a raw crest
there put a stereo camera's layer 1 0.04 mm too high (docs/profiler.md). extra['sensor_raw']
keeps what was measured: the record of the raw reading, and the next slice's warm start
(`raw_previous`)."""
    if not profile.ok or sensor.identity:
        return profile
    w0, h0 = profile.width_mm, profile.height_mm
    if not (w0 > 0.0 and h0 > 0.0):  # nothing to scale the area and edges by
        profile.extra["sensor"] = "correction not applied: the measured size is <= 0"
        return profile
    w, h = sensor.width.apply(w0, view), sensor.height.apply(h0, view)
    if not (w > 0.0 and h > 0.0 and math.isfinite(w) and math.isfinite(h)):
        profile.extra["sensor"] = "correction not applied: it gave a size <= 0"
        return profile
    rw, rh = w / w0, h / h0
    profile.extra["sensor_raw"] = {"width_mm": w0, "height_mm": h0,
                                   "left_edge_mm": profile.left_edge_mm,
                                   "right_edge_mm": profile.right_edge_mm}
    profile.width_mm, profile.height_mm = w, h
    if profile.area_mm2 is not None:
        profile.extra["sensor_raw"]["area_mm2"] = profile.area_mm2
        profile.area_mm2 = corrected_area(sensor, profile.area_mm2, rw, rh)
    if profile.mean_height_mm is not None:
        profile.mean_height_mm *= rh
    top = profile.extra.get("top_z_mm")
    if top is not None:  # the crest moves with the height: the next layer stands on it
        profile.extra["sensor_raw"]["top_z_mm"] = top
        profile.extra["top_z_mm"] = round(top + (h - h0), 4)
    if profile.left_edge_mm is not None and profile.right_edge_mm is not None:
        c = 0.5 * (profile.left_edge_mm + profile.right_edge_mm)
        profile.left_edge_mm, profile.right_edge_mm = c - 0.5 * w, c + 0.5 * w
    return profile


def corrected_area(sensor: SensorParams, raw_area: float, rw: float, rh: float) -> float:
    """The area's own terms where fitted (and positive), else the raw area times the width
    and height ratios rw, rh: the one rule the correction and the calibration's residuals use."""
    if not sensor.area.identity:
        area = sensor.area.apply(raw_area)
        if area > 0.0:  # else a fit extrapolated past its beads: the ratios
            return area
    return raw_area * rw * rh


def raw_previous(previous):
    """`previous` as it was measured, before the correction: a warm start from corrected
    edges would feed the correction back into the fit."""
    raw = previous.extra.get("sensor_raw") if previous is not None else None
    if raw is None:
        return previous
    out = copy.copy(previous)
    out.left_edge_mm, out.right_edge_mm = raw["left_edge_mm"], raw["right_edge_mm"]
    out.width_mm, out.height_mm = raw["width_mm"], raw["height_mm"]
    return out
