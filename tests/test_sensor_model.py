"""The depth sensor model (cellctl.physics.sensor_model): quantisation, range-squared noise,
shadows beside steps on the documented side, edge blur, dropout, range limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.heightmap_render import HeightMapRenderer
from cellctl.physics.sensor_model import SensorModel, sensor_model_for

W, H = 848, 480
K = d405_intrinsics(W, H)
FB = K[0, 0] * 0.018  # focal length x baseline, px m
EXACT = SensorModel(noise_mm_at_100mm=0.0, edge_blur_px=0.0, dropout=0.0, shadow_side="none")


def flat(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def step(z_left: float, z_right: float, at: int = W // 2) -> np.ndarray:
    d = flat(z_left)
    d[:, at:] = z_right
    return d


def test_quantised_to_the_depth_unit():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.08, 0.45, (H, W)).astype(np.float32)
    out = EXACT.apply(depth, K, rng)
    assert out.dtype == np.uint16 and out.shape == (H, W)
    assert np.abs(out * 1e-4 - depth).max() <= 0.5e-4 + 1e-7  # nearest unit (float32 z * 1e4)
    assert (out == np.rint(depth / np.float32(1e-4))).mean() > 0.999  # (float32 ties aside)
    coarse = dataclasses.replace(EXACT, depth_scale_m=1e-3).apply(depth, K, rng)
    assert np.array_equal(coarse, np.rint(depth * 1e3).astype(np.uint16))


def test_input_untouched_and_nan_or_nonpositive_is_invalid():
    depth = flat(0.12)
    depth[10:20, 10:20] = np.nan
    depth[30, 30] = 0.0
    depth[31, 31] = -0.1
    before = depth.copy()
    out = EXACT.apply(depth, K, np.random.default_rng(0))
    assert np.array_equal(depth, before, equal_nan=True)
    assert (out[10:20, 10:20] == 0).all() and out[30, 30] == 0 and out[31, 31] == 0
    assert (out == 0).sum() == 102 and (out[out > 0] == 1200).all()


@pytest.mark.parametrize("z", [0.06, 0.55, 1.0])
def test_out_of_range_is_invalid(z):
    assert (EXACT.apply(flat(z), K, np.random.default_rng(0)) == 0).all()


def test_in_range_edges():
    depth = flat(0.3)
    depth[:, :10] = 0.0705  # just beyond min range (0.07)
    depth[:, 10:20] = 0.4995  # just within max range (0.5)
    out = EXACT.apply(depth, K, np.random.default_rng(0))
    assert (out > 0).all()


@pytest.mark.parametrize("noise_mm", [0.05, 0.1])
def test_noise_rms_grows_with_range_squared(noise_mm):
    model = dataclasses.replace(EXACT, noise_mm_at_100mm=noise_mm, depth_scale_m=1e-5)
    rng = np.random.default_rng(1)
    rms = {}
    for z in (0.1, 0.25):
        out = model.apply(flat(z), K, rng)
        assert (out > 0).all()
        rms[z] = float(np.std(out * 1e-5 - z))
        expected = noise_mm * 1e-3 * (z / 0.1) ** 2
        quantisation = 1e-5 / np.sqrt(12)
        assert rms[z] == pytest.approx(np.hypot(expected, quantisation), rel=0.03)
    assert rms[0.25] / rms[0.1] == pytest.approx(6.25, rel=0.05)


def test_noise_differs_frame_to_frame_and_repeats_with_the_seed():
    model = dataclasses.replace(EXACT, noise_mm_at_100mm=0.5, depth_scale_m=1e-5)
    a = model.apply(flat(0.2), K, np.random.default_rng(7))
    b = model.apply(flat(0.2), K, np.random.default_rng(8))
    again = model.apply(flat(0.2), K, np.random.default_rng(7))
    assert np.array_equal(a, again)
    assert np.mean(a != b) > 0.9  # another random offset into the bank: other noise


def test_dropout_fraction():
    model = dataclasses.replace(EXACT, dropout=0.05)
    rng = np.random.default_rng(2)
    frames = [model.apply(flat(0.12), K, rng) for _ in range(4)]
    for f in frames:
        assert (f == 0).mean() == pytest.approx(0.05, abs=0.003)
        assert (f[f > 0] == 1200).all()  # holes only: the rest untouched
    overlap = np.mean((frames[0] == 0) & (frames[1] == 0)) / 0.05
    assert overlap < 0.5  # the holes move between frames (independent would be 0.05)
    default = sensor_model_for("d405")
    assert default.dropout == pytest.approx(0.002)


@pytest.mark.parametrize("side", ["left", "right"])
def test_shadow_beside_a_tall_step_on_the_documented_side(side):
    """Near surface on one side of a column, far floor on the other. The second view sits
    on +x for "left": it cannot see the floor just left of a near object's left edge. The
    shadow is f b (1/z_near - 1/z_far) px wide; on the other side of the step, nothing."""
    z_near, z_far = 0.10, 0.15
    model = dataclasses.replace(EXACT, shadow_side=side, fov_band=False)
    rng = np.random.default_rng(0)
    width = FB * (1 / z_near - 1 / z_far)  # 26.8 px
    near_right = step(z_far, z_near) if side == "left" else step(z_near, z_far)
    out = model.apply(near_right, K, rng)
    holes = np.flatnonzero(out[240] == 0)
    if side == "left":  # floor left of the near block at column W/2
        assert holes.max() == W // 2 - 1
    else:  # floor right of the near block, which ends at column W/2 - 1
        assert holes.min() == W // 2
    assert holes.size == pytest.approx(width, abs=1.5)
    assert np.array_equal(holes, np.arange(holes.min(), holes.max() + 1))  # one run
    assert (out == 0).sum() == holes.size * H  # every row alike, nothing else
    mirrored = model.apply(near_right[:, ::-1].copy(), K, rng)  # the other side of the step
    assert (mirrored > 0).all()


def test_invalid_band_where_the_second_view_does_not_reach():
    """D405: the right imager, 18 mm to +x, does not see the left f b / z columns."""
    out = dataclasses.replace(EXACT, shadow_side="left").apply(flat(0.15), K,
                                                               np.random.default_rng(0))
    band = np.flatnonzero(out[100] == 0)
    assert band.size == pytest.approx(FB / 0.15, abs=1.0) and band.min() == 0
    assert np.array_equal(band, np.arange(band.size))
    assert (dataclasses.replace(EXACT, shadow_side="left", fov_band=False)
            .apply(flat(0.15), K, np.random.default_rng(0)) > 0).all()


def test_edge_blur_smears_a_step_and_keeps_holes_holes():
    model = dataclasses.replace(EXACT, edge_blur_px=1.0, depth_scale_m=5e-6)  # to 0.33 m
    depth = step(0.13, 0.12)
    depth[100:110, 100:110] = np.nan
    out = model.apply(depth, K, np.random.default_rng(0)) * 5e-6
    row = out[240]
    assert row[W // 2 - 5] == pytest.approx(0.13, abs=3e-6)  # beyond ~3 sigma: untouched
    assert row[W // 2 + 4] == pytest.approx(0.12, abs=3e-6)
    assert 0.1205 < row[W // 2] < 0.1255 and 0.1245 < row[W // 2 - 1] < 0.1295  # flying pixels
    assert np.all(np.diff(row[W // 2 - 4: W // 2 + 4]) <= 0)  # a monotone ramp
    assert (out[100:110, 100:110] == 0).all()  # holes stay holes ...
    ring = np.concatenate([out[99, 99:111], out[110, 99:111], out[100:110, 99], out[100:110, 110]])
    assert np.abs(ring - 0.13).max() < 3e-6  # ... and do not pull their neighbours to 0


def test_presets_and_refusals():
    d405, sr300 = sensor_model_for("d405"), sensor_model_for("SR300")
    assert d405 == SensorModel()
    assert (d405.depth_scale_m, d405.shadow_baseline_mm, d405.min_range_m, d405.max_range_m) == (
        1e-4, 18.0, 0.07, 0.5)
    assert sr300.depth_scale_m == pytest.approx(0.000125) and sr300.min_range_m == 0.2
    assert sr300.max_range_m == 1.5 and not sr300.fov_band
    for bad in (dict(shadow_side="up"), dict(dropout=1.0), dict(depth_scale_m=0.0)):
        with pytest.raises(ValueError):
            SensorModel(**bad)
    with pytest.raises(ValueError, match="unknown sensor"):
        sensor_model_for("kinect")


def test_on_a_rendered_bead_patch():
    """The whole chain: a 6 x 2 mm bead seen from 0.12 m; valid depth sits on the exact
    depth within the noise, the shadows hug the beads' left flanks, the band is the left."""
    hm = HeightMap.empty((-130.0, 130.0), (-75.0, 75.0), 0.2)
    for x in (-5.5, 0.0, 5.5):
        deposit_bead(hm, np.array([[x, -40.0], [x, 40.0]]), 0.0, 80.0, 0.0, 6.0, 2.0)
    T = camera_looking_down(0.122)
    exact = HeightMapRenderer(K, W, H).render(hm, T)
    model = sensor_model_for("d405")
    out = model.apply(exact, K, np.random.default_rng(3))
    ok = out > 0
    band = FB / 0.122
    assert not ok[:, : int(band) - 1].any() and ok[:, int(band) + 2:].mean() > 0.99
    err = out[ok] * 1e-4 - exact[ok]
    assert np.abs(np.median(err)) < 2e-5 and np.percentile(np.abs(err), 99) < 3e-4
