"""Substrate plane calibration on analytic depth frames of a tilted, raised substrate.

The frames are built here from first principles (a pinhole ray hits a known plane), so the
test does not trust the deprojection it exercises.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cellctl.calibration import fit_substrate_plane, levelling_transform, rotation_to_z
from cellctl.cli import main
from cellctl.config import load_settings
from cellctl.inputs import load_frame
from cellctl.profiler.frame import deproject

WIDTH, HEIGHT = 848, 480
HFOV_DEG = 87.0
CAMERA_HEIGHT_M = 0.15
TILT_DEG = 2.0
TILT_AXIS_DEG = 30.0  # direction in xy of the axis the substrate is tilted about
RAISE_M = 0.003
NOISE_M = 0.0001


def intrinsics(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    fx = (width / 2) / np.tan(np.radians(HFOV_DEG / 2))
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])


def camera_pose() -> np.ndarray:
    """Camera above the world origin looking straight down (camera z = world -z)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, CAMERA_HEIGHT_M]
    return T


def true_plane() -> tuple[np.ndarray, float]:
    """Unit normal and d of the real substrate: tilted and raised against what T claims."""
    axis = np.array([np.cos(np.radians(TILT_AXIS_DEG)), np.sin(np.radians(TILT_AXIS_DEG)), 0.0])
    t = np.radians(TILT_DEG)
    normal = np.array([0.0, 0.0, 1.0]) * np.cos(t) + np.cross(axis, [0.0, 0.0, 1.0]) * np.sin(t)
    return normal, -normal[2] * RAISE_M  # passes through (0, 0, RAISE_M)


def plane_height(x: float, y: float) -> float:
    n, d = true_plane()
    return -(n[0] * x + n[1] * y + d) / n[2]


def substrate_depth(seed: int = 1, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """Depth (camera z, metres) of every pixel's ray where it meets the true plane, + noise."""
    K, T = intrinsics(width, height), camera_pose()
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_world = rays_cam @ T[:3, :3].T  # direction per unit of camera z
    n, d = true_plane()
    depth = -(n @ T[:3, 3] + d) / (rays_world @ n)
    depth += np.random.default_rng(seed).normal(0.0, NOISE_M, depth.shape)
    return depth.astype(np.float32)


def write_frame(path: Path, depth: np.ndarray, K: np.ndarray | None = None) -> Path:
    K = intrinsics(depth.shape[1], depth.shape[0]) if K is None else K
    np.savez(path, depth=depth, K=K, T_world_camera=camera_pose())
    return path


@pytest.fixture(scope="module")
def frame_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_frame(tmp_path_factory.mktemp("calib") / "substrate.npz", substrate_depth())


@pytest.fixture(scope="module")
def world_points(frame_path: Path) -> np.ndarray:
    frame = load_frame(frame_path)
    pts = deproject(frame.depth_m, frame.K)
    T = frame.T_world_camera
    return pts @ T[:3, :3].T + T[:3, 3]


def apply(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ matrix[:3, :3].T + matrix[:3, 3]


def printed_matrix(out: str) -> np.ndarray:
    rows = re.findall(r"^    - \[(.*)\]$", out, flags=re.MULTILINE)
    assert len(rows) == 4, out
    return np.array([[float(v) for v in row.split(",")] for row in rows])


def printed_value(out: str, name: str) -> float:
    match = re.search(rf"{name} ([-+]?\d+\.\d+)", out)
    assert match, out
    return float(match.group(1))


# --- the pure function -------------------------------------------------------------------


def test_recovers_tilt_and_offset(world_points: np.ndarray) -> None:
    fit = fit_substrate_plane(world_points)
    expected_offset_mm = plane_height(*fit.centroid_m[:2]) * 1000
    assert fit.tilt_deg == pytest.approx(TILT_DEG, abs=0.05)
    assert fit.offset_mm == pytest.approx(expected_offset_mm, abs=0.05)
    assert fit.offset_mm == pytest.approx(RAISE_M * 1000, abs=0.5)  # sanity: about +3 mm
    assert fit.inlier_fraction > 0.99
    assert fit.rms_mm == pytest.approx(NOISE_M * 1000, rel=0.2)
    n_true, _ = true_plane()
    assert np.degrees(np.arccos(np.clip(np.dot(fit.plane[:3], n_true), -1, 1))) < 0.05
    assert fit.plane[2] > 0  # normal up, towards the camera


def test_correction_levels_the_points(world_points: np.ndarray) -> None:
    fit = fit_substrate_plane(world_points)
    m = fit.correction
    assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
    assert np.allclose(m[3], [0, 0, 0, 1])
    z = apply(m, world_points)[:, 2]
    assert np.sqrt(np.mean(z**2)) < 0.15e-3
    centroid = np.array(fit.centroid_m)
    moved = apply(m, centroid[None])[0]
    assert moved[:2] == pytest.approx(centroid[:2], abs=1e-12)  # x, y of the centroid kept
    assert moved[2] == pytest.approx(0.0, abs=1e-12)


def test_rotation_to_z_is_minimal_and_safe() -> None:
    for normal in ([0, 0, 1], [0.1, -0.2, 1.0], [1, 0, 0], [0, 0, -1], [1e-14, 0, 1]):
        n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        rot = rotation_to_z(n)
        assert rot @ n == pytest.approx([0, 0, 1], abs=1e-12)
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
    # minimal: the rotation axis is horizontal, so a level plane's in-plane yaw is untouched
    rot = rotation_to_z(np.array([0.0, np.sin(0.1), np.cos(0.1)]))
    assert rot @ [1.0, 0.0, 0.0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    assert np.allclose(levelling_transform(np.array([0, 0, 1.0]), np.zeros(3)), np.eye(4))


def test_too_few_points_is_a_clear_error() -> None:
    pts = np.random.default_rng(0).uniform(-0.01, 0.01, (50, 3))
    with pytest.raises(ValueError, match=r"only 50 valid points.*bare substrate"):
        fit_substrate_plane(pts)


def test_no_dominant_plane_is_a_clear_error() -> None:
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (5000, 3))
    with pytest.raises(ValueError, match=r"holds \d+\.\d% of 5000 points.*bare substrate"):
        fit_substrate_plane(pts)


def test_rejects_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_substrate_plane(np.zeros((200, 2)))


# --- the command -------------------------------------------------------------------------


def test_cli_prints_summary_and_pasteable_correction(
    frame_path: Path, world_points: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", "plane", str(frame_path)]) == 0
    out = capsys.readouterr().out
    assert "camera:\n  plane_correction:\n" in out
    assert printed_value(out, "tilt") == pytest.approx(TILT_DEG, abs=0.05)
    assert printed_value(out, "offset") == pytest.approx(RAISE_M * 1000, abs=0.5)
    assert re.search(r"inliers 100\.0%", out), out
    assert re.search(r"from 407040 points", out), out
    matrix = printed_matrix(out)
    z = apply(matrix, world_points)[:, 2]
    assert np.sqrt(np.mean(z**2)) < 0.15e-3
    import yaml

    pasted = yaml.safe_load(out)  # the whole output is YAML: the summary is comments
    assert np.allclose(pasted["camera"]["plane_correction"], matrix)


def test_cli_second_run_converges(frame_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "plane", str(frame_path)]) == 0
    first = capsys.readouterr().out
    rows = re.findall(r"^    - (\[.*\])$", first, flags=re.MULTILINE)
    override = f"camera.plane_correction=[{', '.join(rows)}]"
    assert main(["calibrate", "plane", str(frame_path), "--set", override]) == 0
    second = capsys.readouterr().out
    assert abs(printed_value(second, "tilt")) < 0.01
    assert abs(printed_value(second, "offset")) < 0.01
    # the printed value replaces the old one: composing it again changes (almost) nothing
    assert np.allclose(printed_matrix(second), printed_matrix(first), atol=1e-6)


def test_cli_threshold_option(frame_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate", "plane", str(frame_path), "--threshold-mm", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "within 0.2 mm" in out
    inliers = printed_value(out, "inliers")
    assert 90.0 < inliers < 100.0  # 2 sigma of 0.1 mm noise: about 95 %


def test_cli_random_noise_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    depth = np.random.default_rng(0).uniform(0.10, 0.20, (120, 212)).astype(np.float32)
    path = write_frame(tmp_path / "noise.npz", depth)
    assert main(["calibrate", "plane", str(path)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert str(path) in captured.err
    assert "no substrate plane" in captured.err
    assert "of 25440 points" in captured.err
    assert "bare substrate" in captured.err


def test_cli_too_few_valid_pixels_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    depth = substrate_depth()
    keep = np.zeros(depth.shape, dtype=bool)
    keep[200:205, 400:410] = True  # 50 valid pixels; the rest 0 (no return) or NaN
    depth = np.where(keep, depth, np.float32(0.0))
    depth[:100] = np.nan
    path = write_frame(tmp_path / "sparse.npz", depth)
    assert main(["calibrate", "plane", str(path)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err
    assert "only 50 valid points" in err
    assert "bare substrate" in err


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_cli_corrupt_frame_exits_2_naming_the_file(
    tmp_path: Path, frame_path: Path, damage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / f"{damage}.npz"
    if damage == "garbage":
        path.write_bytes(b"\x00not a frame\xff" * 100)
    else:
        data = frame_path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    assert main(["calibrate", "plane", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("cellctl: ")
    assert str(path) in captured.err
    assert ".npz depth frame" in captured.err


def test_cli_missing_frame_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "nope.npz"
    assert main(["calibrate", "plane", str(path)]) == 2
    assert str(path) in capsys.readouterr().err


def test_cli_frame_missing_fields_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "nok.npz"
    np.savez(path, depth=substrate_depth(width=40, height=30))
    assert main(["calibrate", "plane", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "missing K, T_world_camera" in err


def test_cli_rejects_bad_threshold(frame_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "plane", str(frame_path), "--threshold-mm", "-1"])
    assert exc.value.code == 2
    assert "positive number of millimetres" in capsys.readouterr().err


def test_cli_out_writes_a_fragment_that_applies_with_config(
    frame_path: Path, world_points: np.ndarray, tmp_path: Path,
    capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "plane.yaml"
    assert main(["calibrate", "plane", str(frame_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"# wrote {out}" in printed
    applied = load_settings([out], [])  # as `--config plane.yaml` loads it
    assert np.allclose(applied.camera.plane_correction, printed_matrix(printed))
    z = apply(np.asarray(applied.camera.plane_correction), world_points)[:, 2]
    assert np.sqrt(np.mean(z**2)) < 0.15e-3


def test_cli_out_is_not_written_without_a_plane_or_where_it_cannot_be(
    tmp_path: Path, frame_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    depth = np.random.default_rng(0).uniform(0.10, 0.20, (120, 212)).astype(np.float32)
    noise = write_frame(tmp_path / "noise.npz", depth)
    out = tmp_path / "plane.yaml"
    assert main(["calibrate", "plane", str(noise), "--out", str(out)]) == 1
    assert not out.exists()
    blocked = tmp_path / "missing-dir" / "plane.yaml"
    assert main(["calibrate", "plane", str(frame_path), "--out", str(blocked)]) == 2
    assert "cannot write" in capsys.readouterr().err and not blocked.parent.exists()
