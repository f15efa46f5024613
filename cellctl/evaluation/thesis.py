"""Reproduce the thesis's Appendix A and put our errors beside its figures."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources

import numpy as np

from cellctl.profiler import ProfilerParams, profile_slice, profile_slices
from cellctl.sim.thesis_cases import thesis_slices


@dataclass(frozen=True)
class TableResult:
    table: str
    case: str
    spacing_mm: float
    noisy: bool
    thesis_width_err_mm: float  # mean |est - real| of the thesis's own rows
    thesis_width_err_pct: float
    gradient_width_err_mm: float  # our faithful reimplementation of its algorithm
    fit_width_err_mm: float
    fit_width_max_err_mm: float
    fit_height_err_mm: float
    fit_centre_err_mm: float
    repeats: int

    @property
    def ratio(self) -> float:
        """fit error over the thesis's error (lower is better; inf when the thesis was exact)."""
        if self.thesis_width_err_mm == 0:
            return 0.0 if self.fit_width_err_mm < 1e-6 else float("inf")
        return self.fit_width_err_mm / self.thesis_width_err_mm


def load_thesis_tables() -> dict:
    text = resources.files("cellctl.reference").joinpath("thesis_appendix_a.json").read_text()
    return json.loads(text)["tables"]


def evaluate_tables(repeats: int = 20, seed: int = 2018) -> list[TableResult]:
    rng = np.random.default_rng(seed)
    fit_params = ProfilerParams()
    results = []
    for name, table in load_thesis_tables().items():
        rows = table["rows"]
        thesis_err = float(np.mean([abs(r["est_width_mm"] - r["real_width_mm"]) for r in rows]))
        thesis_pct = float(np.mean([abs(r["width_error_pct"]) for r in rows]))
        kernel = "sobel" if table["kernel"] == "both" else table["kernel"]
        grad_err, fit_w, fit_h, fit_c = [], [], [], []
        reps = repeats if table["noisy"] else 1
        for _ in range(reps):
            slices = thesis_slices(table["case"], table["spacing_mm"], table["noisy"], rng)
            profiles = profile_slices([(s.y_mm, s.points) for s in slices], fit_params)
            for s, p in zip(slices, profiles, strict=True):
                if not p.ok:
                    fit_w.append(s.true_width_mm)  # a miss counts as the whole width
                    continue
                fit_w.append(abs(p.width_mm - s.true_width_mm))
                fit_h.append(abs(p.height_mm - s.true_height_mm))
                fit_c.append(abs(p.centre_mm - s.true_centre_mm))
            for gaussian in (False, True):
                gp = fit_params.model_copy(update={
                    "method": "gradient",
                    "gradient": fit_params.gradient.model_copy(
                        update={"kernel": kernel, "gaussian": gaussian}),
                })
                for s in slices:
                    p = profile_slice(s.points, gp, y_mm=s.y_mm)
                    grad_err.append(abs(p.width_mm - s.true_width_mm) if p.ok else s.true_width_mm)
        results.append(TableResult(
            table=name, case=table["case"], spacing_mm=table["spacing_mm"], noisy=table["noisy"],
            thesis_width_err_mm=thesis_err, thesis_width_err_pct=thesis_pct,
            gradient_width_err_mm=float(np.mean(grad_err)), fit_width_err_mm=float(np.mean(fit_w)),
            fit_width_max_err_mm=float(np.max(fit_w)),
            fit_height_err_mm=float(np.mean(fit_h)) if fit_h else float("nan"),
            fit_centre_err_mm=float(np.mean(fit_c)) if fit_c else float("nan"), repeats=reps,
        ))
    return results


def format_table(results: list[TableResult]) -> str:
    head = (f"{'table':6} {'case':9} {'pitch':>5} {'noise':>5} | {'thesis':>7} {'thesis%':>7} | "
            f"{'gradient':>8} | {'fit':>6} {'fit max':>7} {'fit/thesis':>10} | {'height':>6} {'centre':>6}")
    lines = ["Mean |width error| per table, mm (thesis: its own reported rows; gradient: our",
             "reimplementation of its algorithm on regenerated data; fit: cellctl's default).",
             head, "-" * len(head)]
    for r in results:
        ratio = "exact" if r.thesis_width_err_mm == 0 and r.fit_width_err_mm < 1e-6 else (
            "inf" if r.ratio == float("inf") else f"{r.ratio:.2f}")
        lines.append(
            f"{r.table:6} {r.case:9} {r.spacing_mm:5.2f} {('0.1' if r.noisy else '-'):>5} | "
            f"{r.thesis_width_err_mm:7.3f} {r.thesis_width_err_pct:6.2f}% | "
            f"{r.gradient_width_err_mm:8.3f} | {r.fit_width_err_mm:6.3f} {r.fit_width_max_err_mm:7.3f} "
            f"{ratio:>10} | {r.fit_height_err_mm:6.3f} {r.fit_centre_err_mm:6.3f}")
    return "\n".join(lines)
