"""The report's figures, one function each, drawn with matplotlib's object API.

Why `Figure` + the Agg canvas and never pyplot: no display on the cell PC, no global figure
registry to leak from a long-lived daemon, and nothing shared between two reports drawn at
once. Every function takes the run's arrays and returns a Figure; `save` writes the PNG.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PathCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from cellctl.report.data import RunData, Slices
from cellctl.report.summary import fill_counts

DPI = 100
WIDTH_COLOUR, HEIGHT_COLOUR, FLOW_COLOUR = "tab:blue", "tab:orange", "tab:green"
FAILED_COLOUR, GAP_COLOUR, CORRECTION_COLOUR = "tab:red", "0.6", "tab:purple"
SEVERITY_COLOURS = {"info": "tab:blue", "warning": "orange", "error": "red",
                    "critical": "darkred"}
FILL_COLOURS = {"under": "#4575b4", "normal": "#1a9850", "over": "#d73027",
                "single": "#b8b8b8", "unknown": "#eeeeee", "failed": "black"}
BEADS_PER_FIGURE = 12
LAID_LW, LAID_ALPHA = 4.0, 0.3  # the laid truth: a broad pale band behind the measured dots


def save(fig: Figure, path: Path) -> Path:
    """Write the PNG and drop the figure's artists (there is no pyplot to close)."""
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    fig.clear()
    return path


def _figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def flow_unit(data: RunData) -> str:
    """The actuator's unit from the settings the run was made with ('' if unknown)."""
    try:
        return str(json.loads(data.run.get("settings") or "{}")["actuator"]["unit"])
    except (ValueError, KeyError, TypeError):
        return ""


def _grid(n: int, max_cols: int) -> tuple[int, int]:
    cols = max(1, min(n, max_cols))
    return math.ceil(n / cols), cols


def _robust_limit(values: np.ndarray, floor: float = 0.05) -> float:
    """A colour range centred on 0 from the 80th percentile of |value|: the bead starts and
    ends (a few slices per bead, often 2 mm off) then saturate instead of washing out the
    errors along the beads."""
    v = np.abs(values[np.isfinite(values)])
    return max(float(np.percentile(v, 80)) if v.size else 0.0, floor)


def _symmetric_limit(values: np.ndarray, floor: float = 0.05) -> float:
    """A colour or axis range centred on 0 that holds every finite value."""
    v = np.abs(values[np.isfinite(values)])
    return max(float(v.max()) if v.size else 0.0, floor)


# --- 1. along each bead --------------------------------------------------------------------

def bead_profile_figures(data: RunData, layer: int) -> list[Figure]:
    """A layer's beads as small multiples, at most BEADS_PER_FIGURE to a figure."""
    ids = data.bead_ids(layer)
    chunks = [ids[i:i + BEADS_PER_FIGURE] for i in range(0, len(ids), BEADS_PER_FIGURE)]
    return [_bead_profiles(data, layer, chunk, page, len(chunks))
            for page, chunk in enumerate(chunks, 1)]


def _bead_profiles(data: RunData, layer: int, bead_ids: list[int], page: int,
                   pages: int) -> Figure:
    rows, cols = _grid(len(bead_ids), 3)
    fig = _figure(max(4.2 * cols, 8.0), 2.7 * rows + 1.0)  # room for the legend
    axes = fig.subplots(rows, cols, squeeze=False, sharey=True)
    unit = flow_unit(data)
    twins = []
    for ax, bead_id in zip(axes.flat, bead_ids, strict=False):
        twins.append(_bead_axes(ax, data, bead_id, unit))
    for ax in axes.flat[len(bead_ids):]:
        ax.set_visible(False)
    _share_twin_limits(twins)
    axes[0, 0].set_ylim(0, _profile_top(data, bead_ids))  # sharey: one call sets them all
    for ax in axes[:, 0]:
        ax.set_ylabel("width, height (mm)")
    for ax in axes[-1, :]:
        ax.set_xlabel("s along the bead (mm)")
    part = f" ({page}/{pages})" if pages > 1 else ""
    fig.suptitle(f"Run {data.run_id}, layer {layer}: width and height along each bead{part}")
    laid = any(b in data.laid for b in bead_ids)
    fig.legend(handles=_bead_legend(unit, laid), loc="outside lower center", ncols=3,
               fontsize=8, frameon=False)
    return fig


def _bead_axes(ax: Axes, data: RunData, bead_id: int, unit: str) -> Axes:
    """One bead: measured width/height (lines broken at failed slices) against the target,
    gaps shaded, failed slices as red crosses on the floor, the flow command on a twin axis;
    in a simulated run what the process laid, as pale bands under the measurement."""
    s = data.slices.where(data.slices["bead_id"] == bead_id)
    s = s.where(np.argsort(s["s_mm"], kind="stable"))
    bead = data.bead(bead_id) or {}
    for lo, hi in _gap_spans(data, bead_id, s):
        ax.axvspan(lo, hi, color=GAP_COLOUR, alpha=0.3, lw=0)
    laid = data.laid.get(bead_id)
    if laid is not None:  # a simulated run: what the process laid, under the measurement
        ax.plot(laid["s_mm"], laid["width_mm"], "-", color=WIDTH_COLOUR, lw=LAID_LW,
                alpha=LAID_ALPHA, solid_capstyle="butt", gid="laid-width")
        ax.plot(laid["s_mm"], laid["height_mm"], "-", color=HEIGHT_COLOUR, lw=LAID_LW,
                alpha=LAID_ALPHA, solid_capstyle="butt", gid="laid-height")
    ax.plot(s["s_mm"], s["width_mm"], ".-", color=WIDTH_COLOUR, lw=1.2, ms=3)
    ax.plot(s["s_mm"], s["height_mm"], ".-", color=HEIGHT_COLOUR, lw=1.2, ms=3)
    for key, colour in (("target_width_mm", WIDTH_COLOUR), ("target_height_mm", HEIGHT_COLOUR)):
        if bead.get(key) is not None:
            ax.axhline(bead[key], color=colour, ls="--", lw=1, alpha=0.8)
    failed = ~s.ok
    if failed.any():  # an empty unclipped line has no extent and breaks the layout
        ax.plot(s["s_mm"][failed], np.zeros(int(failed.sum())), "x", color=FAILED_COLOUR,
                ms=6, mew=1.5, clip_on=False)
    ax.grid(alpha=0.3)
    target = (f"target {bead['target_width_mm']:g} × {bead['target_height_mm']:g} mm"
              if bead.get("target_width_mm") is not None
              and bead.get("target_height_mm") is not None else "no target")
    ax.set_title(f"bead {bead_id}: {target}", fontsize=9)
    twin = ax.twinx()
    if np.isfinite(s["flow_cmd"]).any():
        # a slice's flow_cmd is the setpoint when it was measured, with the nozzle behind_mm
        # further on: drawn there, the flow lines up with the material it laid (a dead time
        # and the valve's lag later)
        at = s["s_mm"] + np.nan_to_num(s["behind_mm"], nan=0.0)
        twin.plot(at, s["flow_cmd"], color=FLOW_COLOUR, lw=1, drawstyle="steps-post")
    twin.set_ylabel(f"flow command ({unit})" if unit else "flow command", fontsize=8,
                    color=FLOW_COLOUR)
    twin.tick_params(axis="y", labelsize=7, colors=FLOW_COLOUR)
    return twin


def _profile_top(data: RunData, bead_ids: list[int]) -> float:
    """Room above every width, height and target on the page (bead-end blobs included:
    the operator should see them)."""
    s = data.slices.where(np.isin(data.slices["bead_id"], bead_ids))
    laid = [data.laid[b][k] for b in bead_ids if b in data.laid
            for k in ("width_mm", "height_mm")]
    values = np.concatenate([s["width_mm"], s["height_mm"], s["target_width_mm"],
                             s["target_height_mm"], *laid])
    values = values[np.isfinite(values)]
    return 1.08 * float(values.max()) if values.size and values.max() > 0 else 1.0


def _share_twin_limits(twins: list[Axes]) -> None:
    """One flow scale for every bead on the page, so a step between beads reads as one."""
    lims = [t.get_ylim() for t in twins if t.lines]
    if lims:
        lo, hi = min(a for a, _ in lims), max(b for _, b in lims)
        pad = 0.05 * (hi - lo or 1.0)
        for t in twins:
            t.set_ylim(lo - pad, hi + pad)


def _gap_spans(data: RunData, bead_id: int, s: Slices) -> list[tuple[float, float]]:
    """The bead's gaps in s, widened by half a slice spacing each side (a one-mark gap has
    s_from == s_to and would be invisible)."""
    steps = np.diff(np.unique(s["s_mm"]))
    half = float(np.median(steps)) / 2 if steps.size else 1.25
    return [(g["s_from_mm"] - half, g["s_to_mm"] + half) for g in data.gaps
            if g["bead_id"] == bead_id and g["s_from_mm"] is not None
            and g["s_to_mm"] is not None]


def _bead_legend(unit: str, laid: bool = False) -> list[Artist]:
    flow = f"flow command ({unit}, right axis)" if unit else "flow command (right axis)"
    truth = [Line2D([], [], color=WIDTH_COLOUR, lw=LAID_LW, alpha=LAID_ALPHA,
                    label="laid width (the simulation's truth)"),
             Line2D([], [], color=HEIGHT_COLOUR, lw=LAID_LW, alpha=LAID_ALPHA,
                    label="laid height (the simulation's truth)")] if laid else []
    return [Line2D([], [], color=WIDTH_COLOUR, marker=".", label="width (measured)"),
            Line2D([], [], color=HEIGHT_COLOUR, marker=".", label="height (measured)"),
            *truth,
            Line2D([], [], color="0.3", ls="--", label="target (dashed, same colour)"),
            Line2D([], [], color=FLOW_COLOUR, label=flow),
            Line2D([], [], color=FAILED_COLOUR, marker="x", ls="", label="failed slice"),
            Patch(color=GAP_COLOUR, alpha=0.3, label="gap (not measured)")]


# --- 2. layer map ---------------------------------------------------------------------------

def layer_map_figure(data: RunData) -> Figure:
    """Where on each layer the bead was too wide (red) or too narrow (blue)."""
    layers = data.layers
    rows, cols = _grid(len(layers), 3)
    limits = _xy_limits(data.slices)
    aspect = 1.0 if limits is None else float(np.clip(
        (limits[0][1] - limits[0][0]) / (limits[1][1] - limits[1][0]), 0.5, 2.5))
    fig = _figure(max(3.6 * aspect * cols + 2.0, 7.0), 3.6 * rows + 1.1)
    axes = fig.subplots(rows, cols, squeeze=False)
    err = data.slices.width_error
    lim = _robust_limit(err)
    norm = Normalize(-lim, lim)
    mappable = None
    for ax, layer in zip(axes.flat, layers, strict=False):
        mappable = _layer_axes(ax, data, layer, norm) or mappable
        if limits is not None:  # one scale on every layer, so they compare by eye
            ax.set_xlim(*limits[0])
            ax.set_ylim(*limits[1])
    for ax in axes.flat[len(layers):]:
        ax.set_visible(False)
    if mappable is not None:
        fig.colorbar(mappable, ax=axes, shrink=0.8, extend="both",
                     label="width − target (mm): red too wide, blue too narrow")
    fig.suptitle(f"Run {data.run_id}: width error on each layer\n"
                 f"numbers: beads, at their start; × failed slice; colours saturate beyond ±{lim:.2f} mm",
                 fontsize=10)
    return fig


def _xy_limits(s: Slices) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The run's footprint with a margin, square enough to leave room for bead labels."""
    x, y = s["x_mm"], s["y_mm"]
    finite = np.isfinite(x) & np.isfinite(y)
    if not finite.any():
        return None
    x, y = x[finite], y[finite]
    span = max(float(np.ptp(x)), float(np.ptp(y)), 10.0)
    pad = 0.08 * span
    return ((float(x.min()) - pad, float(x.max()) + pad),
            (float(y.min()) - pad, float(y.max()) + pad))


def _layer_axes(ax: Axes, data: RunData, layer: int,
                norm: Normalize) -> PathCollection | None:
    s = data.slices.where(data.slices["layer"] == layer)
    ok = s.ok & np.isfinite(s.width_error)
    failed = ~s.ok
    ax.scatter(s["x_mm"][failed], s["y_mm"][failed], marker="x", c="0.4", s=14, lw=1)
    sc = ax.scatter(s["x_mm"][ok], s["y_mm"][ok], c=s.width_error[ok], cmap="RdBu_r",
                    norm=norm, s=22, edgecolors="0.3", linewidths=0.3)
    for bead_id in data.bead_ids(layer):
        b = s.where(s["bead_id"] == bead_id)
        finite = np.isfinite(b["x_mm"]) & np.isfinite(b["y_mm"])
        if finite.any():
            i = int(np.argmin(np.where(finite, b["s_mm"], np.inf)))
            ax.annotate(str(bead_id), (b["x_mm"][i], b["y_mm"][i]), fontsize=7, color="0.25",
                        xytext=(-4, -4), textcoords="offset points", ha="right", va="top")
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"layer {layer}", fontsize=9)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.grid(alpha=0.3)
    return sc if ok.any() else None


# --- 3. fill states -------------------------------------------------------------------------

def fill_figure(data: RunData) -> Figure:
    """Per bead, how many slices were under, normal or over filled (stacked bars)."""
    beads = [(layer, b) for layer in data.layers for b in data.bead_ids(layer)]
    counts = [fill_counts(data, b) for _, b in beads]
    states = [k for k in FILL_COLOURS if any(c.get(k) for c in counts)]
    states += sorted({k for c in counts for k in c} - set(states))
    fig = _figure(min(max(6.0, 0.45 * len(beads) + 2.5), 22.0), 4.0)
    ax = fig.subplots()
    x = np.arange(len(beads))
    bottom = np.zeros(len(beads))
    for state in states:
        n = np.array([c.get(state, 0) for c in counts], dtype=float)
        ax.bar(x, n, bottom=bottom, color=FILL_COLOURS.get(state, "0.8"), label=state,
               edgecolor="0.3", linewidth=0.4)
        bottom += n
    for i in range(1, len(beads)):
        if beads[i][0] != beads[i - 1][0]:
            ax.axvline(i - 0.5, color="0.3", lw=1, ls=":")
    ax.set_xticks(x, [f"L{layer}\nb{b}" for layer, b in beads], fontsize=8)
    ax.set_xlim(-0.6, len(beads) - 0.4)
    ax.set_xlabel("layer / bead")
    ax.set_ylabel("slices")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"Run {data.run_id}: fill state of each bead's slices")
    fig.legend(loc="outside right upper", fontsize=8, title="fill", title_fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return fig


# --- 4. timeline ----------------------------------------------------------------------------

def timeline_figure(data: RunData) -> Figure:
    """Faults (severity colour) and flow corrections on the run's clock, over each bead's
    width error, so a fault can be matched with what the bead did at that moment."""
    fig = _figure(12.0, 4.2)
    ax = fig.subplots()
    origin = data.origin
    s = data.slices
    err = s.width_error
    for bead_id in np.unique(s["bead_id"]):
        b = s["bead_id"] == bead_id
        ax.plot(s["t"][b] - origin, err[b], ".-", color=WIDTH_COLOUR, lw=0.8, ms=2, alpha=0.7)
    ax.axhline(0, color="0.3", lw=0.8)
    lim = _symmetric_limit(err, floor=0.25) * 1.15
    ax.set_ylim(-lim, lim)
    _layer_marks(ax, data, origin)
    handles = [Line2D([], [], color=WIDTH_COLOUR, marker=".", label="width − target")]
    handles += _fault_marks(ax, data, origin)
    handles += _correction_marks(ax, data, origin)
    clock = "run start" if data.mono_offset_s is not None else "first slice"
    ax.set_xlabel(f"time since {clock} (s)")
    ax.set_ylabel("width − target (mm)")
    ax.set_title(f"Run {data.run_id}: faults and corrections on the timeline")
    ax.grid(alpha=0.3)
    fig.legend(handles=handles, loc="outside right upper", fontsize=8)
    return fig


def _layer_marks(ax: Axes, data: RunData, origin: float) -> None:
    for layer in data.layers:
        starts = [b["t_start"] for b in data.beads if b["layer"] == layer
                  and b["t_start"] is not None]
        if starts:
            t = min(starts) - origin
            ax.axvline(t, color="0.5", lw=0.8, ls=":")
            ax.annotate(f"layer {layer}", (t, 0.02), xycoords=("data", "axes fraction"),
                        xytext=(3, 0), textcoords="offset points", fontsize=7, color="0.4")


def _fault_marks(ax: Axes, data: RunData, origin: float) -> list[Artist]:
    """A line and a marker at the top per fault; its code beside it while they are few."""
    label = len(data.faults) <= 20
    for f in data.faults:
        colour = SEVERITY_COLOURS.get(f["severity"], "black")
        t = f["t"] - origin
        ax.axvline(t, color=colour, lw=1, alpha=0.6)
        ax.plot([t], [0.97], "v", color=colour, ms=8, transform=ax.get_xaxis_transform(),
                clip_on=False)
        if label:
            ax.annotate(f["code"], (t, 0.93), xycoords=("data", "axes fraction"),
                        xytext=(-3, 0), textcoords="offset points", rotation=90, ha="right",
                        va="top", fontsize=7, color=colour)
    present = [sev for sev in SEVERITY_COLOURS if any(f["severity"] == sev for f in data.faults)]
    return [Line2D([], [], color=SEVERITY_COLOURS[sev], marker="v", ls="",
                   label=f"fault: {sev}") for sev in present]


def _correction_marks(ax: Axes, data: RunData, origin: float) -> list[Artist]:
    if not data.corrections:
        return []
    t = np.array([c["t"] for c in data.corrections]) - origin
    ax.plot(t, np.full(t.shape, 0.0), "|", color=CORRECTION_COLOUR, ms=8, alpha=0.6,
            transform=ax.get_xaxis_transform(), clip_on=False)
    return [Line2D([], [], color=CORRECTION_COLOUR, marker="|", ls="", ms=8,
                   label=f"flow correction ({len(t)})")]
