"""Rounded beads: parabolic, elliptical and cosine cross-sections, 4-11 mm wide, sampled at
0.25-0.5 mm with 0.05-0.15 mm depth noise; each bead is 25 mm long (ten slices) and its width
and height vary along it, so learning the shape along the bead cannot average the size away."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellctl.physics.beads import Bead, Sampling, Surface, sample
from cellctl.profiler import ProfilerParams, profile_slices, tile_slices

SHAPES = ("parabolic", "elliptical", "cosine")
BEAD_MM = 25.0


@dataclass
class Errors:
    width: list[float] = field(default_factory=list)
    height: list[float] = field(default_factory=list)
    centre: list[float] = field(default_factory=list)
    area_rel: list[float] = field(default_factory=list)
    failed: int = 0

    def summary(self) -> dict[str, float]:
        w, h, c, a = (np.asarray(v) for v in (self.width, self.height, self.centre, self.area_rel))

        def rms(v: np.ndarray) -> float:
            return float(np.sqrt(np.mean(v * v))) if v.size else float("nan")

        def mx(v: np.ndarray) -> float:
            return float(np.max(np.abs(v))) if v.size else float("nan")

        return {
            "slices": int(w.size + self.failed), "failed": self.failed,
            "width_rms_mm": rms(w), "width_max_mm": mx(w), "height_rms_mm": rms(h),
            "height_max_mm": mx(h), "centre_rms_mm": rms(c), "centre_max_mm": mx(c),
            "area_rms_pct": 100 * rms(a), "area_p99_pct": 100 * float(np.percentile(np.abs(a), 99)),
            "area_max_pct": 100 * mx(a),
        }


@dataclass(frozen=True)
class Perturbation:
    """The robustness conditions the fit must survive, applied together when `on`."""

    name: str
    outliers: float = 0.0
    holes: float = 0.0
    max_yaw_deg: float = 0.0
    max_tilt_deg: float = 0.0
    max_offset_mm: float = 0.0


CLEAN = Perturbation("clean")
HARSH = Perturbation("1% wild, 5% holes, yaw<=3deg, tilt<=1deg, offset<=0.5mm", outliers=0.01,
                     holes=0.05, max_yaw_deg=3.0, max_tilt_deg=1.0, max_offset_mm=0.5)


def random_bead(shape: str, rng: np.random.Generator) -> tuple[Bead, float, float]:
    """A bead whose width and height drift +/-8 % along its 25 mm; returns it with its
    sampling pitch and noise."""
    w0 = rng.uniform(4.0, 11.0)
    h0 = w0 * rng.uniform(0.3, 0.6)
    c0 = rng.uniform(-1.0, 1.0)
    dw, dh, phase = rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0, 2 * np.pi)

    def width(y: np.ndarray) -> np.ndarray:
        return w0 * (1.0 + dw * np.sin(2 * np.pi * y / BEAD_MM + phase))

    def height(y: np.ndarray) -> np.ndarray:
        return h0 * (1.0 + dh * np.cos(2 * np.pi * y / BEAD_MM + phase))

    return Bead(shape, width, height, c0), float(rng.choice([0.25, 0.5])), rng.uniform(0.05, 0.15)


def yawed(bead: Bead, yaw_deg: float) -> Bead:
    return Bead(bead.shape, bead.width_mm, bead.height_mm, bead.centre_mm, yaw_deg=yaw_deg)


def evaluate_rounded(
    beads_per_shape: int = 30, perturbation: Perturbation = CLEAN, seed: int = 7,
    params: ProfilerParams | None = None,
) -> dict[str, Errors]:
    params = params or ProfilerParams()
    rng = np.random.default_rng(seed)
    out: dict[str, Errors] = {}
    for shape in SHAPES:
        err = Errors()
        for _ in range(beads_per_shape):
            bead, pitch, noise = random_bead(shape, rng)
            p = perturbation
            surface = Surface(
                [bead], tilt_x_deg=rng.uniform(-p.max_tilt_deg, p.max_tilt_deg),
                tilt_y_deg=rng.uniform(-p.max_tilt_deg, p.max_tilt_deg),
                offset_mm=rng.uniform(-p.max_offset_mm, p.max_offset_mm))
            # Yaw two ways: the sampling grid turned against the bead, and the bead's axis
            # turned against the frame's y (a travel direction a little off the real bead).
            grid_yaw = rng.uniform(-p.max_yaw_deg, p.max_yaw_deg)
            bead_yaw = rng.uniform(-p.max_yaw_deg, p.max_yaw_deg)
            bead = yawed(bead, bead_yaw)
            surface = Surface([bead], tilt_x_deg=surface.tilt_x_deg,
                              tilt_y_deg=surface.tilt_y_deg, offset_mm=surface.offset_mm)
            pts = sample(surface, 0.0, BEAD_MM, Sampling(spacing_mm=pitch, noise_mm=noise,
                                                         yaw_deg=grid_yaw, holes=p.holes,
                                                         outliers=p.outliers), rng)
            slices = tile_slices(pts, params.slice_mm)
            for (yc, _), prof in zip(slices, profile_slices(slices, params), strict=True):
                yy = np.array([yc])
                if not prof.ok:
                    err.failed += 1
                    continue
                err.width.append(prof.width_mm - float(bead.width_at(yy)[0]))
                err.height.append(prof.height_mm - float(bead.height_at(yy)[0]))
                # the axis at the slice centre (the bead may run at an angle to y)
                axis_x = float(bead.centre_at(yy)[0]) + np.tan(np.radians(bead.yaw_deg)) * yc
                err.centre.append(prof.centre_mm - axis_x)
                err.area_rel.append(prof.area_mm2 / float(bead.area_at(yy)[0]) - 1.0)
        out[shape] = err
    return out


def format_rounded(results: dict[str, Errors], title: str) -> str:
    lines = [title, f"{'shape':11} {'slices':>6} {'fail':>4} | {'W rms':>6} {'W max':>6} | "
             f"{'H rms':>6} {'H max':>6} | {'C rms':>6} {'C max':>6} | {'A rms%':>6} {'A p99%':>6} "
             f"{'A max%':>6}"]
    allerr = Errors()
    for e in results.values():
        for name in ("width", "height", "centre", "area_rel"):
            getattr(allerr, name).extend(getattr(e, name))
        allerr.failed += e.failed
    for shape, e in [*results.items(), ("all", allerr)]:
        s = e.summary()
        lines.append(
            f"{shape:11} {s['slices']:6d} {s['failed']:4d} | {s['width_rms_mm']:6.3f} "
            f"{s['width_max_mm']:6.3f} | {s['height_rms_mm']:6.3f} {s['height_max_mm']:6.3f} | "
            f"{s['centre_rms_mm']:6.3f} {s['centre_max_mm']:6.3f} | {s['area_rms_pct']:6.2f} "
            f"{s['area_p99_pct']:6.2f} {s['area_max_pct']:6.2f}")
    return "\n".join(lines)
