"""What the controller takes from the rest of the cell: which slices it may learn from, its
parameters from the settings, where the nozzle is heading. Shared by the daemon
(cellctl/service) and the in-process loop simulation (cellctl/sim/closed_loop.py)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

from cellctl.config.schema import Settings
from cellctl.control.flow import ControllerParams
from cellctl.link.pose_buffer import PoseBuffer

if TYPE_CHECKING:  # geometry imports this module
    from cellctl.control.geometry import GeometryCorrection

PARABOLIC_AREA = 2.0 / 3.0  # a parabolic section's area over width x height


def controller_params(settings: Settings) -> ControllerParams:
    a = settings.actuator
    return ControllerParams(a.min, a.max, a.safe_value, lag_s=a.lag_s,
                            dead_time_s=a.dead_time_s, slew_per_s=settings.control.slew_per_s)


def target_section_mm2(width_mm: float, height_mm: float) -> float:
    """The cross-section a BEAD_START's target width and height ask for (parabolic: what a
    pneumatic extruder's bead on a flat substrate looks like, docs/control.md)."""
    return PARABOLIC_AREA * width_mm * height_mm


def usable_for_control(record: dict) -> bool:
    """A slice the controller may learn from: measured, not at a corner, not within one bead
    width of the bead's start or end (their rounded caps and the end's blob are not
    cross-sections), not over a step in the layer below (the edge of a low spot: its area is
    uncertain), and of a plausible width (half to twice the target)."""
    width = record["target_width_mm"]
    to_end = record.get("to_end_mm")
    measured = record.get("width_mm") or 0.0
    # a segmentation that merged the bead with its neighbours reads two or three widths
    plausible = 0.5 * width <= measured <= 2.0 * width
    return (record["type"] == "slice" and record["ok"] and bool(record["area_mm2"])
            and plausible and record["turn_deg"] < 10.0 and record["s_mm"] >= width
            and (to_end is None or to_end >= width)
            and (record.get("base_step_mm") or 0.0) <= 0.3)


class ControlInput(NamedTuple):
    """What a usable slice gives the flow controller (`FlowController.on_slice`)."""

    laid_robot_t: float  # when its material was laid, robot clock (the caller maps it to PC)
    speed_mm_s: float  # the tool's speed then
    area_mm2: float  # `control_area`
    slice_mm: float  # the slice's length along the bead


def take_slice(record: dict, settings: Settings, geometry: GeometryCorrection | None
               ) -> ControlInput | None:
    """One slice record, as the daemon's feedback and the in-process closed loop both take it:
    the geometry corrections learn from every straight one (on a turn the section is not the
    bead's), and a slice the controller may use (`usable_for_control`) is returned as its
    input; None otherwise."""
    if record["type"] != "slice":
        return None
    if geometry is not None and record["turn_deg"] < 10.0:
        geometry.on_slice(record)
    if not usable_for_control(record):
        return None
    return ControlInput(record["laid_robot_t"], record["speed_laid_mm_s"],
                        control_area(record, settings.control.own_area),
                        settings.profiler.slice_mm)


def control_area(record: dict, own_area: bool) -> float:
    """The area the controller learns from: beside a neighbour, with `control.own_area`,
    the bead's own (the surface after minus before, capture/surface.py); else the
    profiler's."""
    own = record.get("own_area_mm2")
    return float(own) if own_area and own is not None and own > 0 else float(record["area_mm2"])


class Ahead(NamedTuple):
    """Where the material commanded now will land: the nozzle's position then (mm) and its
    heading (a horizontal unit vector; (0, 0) at a standstill)."""

    x: float
    y: float
    z: float
    heading: tuple[float, float]


def nozzle_ahead(buffer: PoseBuffer, seconds: float) -> Ahead | None:
    """The nozzle `seconds` ahead, from the last 20 ms of poses (None: no pose yet)."""
    latest = buffer.latest()
    if latest is None:
        return None
    t, pos = buffer.samples_after_robot(latest.robot_t - 0.02)
    if len(t) >= 2 and t[-1] > t[0]:
        v = (pos[-1] - pos[0]) / (t[-1] - t[0])
        p = pos[-1] + v * seconds
        n = math.hypot(v[0], v[1])
        heading = (float(v[0] / n), float(v[1] / n)) if n > 1e-6 else (0.0, 0.0)
        return Ahead(float(p[0]), float(p[1]), float(p[2]), heading)
    p = latest.position
    return Ahead(float(p[0]), float(p[1]), float(p[2]), (0.0, 0.0))
