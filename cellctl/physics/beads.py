"""Synthetic bead surfaces with exact ground truth, and how a depth sensor samples them.

Used by the tests, the benchmarks and the demo. Cross-sections follow the usual bead models
(parabolic, cosine, circular cap in WAAM literature; elliptical for surface-tension-rounded
paste; a box for the thesis's test line).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

SHAPES = ("parabolic", "elliptical", "cosine", "box", "cap")


def unit_section(shape: str, u: np.ndarray, cap_height_ratio: float = 0.5) -> np.ndarray:
    """Normalised height (crest 1) at u = x / half-width; zero outside |u| < 1."""
    inside = np.abs(u) < 1.0
    uu = np.where(inside, u, 0.0)
    if shape == "parabolic":
        v = 1.0 - uu * uu
    elif shape == "elliptical":
        v = np.sqrt(1.0 - uu * uu)
    elif shape == "cosine":
        v = np.cos(0.5 * np.pi * uu)
    elif shape == "box":
        v = np.ones_like(uu)
    elif shape == "cap":
        k = cap_height_ratio  # crest height over half-width, 0 < k <= 1
        r = (1.0 + k * k) / (2.0 * k)
        v = (np.sqrt(r * r - uu * uu) - (r - k)) / k
    else:
        raise ValueError(f"unknown shape {shape!r}; allowed: {', '.join(SHAPES)}")
    return np.where(inside, v, 0.0)


@dataclass(frozen=True)
class Bead:
    """One straight bead along y, or at `yaw_deg` to y (its axis x = centre + tan(yaw) y).

    Width and height may vary along the bead (callables of y); width is measured across the
    bead's own axis."""

    shape: str
    width_mm: float | Callable[[np.ndarray], np.ndarray]
    height_mm: float | Callable[[np.ndarray], np.ndarray]
    centre_mm: float | Callable[[np.ndarray], np.ndarray] = 0.0
    yaw_deg: float = 0.0

    def _at(self, value, y: np.ndarray) -> np.ndarray:
        return value(y) if callable(value) else np.full_like(y, float(value))

    def width_at(self, y: np.ndarray) -> np.ndarray:
        return self._at(self.width_mm, y)

    def height_at(self, y: np.ndarray) -> np.ndarray:
        return self._at(self.height_mm, y)

    def centre_at(self, y: np.ndarray) -> np.ndarray:
        return self._at(self.centre_mm, y)

    def surface(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        w, hgt, c = self.width_at(y), self.height_at(y), self.centre_at(y)
        if self.yaw_deg:
            yaw = math.radians(self.yaw_deg)
            x = c + (x - c - math.tan(yaw) * y) * math.cos(yaw)  # distance across the axis
        ratio = np.clip(hgt / np.maximum(w / 2.0, 1e-9), 1e-3, 1.0)
        if self.shape == "cap":
            # a cap's shape follows its aspect; evaluate per point
            u = (x - c) / (w / 2.0)
            inside = np.abs(u) < 1.0
            r = (1.0 + ratio * ratio) / (2.0 * ratio)
            v = (np.sqrt(np.maximum(r * r - u * u, 0.0)) - (r - ratio)) / ratio
            return np.where(inside, hgt * v, 0.0)
        return hgt * unit_section(self.shape, (x - c) / (w / 2.0))

    def area_at(self, y: np.ndarray) -> np.ndarray:
        """Exact cross-section area (mm^2)."""
        w, hgt = self.width_at(y), self.height_at(y)
        factor = {"parabolic": 2.0 / 3.0, "elliptical": math.pi / 4.0, "cosine": 2.0 / math.pi,
                  "box": 1.0}.get(self.shape)
        if factor is None:  # cap: numeric
            u = np.linspace(-1, 1, 4001)
            return np.array([
                np.trapezoid(self.surface(u * wi / 2, np.full_like(u, yi)) , u * wi / 2)
                for wi, yi in zip(np.atleast_1d(w), np.atleast_1d(y), strict=True)
            ])
        return factor * w * hgt


@dataclass(frozen=True)
class Surface:
    """The substrate plus beads (the union of their cross-sections) plus optional groove fill."""

    beads: Sequence[Bead]
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    offset_mm: float = 0.0
    groove_fill_mm: float = 0.0  # material that filled the groove between beads 0 and 1

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height above the (untilted) substrate, without tilt/offset."""
        z = np.zeros_like(x)
        for bead in self.beads:
            z = np.maximum(z, bead.surface(x, y))
        if self.groove_fill_mm > 0 and len(self.beads) >= 2:
            c0, c1 = self.beads[0].centre_at(y), self.beads[1].centre_at(y)
            lo, hi = np.minimum(c0, c1), np.maximum(c0, c1)
            z = np.where((x > lo) & (x < hi), np.maximum(z, self.groove_fill_mm), z)
        return z

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        tx, ty = math.tan(math.radians(self.tilt_x_deg)), math.tan(math.radians(self.tilt_y_deg))
        return self.height(x, y) + tx * x + ty * y + self.offset_mm


@dataclass(frozen=True)
class Sampling:
    """How a depth sensor sees the surface from above: a grid of pitch `spacing_mm`, rotated
    by `yaw_deg` against the bead, at a random sub-pitch phase, with depth noise, missing
    points (holes) and wild points (flying pixels, specular glints)."""

    spacing_mm: float = 0.5
    noise_mm: float = 0.1
    yaw_deg: float = 0.0
    holes: float = 0.0
    outliers: float = 0.0
    outlier_range_mm: tuple[float, float] = (-5.0, 10.0)
    span_mm: float = 15.0
    random_phase: bool = True


def sample(
    surface: Surface, y0: float, y1: float, sampling: Sampling, rng: np.random.Generator
) -> np.ndarray:
    """Points (N, 3) in mm covering |x| <= span and y0 <= y < y1."""
    s = sampling.spacing_mm
    reach = math.hypot(sampling.span_mm, max(abs(y0), abs(y1))) + 2 * s
    n = int(math.ceil(reach / s))
    k = np.arange(-n, n + 1) * s
    gx, gy = np.meshgrid(k, k)
    gx, gy = gx.ravel(), gy.ravel()
    if sampling.random_phase:
        gx = gx + rng.uniform(0, s)
        gy = gy + rng.uniform(0, s)
    yaw = math.radians(sampling.yaw_deg)
    x = gx * math.cos(yaw) - gy * math.sin(yaw)
    y = gx * math.sin(yaw) + gy * math.cos(yaw)
    keep = (np.abs(x) <= sampling.span_mm) & (y >= y0) & (y < y1)
    x, y = x[keep], y[keep]
    z = surface.z(x, y) + rng.normal(0.0, sampling.noise_mm, x.size)
    if sampling.holes > 0:
        present = rng.random(x.size) >= sampling.holes
        x, y, z = x[present], y[present], z[present]
    if sampling.outliers > 0:
        wild = rng.random(x.size) < sampling.outliers
        z = z.copy()
        z[wild] += rng.uniform(*sampling.outlier_range_mm, int(wild.sum()))
    return np.column_stack([x, y, z])
