"""Fill classification on pairs of parallel beads: gap, proper overlap, crowding.

This bead lies on the bead axis (x = 0); its neighbour, laid before it, lies one pitch to the
side. Each case's truth comes from the noise-free surface by the definition the profiler
uses: the lowest point between the two crests over the lower crest height, under <= 25 % <
normal < 90 % <= over. Crowding piles the surplus material into the groove (a plateau, or a
ridge above the crests when the surplus is large).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import FillParams, ProfilerParams, profile_slice

SCENARIOS = ("gap", "deep-groove", "overlap", "crowding", "ridge")


@dataclass(frozen=True)
class FillCase:
    scenario: str
    truth: str
    ratio: float
    points: np.ndarray
    neighbour_x: float


def true_fill(surface: Surface, c0: float, c1: float, params: FillParams) -> tuple[str, float]:
    x = np.linspace(min(c0, c1), max(c0, c1), 2001)
    y = np.full_like(x, 1.25)
    h = surface.height(x, y)
    lower = min(float(h[0]), float(h[-1]))
    ratio = float(h.min()) / lower
    if ratio <= params.under_max:
        return "under", ratio
    if ratio >= params.over_min:
        return "over", ratio
    return "normal", ratio


def make_case(scenario: str, rng: np.random.Generator, params: FillParams) -> FillCase:
    shape = str(rng.choice(["parabolic", "cosine", "elliptical"]))
    w0 = rng.uniform(5.0, 9.0)
    w1 = w0 * rng.uniform(0.9, 1.1)
    h0, h1 = w0 * rng.uniform(0.3, 0.5), w1 * rng.uniform(0.3, 0.5)
    side = float(rng.choice([-1.0, 1.0]))
    half = 0.5 * (w0 + w1)
    fill = 0.0
    if scenario == "gap":
        pitch = half * rng.uniform(1.05, 1.5)
    elif scenario == "deep-groove":
        pitch = half * rng.uniform(0.93, 0.99)
    elif scenario == "overlap":
        pitch = half * rng.uniform(0.6, 0.8)
    elif scenario == "crowding":
        pitch = half * rng.uniform(0.45, 0.65)
        fill = min(h0, h1) * rng.uniform(0.92, 0.99)
    elif scenario == "ridge":
        pitch = half * rng.uniform(0.45, 0.65)
        fill = max(h0, h1) * rng.uniform(1.0, 1.1)
    else:
        raise ValueError(f"unknown scenario {scenario!r}; allowed: {', '.join(SCENARIOS)}")
    c1 = side * pitch
    surface = Surface([Bead(shape, w0, h0, 0.0), Bead(shape, w1, h1, c1)], groove_fill_mm=fill)
    truth, ratio = true_fill(surface, 0.0, c1, params)
    sampling = Sampling(spacing_mm=float(rng.choice([0.25, 0.5])), noise_mm=rng.uniform(0.05, 0.15))
    pts = sample(surface, 0.0, 2.5, sampling, rng)
    return FillCase(scenario=scenario, truth=truth, ratio=ratio, points=pts, neighbour_x=c1)


def evaluate_fill(cases_per_scenario: int = 200, seed: int = 11, *, hint: bool) -> dict:
    params = ProfilerParams()
    rng = np.random.default_rng(seed)
    confusion: Counter[tuple[str, str]] = Counter()
    per_scenario: dict[str, list[int]] = {}
    for scenario in SCENARIOS:
        hits = []
        for _ in range(cases_per_scenario):
            case = make_case(scenario, rng, params.fill)
            prof = profile_slice(case.points, params,
                                 neighbour_hint_mm=case.neighbour_x if hint else None)
            got = prof.fill if prof.ok else "failed"
            confusion[(case.truth, got)] += 1
            hits.append(int(got == case.truth))
        per_scenario[scenario] = hits
    total = sum(sum(v) for v in per_scenario.values())
    n = sum(len(v) for v in per_scenario.values())
    return {"accuracy": total / n, "cases": n,
            "per_scenario": {k: sum(v) / len(v) for k, v in per_scenario.items()},
            "confusion": dict(confusion)}


def format_fill(result: dict, title: str) -> str:
    lines = [f"{title}: {100 * result['accuracy']:.1f} % of {result['cases']} slices correct"]
    lines += [f"  {k:12} {100 * v:5.1f} %" for k, v in result["per_scenario"].items()]
    wrong = {k: v for k, v in result["confusion"].items() if k[0] != k[1]}
    if wrong:
        lines.append("  confusions (truth -> got): " + ", ".join(
            f"{t}->{g} x{c}" for (t, g), c in sorted(wrong.items())))
    return "\n".join(lines)
