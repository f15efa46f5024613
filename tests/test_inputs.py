"""Reading the profiler's inputs from disk (cellctl.inputs): frames, clouds, paths."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.inputs import InputError, expand_paths, load_cloud, load_frame
from cellctl.physics.depth_render import camera_looking_down, d405_intrinsics

K = d405_intrinsics(64, 48)
T = camera_looking_down(0.12)


def write(tmp_path, name="frame.npz", **fields):
    """An .npz frame with valid defaults; a field given as None is left out."""
    data = {"depth": np.full((48, 64), 1200, np.uint16), "depth_scale": np.float64(1e-4),
            "K": K, "T_world_camera": T}
    data.update(fields)
    path = tmp_path / name
    np.savez(path, **{k: v for k, v in data.items() if v is not None})
    return path


def raises_naming(path, *words):
    """Load `path`, expect an InputError that names the file and every word."""
    with pytest.raises(InputError) as info:
        load_frame(path)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word in message, message
    return message


def test_valid_frame(tmp_path):
    frame = load_frame(write(tmp_path, travel_dir=np.array([3.0, 4.0]),
                             roi=np.array([-0.01, 0.01, 0.0, 0.0025]), timestamp=np.float64(7.0)))
    assert frame.depth_m.dtype == np.float32
    assert np.allclose(frame.depth_m, 0.12)
    assert np.allclose(frame.travel_dir, [0.6, 0.8])
    assert frame.timestamp == 7.0 and frame.source.endswith("frame.npz")


def test_float_depth_needs_no_scale(tmp_path):
    frame = load_frame(write(tmp_path, depth=np.full((48, 64), 0.1), depth_scale=None))
    assert frame.depth_m.dtype == np.float32 and frame.travel_dir is None and frame.roi is None


@pytest.mark.parametrize("field", ["depth", "K", "T_world_camera"])
def test_missing_field(tmp_path, field):
    raises_naming(write(tmp_path, **{field: None}), "missing", field)


@pytest.mark.parametrize("fields, name", [
    ({"depth": np.zeros(10, np.uint16)}, "depth"),
    ({"depth": np.zeros((1, 10), np.uint16)}, "depth"),
    ({"depth": np.zeros((4, 4, 3), np.float32)}, "depth"),
    ({"depth": np.zeros((4, 4), bool)}, "depth"),
    ({"K": np.eye(2)}, "K"),
    ({"K": np.full((3, 3), np.nan)}, "K"),
    ({"K": np.diag([400.0, -400.0, 1.0])}, "K"),
    ({"K": np.diag([400.0, 400.0, 2.0])}, "K"),
    ({"T_world_camera": np.eye(4)[:3]}, "T_world_camera"),
])
def test_bad_shapes_and_values(tmp_path, fields, name):
    raises_naming(write(tmp_path, **fields), name)


def test_integer_depth_without_scale(tmp_path):
    raises_naming(write(tmp_path, depth_scale=None), "integer depth", "depth_scale")


@pytest.mark.parametrize("scale", [0.0, -1e-4, 2.0, np.nan])
def test_bad_depth_scale(tmp_path, scale):
    raises_naming(write(tmp_path, depth_scale=np.float64(scale)), "depth_scale")


@pytest.mark.parametrize("T_bad", [np.diag([2.0, 2.0, 2.0, 1.0]),  # scaled
                                   np.diag([1.0, 1.0, -1.0, 1.0]),  # a reflection
                                   np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.1, 1.0]])])
def test_non_rigid_transform(tmp_path, T_bad):
    raises_naming(write(tmp_path, T_world_camera=T_bad), "T_world_camera", "rigid")


@pytest.mark.parametrize("travel", [np.zeros(2), np.ones(3), np.array([np.nan, 1.0])])
def test_bad_travel_dir(tmp_path, travel):
    raises_naming(write(tmp_path, travel_dir=travel), "travel_dir")


@pytest.mark.parametrize("roi", [np.array([0.01, -0.01, 0.0, 0.0025]),
                                 np.array([-0.01, 0.01, 0.0025, 0.0025]),
                                 np.array([0.0, 0.01, 0.0]),
                                 np.array([0.0, 0.01, 0.0, np.inf])])
def test_bad_roi(tmp_path, roi):
    raises_naming(write(tmp_path, roi=roi), "roi")


def test_not_a_zip_file(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("hello")
    raises_naming(path)


def test_missing_frame_file(tmp_path):
    raises_naming(tmp_path / "nope.npz")


def test_truncated_frame_file(tmp_path):
    path = write(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    raises_naming(path)


def test_corrupt_frame_member(tmp_path):
    path = tmp_path / "corrupt.npz"
    np.savez_compressed(path, depth=np.random.default_rng(0).random((200, 200)), K=K,
                        T_world_camera=T)
    data = bytearray(path.read_bytes())
    for i in range(200, 2000):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    raises_naming(path)


@pytest.mark.parametrize("scale", [np.array("abc"), np.array([])])
def test_non_numeric_depth_scale(tmp_path, scale):
    raises_naming(write(tmp_path, depth_scale=scale), "depth_scale")


def test_load_cloud_npy_round_trip(tmp_path):
    pts = np.random.default_rng(0).random((100, 3))
    np.save(tmp_path / "c.npy", pts)
    assert np.array_equal(load_cloud(tmp_path / "c.npy"), pts)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_load_cloud_open3d_round_trip(tmp_path, suffix):
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(1).random((100, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    path = tmp_path / f"c{suffix}"
    assert o3d.io.write_point_cloud(str(path), cloud)
    got = load_cloud(path)
    assert got.dtype == np.float64 and got.shape == (100, 3)
    assert np.allclose(got, pts, atol=1e-6)


def test_load_cloud_errors(tmp_path):
    np.save(tmp_path / "flat.npy", np.ones((5, 2)))
    with pytest.raises(InputError, match=r"flat\.npy.*\(N, 3\)"):
        load_cloud(tmp_path / "flat.npy")
    with pytest.raises(InputError, match=r"gone\.npy.*cannot read"):
        load_cloud(tmp_path / "gone.npy")
    with pytest.raises(InputError, match=r"gone\.ply: no such file"):
        load_cloud(tmp_path / "gone.ply")
    with pytest.raises(InputError, match=r"c\.xyz.*unknown"):
        load_cloud(tmp_path / "c.xyz")


def test_expand_paths(tmp_path):
    rec = tmp_path / "rec"
    rec.mkdir()
    for name in ("f0002.npz", "f0010.npz", "f0001.npz", "notes.txt"):
        (rec / name).write_bytes(b"")
    (tmp_path / "empty").mkdir()
    (tmp_path / "c.ply").write_bytes(b"")
    (tmp_path / "c.csv").write_bytes(b"")
    got = list(expand_paths([str(rec), str(tmp_path / "c.ply"), str(tmp_path / "missing.npz"),
                             str(tmp_path / "c.csv"), str(tmp_path / "empty")]))
    assert [(p.name, kind) for p, kind in got[:4]] == [
        ("f0001.npz", "frame"), ("f0002.npz", "frame"), ("f0010.npz", "frame"),
        ("c.ply", "cloud")]
    missing, unknown, empty = (kind for _, kind in got[4:])
    assert missing.startswith("error:") and "no such file" in missing
    assert unknown.startswith("error:") and "unknown input type" in unknown
    assert empty.startswith("error:") and "no .npz frames" in empty
