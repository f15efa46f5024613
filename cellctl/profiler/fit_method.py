"""The `fit` method: robust cross-section above the substrate, bead segmentation, yaw, and a
least-squares fit of the cross-section model."""

from __future__ import annotations

import math

import numpy as np

from cellctl.profiler.axis import axis_slope
from cellctl.profiler.binning import CrossSection, cross_section, rebin
from cellctl.profiler.drop_guard import guarded_weights
from cellctl.profiler.fill import fill_fields
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile, failed
from cellctl.profiler.segment import Segmentation, segment
from cellctl.profiler.shape_fit import ShapeFit, fit_box, fit_rounded, initial_edges, polish_edges
from cellctl.profiler.shapes import BOX, ELLIPTICAL, PARABOLIC, BeadShape
from cellctl.profiler.spacing import MIN_SPACING_MM, point_spacing


def profile_fit(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    params: ProfilerParams,
    *,
    shape: BeadShape | None,
    previous: SliceProfile | None,
    extent: tuple[float, float, float, float],
    expected_centre: float,
    neighbour_hint: float | None,
    y_mm: float,
    substrate_z_mm: float | None = None,
    drop_guard_mm: float = 0.0,
) -> SliceProfile:
    n_points = int(x.size)

    def fail(reason: str) -> SliceProfile:
        return failed(reason, method="fit", n_points=n_points, y_mm=y_mm)

    x_lo, x_hi, y_lo, y_hi = extent
    spacing = point_spacing(n_points, x_hi - x_lo, y_hi - y_lo)
    if not spacing >= MIN_SPACING_MM:
        return fail(f"all points share one x position (point spacing {spacing:.3g} mm; need >= "
                    f"{MIN_SPACING_MM:g} mm): no cross-section to measure")
    bin_width = 0.5 * spacing
    cs = cross_section(x, z, bin_width, substrate_z=substrate_z_mm,
                       noise_floor=params.sensor.noise_mm)
    seg = _segment(cs, params, expected_centre, neighbour_hint)
    if isinstance(seg, str):
        return fail(seg)

    # The bead's own extent, not the fit window: a wild point on the substrate far out would
    # have a long lever arm on a row's centroid.
    slope = axis_slope(x, y, cs.h, cs.keep, left=seg.rough_left, right=seg.rough_right,
                       threshold=seg.threshold, ceiling=1.1 * seg.crest_h,
                       centre=seg.crest_x, bin_width=spacing, sigma=cs.sigma)
    max_slope = math.tan(math.radians(params.max_yaw_deg))
    slope = min(max(slope, -max_slope), max_slope)
    xs = x
    if abs(slope) * (y_hi - y_lo) > 0.25 * bin_width:
        # De-yaw: re-bin the same heights at positions measured across the bead axis.
        xs = x - slope * (y - y_mm)
        cs = rebin(cs, xs, bin_width)
        seg = _segment(cs, params, expected_centre, neighbour_hint)
        if isinstance(seg, str):
            return fail(seg)

    prof = cs.profile
    warm = None
    if previous is not None and previous.ok and previous.left_edge_mm is not None:
        warm = (previous.left_edge_mm, previous.right_edge_mm)
    weights = guarded_weights(cs, xs, drop_guard_mm)  # drop_guard.py: a smeared flank out
    fit, families = _fit_cross_section(prof.x, prof.h, weights, seg, cs.sigma, shape,
                                       4.0 * bin_width, warm)
    if fit is None:
        return fail("the cross-section model did not converge on this slice")
    cos_yaw = 1.0 / math.sqrt(1.0 + slope * slope)
    crest_x, crest_h = fit.crest()
    if not crest_h >= 0.5 * params.min_bead_height_mm:
        # a size of no height is no bead (and a sensor correction would divide by it)
        return fail(f"no bead: the fitted cross-section rises {crest_h:.2f} mm (a bead must "
                    f"rise at least {params.min_bead_height_mm:.2f} mm)")
    quarter = 0.25 * (fit.xr - fit.xl)
    inset = cs.keep & (xs >= fit.xl + quarter) & (xs <= fit.xr - quarter)
    hin = cs.h[inset]
    mean_height = float(hin.sum()) / hin.size if hin.size else crest_h
    return SliceProfile(
        ok=True,
        width_mm=(fit.xr - fit.xl) * cos_yaw,
        height_mm=crest_h,
        mean_height_mm=mean_height,
        centre_mm=0.5 * (fit.xl + fit.xr),
        left_edge_mm=fit.xl,
        right_edge_mm=fit.xr,
        area_mm2=fit.area() * cos_yaw,
        **fill_fields(seg.neighbour, seg.crest_h, params.fill),
        y_mm=y_mm,
        method="fit",
        shape=fit.shape.name,
        yaw_deg=math.degrees(math.atan(slope)),
        residual_mm=fit.rms,
        n_points=n_points,
        extra={
            "shape_q": fit.q,
            "shape_kappa": round(fit.kappa, 4),
            "shape_skew": round(fit.skew, 4),
            "noise_mm": round(cs.sigma, 4),
            "substrate_tilt_deg": round(math.degrees(math.atan(cs.slope)), 3),
            # the crest's z in the slice's frame (substrate line + crest height): with the
            # slice's base height, the bead's absolute top, which layer-to-layer control needs
            "top_z_mm": round(cs.offset + cs.slope * crest_x + crest_h, 4),
            **({"families": families} if families else {}),
        },
        section=(prof.x.copy(), cs.offset + cs.slope * prof.x + prof.h),
    )


def _segment(
    cs: CrossSection, params: ProfilerParams, expected_centre: float, hint: float | None
) -> Segmentation | str:
    return segment(cs.profile, cs.sigma, min_bead_height=params.min_bead_height_mm,
                   expected_centre=expected_centre, neighbour_hint=hint)


def _fit_cross_section(
    X: np.ndarray, H: np.ndarray, W: np.ndarray, seg: Segmentation, sigma: float,
    shape: BeadShape | None, min_width: float, warm: tuple[float, float] | None,
) -> tuple[ShapeFit | None, dict[str, list[float]]]:
    """Best fit, and (when learning) each family's [score, kappa, skew] for the ShapeLearner."""
    m = (X >= seg.window_left) & (X <= seg.window_right)
    X, H, W = X[m], H[m], W[m]
    if X.size < 6:
        return None, {}
    extent = seg.rough_right - seg.rough_left
    bounds = (seg.rough_left - 0.6 * extent - 1.0, seg.rough_right + 0.6 * extent + 1.0)
    if warm is not None:
        # The previous slice's edges are a good start only if they bracket this bead.
        tol = 0.25 * extent + 2.0 * min_width
        if not (abs(warm[0] - seg.rough_left) < tol and abs(warm[1] - seg.rough_right) < tol
                and warm[0] < seg.rough_left + min_width and warm[1] > seg.rough_right - min_width):
            warm = None
    if shape is not None:
        candidates = [(shape, False)]
    else:
        candidates = [(PARABOLIC, True), (ELLIPTICAL, True), (BOX, False)]
    best: ShapeFit | None = None
    best_score = math.inf
    families: dict[str, list[float]] = {}
    for cand, learn in candidates:
        if cand.q == 0.0:
            fit = fit_box(X, H, W, seg.rough_left, seg.rough_right, sigma, 2.0 * min_width / 4.0)
        else:
            if warm is not None:
                xl, xr = warm
            else:
                xl, xr = initial_edges(X, H, W, seg.rough_left, seg.rough_right, seg.threshold,
                                       cand.q, bounds)
            fit = fit_rounded(X, H, W, xl, xr, cand, sigma, learn_shape=learn, bounds=bounds,
                              min_width=min_width)
            if fit is not None and cand.q == 0.5:
                fit = polish_edges(X, H, W, fit, sigma, bounds, learn_shape=learn,
                                   min_width=min_width)
        if fit is None:
            continue
        # Compare models by cost plus half a log-n per parameter (BIC in Huber units), so a
        # five-parameter rounded shape must earn its extra freedom against a four-parameter box.
        score = fit.cost + 0.5 * math.log(max(X.size, 2)) * (5 if learn else 3 + (cand.q == 0.0))
        if learn and cand.q == 1.0:
            # A soft prior on the body: finite-contact-angle beads are parabolic, cosine or
            # shallow caps (|kappa| <= 0.35). A much fuller body with a finite contact angle
            # is what an elliptical bead looks like in noisy, coarse data; it must be earned.
            score += 0.5 * (max(0.0, abs(fit.kappa) - 0.35) / 0.1) ** 2
        if shape is None:
            families[str(cand.q)] = [round(score, 3), round(fit.kappa, 4), round(fit.skew, 4)]
        if best is None or score < best_score:
            best, best_score = fit, score
    return best, families
