"""The report's HTML page: one self-contained file beside its PNGs.

Why plain string building: the page is a few tables and images, no template engine is worth
a dependency; every text from the database goes through html.escape (a fault detail can hold
anything the robot sent).
"""

from __future__ import annotations

import html
import math
import time
from collections import Counter

from cellctl.report.data import RunData
from cellctl.report.summary import LaidSummary, LayerSummary, fault_counts, laid_summaries, layer_summaries

STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1300px; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f0f0f0; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.3em 0 1em; }
.sev-warning { color: #b36b00; } .sev-error, .sev-critical { color: #c00; font-weight: bold; }
.empty { font-size: 1.2em; color: #a00; }
"""


def esc(value: object) -> str:
    return html.escape("" if value is None else str(value))


def mm(value: float) -> str:
    """A length in mm for a table cell, 3 decimals; a dash for 'not measured'."""
    return "—" if value is None or math.isnan(value) else f"{value:.3f}"


def wall_time(t: float | None, with_date: bool = True) -> str:
    if t is None:
        return "—"
    fmt = "%Y-%m-%d %H:%M:%S" if with_date else "%H:%M:%S"
    return time.strftime(fmt, time.localtime(t)) + f".{int((t % 1) * 10)}"


def render(data: RunData, images: list[tuple[str, str]]) -> str:
    """The page: `images` are (relative path, caption) in the order shown."""
    run = data.run
    title = f"Run {data.run_id} — {run['cell']}"
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
             f"<title>cellctl report: {esc(title)}</title><style>{STYLE}</style></head><body>",
             f"<h1>cellctl report: {esc(title)}</h1>",
             _run_table(data), _counts(data)]
    if len(data.slices) == 0:
        parts.append("<p class=\"empty\">This run has no slices: nothing was measured.</p>")
    else:
        parts.append(_layer_table(layer_summaries(data)))
        if data.laid:
            parts.append(_laid_table(laid_summaries(data)))
    parts.append(_images(images))
    parts.append(_fault_table(data))
    parts.append(f"<p><small>Read from {esc(data.path)}. Times are local "
                 f"({esc(time.strftime('%Z'))}). How to read this page: docs/report.md."
                 f"</small></p></body></html>\n")
    return "\n".join(parts)


def _run_table(data: RunData) -> str:
    run = data.run
    ended = run.get("ended")
    duration = f"{ended - run['started']:.1f} s" if ended is not None else "—"
    rows = [("run", data.run_id), ("cell", run["cell"]), ("state", run["state"]),
            ("started", wall_time(run["started"])), ("ended", wall_time(ended)),
            ("duration", duration), ("note", run.get("note") or "")]
    if data.mono_offset_s is None:
        rows.append(("clock", "no wall-clock offset stored (an old run): times are from "
                              "the first slice"))
    return _kv_table(rows)


def _counts(data: RunData) -> str:
    s = data.slices
    ok = int(s.ok.sum())
    pct = f" ({100 * ok / len(s):.1f} %)" if len(s) else ""
    # a reason's first clause ("no bead: the surface is flat within 0.06 mm ...") groups it
    failed = Counter((r or "no reason").split(":")[0]
                     for r, good in zip(s["reason"], s.ok, strict=True) if not good)
    gaps = Counter(g["reason"] for g in data.gaps)
    marks = sum(_gap_marks(g) for g in data.gaps)
    faults = fault_counts(data)
    rows = [("slices", len(s)), ("ok", f"{ok}{pct}"),
            ("failed", _listing(failed) or "0"),
            ("gaps", f"{len(data.gaps)}" + (f" ({marks} marks not measured): "
                                            f"{_listing(gaps)}" if gaps else "")),
            ("faults", f"{len(data.faults)}" + (": " + ", ".join(
                f"{code} × {n}" + (f" (+{folded} repeats)" if folded else "")
                for code, (n, folded) in faults.items()) if faults else "")),
            ("flow corrections", len(data.corrections)),
            ("beads", len(data.beads))]
    if data.laid:  # a simulated run
        points = sum(len(v["s_mm"]) for v in data.laid.values())
        beads = f"{len(data.laid)} bead" + ("s" if len(data.laid) != 1 else "")
        rows.append(("laid", f"{beads}, {points} points: what the simulated process laid "
                             f"(the pale bands along each bead)"))
    return "<h2>Counts</h2>" + _kv_table(rows)


def _gap_marks(gap: dict) -> int:
    first, last = gap.get("first_idx"), gap.get("last_idx")
    return 1 if first is None or last is None else int(last) - int(first) + 1


def _listing(counts: Counter) -> str:
    return ", ".join(f"{k} × {n}" for k, n in counts.most_common())


def _kv_table(rows: list[tuple[str, object]]) -> str:
    body = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _layer_table(layers: list[LayerSummary]) -> str:
    head = ("<tr><th>layer</th><th>beads</th><th>slices</th><th>ok</th><th>gaps</th>"
            "<th>width RMS error (mm)</th><th>width max |error| (mm)</th>"
            "<th>height RMS error (mm)</th><th>height max |error| (mm)</th></tr>")
    body = "".join(
        f"<tr data-layer=\"{x.layer}\"><td class=\"num\">{x.layer}</td>"
        f"<td class=\"num\">{x.beads}</td><td class=\"num\">{x.slices}</td>"
        f"<td class=\"num\">{x.ok}</td><td class=\"num\">{x.gaps}</td>"
        f"<td class=\"num width-rms\">{mm(x.width_rms_mm)}</td>"
        f"<td class=\"num width-max\">{mm(x.width_max_abs_mm)}</td>"
        f"<td class=\"num height-rms\">{mm(x.height_rms_mm)}</td>"
        f"<td class=\"num height-max\">{mm(x.height_max_abs_mm)}</td></tr>" for x in layers)
    return ("<h2>Per layer, measured against the bead targets</h2>"
            "<p>Every measured slice counts (bead starts included); failed slices do not.</p>"
            f"<table id=\"layers\">{head}{body}</table>")


def _laid_table(layers: list[LaidSummary]) -> str:
    head = ("<tr><th>layer</th><th>slices</th><th>width mean (mm)</th><th>width RMS (mm)</th>"
            "<th>height mean (mm)</th><th>height RMS (mm)</th></tr>")
    body = "".join(
        f"<tr data-laid-layer=\"{x.layer}\"><td class=\"num\">{x.layer}</td>"
        f"<td class=\"num\">{x.slices}</td>"
        f"<td class=\"num width-mean\">{mm(x.width_mean_mm)}</td>"
        f"<td class=\"num width-rms\">{mm(x.width_rms_mm)}</td>"
        f"<td class=\"num height-mean\">{mm(x.height_mean_mm)}</td>"
        f"<td class=\"num height-rms\">{mm(x.height_rms_mm)}</td></tr>" for x in layers)
    return ("<h2>Per layer, measured against what was laid (simulated run)</h2>"
            "<p>Each measured slice minus what the process laid at its arc length, a bead "
            "width in from each end: the measurement's own error.</p>"
            f"<table id=\"laid\">{head}{body}</table>")


def _images(images: list[tuple[str, str]]) -> str:
    return "".join(f"<h2>{esc(caption)}</h2><img src=\"{esc(src)}\" alt=\"{esc(caption)}\">"
                   for src, caption in images)


def _fault_table(data: RunData) -> str:
    if not data.faults:
        return "<h2>Faults</h2><p>No faults.</p>"
    origin = data.origin
    head = ("<tr><th>time</th><th>+s</th><th>code</th><th>severity</th><th>message</th>"
            "<th>detail</th><th>action</th><th>repeats</th></tr>")
    body = "".join(
        f"<tr class=\"sev-{esc(f['severity'])}\"><td>{wall_time(data.wall(f['t']), False)}</td>"
        f"<td class=\"num\">{f['t'] - origin:.1f}</td><td>{esc(f['code'])}</td>"
        f"<td>{esc(f['severity'])}</td><td>{esc(f['message'])}</td><td>{esc(f['detail'])}</td>"
        f"<td>{esc(f['action'])}</td><td class=\"num\">{int(f['repeats'] or 0)}</td></tr>"
        for f in data.faults)
    return f"<h2>Faults</h2><table id=\"faults\">{head}{body}</table>"

