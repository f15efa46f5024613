"""Reading what `cellctl profile` and `cellctl calibrate` are given: point clouds and depth
frames on disk, and writing depth frames in the same format (`write_frame_npz`: a recording's
frames, the reference beads, the tests' frames). All I/O of the profiler's inputs lives here;
the profiler itself reads none.

Formats:
- `.npy`: an (N, 3) float array of points in metres, in the bead frame;
- `.pcd`, `.ply`: point clouds in metres (read with Open3D), in the bead frame;
- `.npz`: one depth frame: `depth` (HxW uint16 with `depth_scale` metres per unit, or float
  metres), `K` (3x3 intrinsics), `T_world_camera` (4x4, world z up from the substrate), and
  optionally `travel_dir` (world xy unit vector) and `roi` (x_min, x_max, y_min, y_max, metres);
- a directory: its `.npz` frames in name order (the recording format).
A bad file raises InputError naming the file, what is wrong and what is expected.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CLOUD_SUFFIXES = (".npy", ".pcd", ".ply")
FRAME_SUFFIX = ".npz"


class InputError(Exception):
    """A file that cannot be used, with the reason and what would be accepted."""


@dataclass(frozen=True)
class DepthFrame:
    depth_m: np.ndarray  # (H, W) float32 metres, 0 or NaN where invalid
    K: np.ndarray  # (3, 3)
    T_world_camera: np.ndarray  # (4, 4)
    travel_dir: np.ndarray | None  # (2,) unit vector in world xy
    roi: np.ndarray | None  # (4,) x_min, x_max, y_min, y_max in world metres
    source: str
    timestamp: float | None = None


def load_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points in metres."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read as a .npy array ({exc})") from None
    elif suffix in (".pcd", ".ply"):
        import open3d as o3d  # slow to import: only when a cloud file needs it

        if not path.is_file():
            raise InputError(f"{path}: no such file")
        cloud = o3d.io.read_point_cloud(str(path))
        pts = np.asarray(cloud.points)
        if pts.size == 0:
            raise InputError(f"{path}: no points could be read (empty or not a {suffix} file)")
    else:
        raise InputError(f"{path}: unknown point cloud type {suffix!r}; expected one of "
                         f"{', '.join(CLOUD_SUFFIXES)}")
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"{path}: expected an (N, 3) numeric array of points in metres, got "
                         f"shape {pts.shape} of {pts.dtype}")
    return pts.astype(np.float64, copy=False)


def load_frame(path: str | Path) -> DepthFrame:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if magic != b"PK\x03\x04":
        raise InputError(f"{path}: not a .npz depth frame (a .npz is a zip archive of arrays)")
    try:
        with np.load(path, allow_pickle=False) as data:
            fields = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError(f"{path}: cannot read as a .npz depth frame ({exc})") from None
    missing = [k for k in ("depth", "K", "T_world_camera") if k not in fields]
    if missing:
        raise InputError(f"{path}: missing {', '.join(missing)}; a frame needs depth, K and "
                         f"T_world_camera (and optionally depth_scale, travel_dir, roi)")
    depth = fields["depth"]
    if depth.ndim != 2 or min(depth.shape) < 2:
        raise InputError(f"{path}: depth must be an HxW image, got shape {depth.shape}")
    if np.issubdtype(depth.dtype, np.integer):
        if "depth_scale" not in fields:
            raise InputError(f"{path}: integer depth needs depth_scale (metres per unit, "
                             f"e.g. 0.0001 for a D405)")
        scale = _scalar(path, fields["depth_scale"], "depth_scale")
        if not (np.isfinite(scale) and 0 < scale < 1):
            raise InputError(f"{path}: depth_scale {scale!r} must be a positive number of "
                             f"metres per unit below 1")
        depth_m = depth.astype(np.float32) * np.float32(scale)
    elif np.issubdtype(depth.dtype, np.floating):
        depth_m = depth.astype(np.float32)
    else:
        raise InputError(f"{path}: depth has type {depth.dtype}; expected uint16 or float metres")
    K = _matrix(path, fields["K"], (3, 3), "K")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])
            and K[1, 0] == 0.0):
        raise InputError(f"{path}: K must be pinhole intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]] "
                         f"with fx, fy > 0")
    T = _matrix(path, fields["T_world_camera"], (4, 4), "T_world_camera")
    rot = T[:3, :3]
    if not (np.allclose(T[3], [0, 0, 0, 1], atol=1e-6)
            and np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) and np.linalg.det(rot) > 0):
        raise InputError(f"{path}: T_world_camera must be a rigid transform (rotation and "
                         f"translation, last row 0 0 0 1)")
    travel = None
    if "travel_dir" in fields:
        travel = _floats(path, fields["travel_dir"], "travel_dir").reshape(-1)
        norm = float(np.hypot(*travel[:2])) if travel.size >= 2 else 0.0
        if travel.size != 2 or not np.isfinite(norm) or norm < 1e-6:
            raise InputError(f"{path}: travel_dir must be a non-zero world xy vector, got {travel}")
        travel = travel / norm
    roi = None
    if "roi" in fields:
        roi = _floats(path, fields["roi"], "roi").reshape(-1)
        if roi.size != 4 or not np.all(np.isfinite(roi)) or roi[1] <= roi[0] or roi[3] <= roi[2]:
            raise InputError(f"{path}: roi must be (x_min, x_max, y_min, y_max) in metres with "
                             f"min < max, got {roi}")
    stamp = _scalar(path, fields["timestamp"], "timestamp") if "timestamp" in fields else None
    return DepthFrame(depth_m=depth_m, K=K, T_world_camera=T, travel_dir=travel, roi=roi,
                      source=str(path), timestamp=stamp)


def _scalar(path: Path, value: np.ndarray, name: str) -> float:
    try:
        flat = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        flat = np.empty(0)
    if flat.size != 1 or not np.isfinite(flat[0]):
        raise InputError(f"{path}: {name} must be one finite number, got {value!r}")
    return float(flat[0])


def _floats(path: Path, value: np.ndarray, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {name} must be numeric, got {value.dtype}") from None


def _matrix(path: Path, value: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    m = _floats(path, value, name)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise InputError(f"{path}: {name} must be a finite {shape[0]}x{shape[1]} matrix, got "
                         f"shape {m.shape}")
    return m


def expand_paths(paths: list[str]) -> Iterator[tuple[Path, str]]:
    """Each input as (path, kind): 'cloud', 'frame', or 'error:<reason>'. Directories yield
    their frames in name order."""
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            frames = sorted(p for p in path.iterdir() if p.suffix.lower() == FRAME_SUFFIX)
            if not frames:
                yield path, f"error:{path}: directory holds no {FRAME_SUFFIX} frames"
            for frame in frames:
                yield frame, "frame"
        elif not path.exists():
            yield path, f"error:{path}: no such file or directory"
        elif path.suffix.lower() == FRAME_SUFFIX:
            yield path, "frame"
        elif path.suffix.lower() in CLOUD_SUFFIXES:
            yield path, "cloud"
        else:
            yield path, (f"error:{path}: unknown input type {path.suffix!r}; expected "
                         f"{', '.join(CLOUD_SUFFIXES + (FRAME_SUFFIX,))} or a directory of frames")


def write_frame_npz(
    path: str | Path,
    depth: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    *,
    depth_scale: float | None = None,
    travel_dir: np.ndarray | None = None,
    roi: np.ndarray | None = None,
    timestamp: float | None = None,
    extra: dict[str, float] | None = None,
    compresslevel: int = 6,
) -> Path:
    """Write one depth frame in the .npz format cellctl.inputs.load_frame reads, to exactly
    `path` (no suffix is added). `extra` scalars are stored beside (a recording keeps the
    frame counter and arrival time there). `compresslevel` 1 is what a recorder keeping up
    with a camera uses: 8 ms for a 848x480 frame here, against 60 ms at numpy's default 6, for
    a file a third larger."""
    depth = np.asarray(depth)
    if np.issubdtype(depth.dtype, np.integer) and depth_scale is None:
        raise ValueError("integer depth needs depth_scale (metres per unit)")
    fields: dict[str, np.ndarray] = {
        "depth": depth,
        "K": np.asarray(K, dtype=np.float64),
        "T_world_camera": np.asarray(T_world_camera, dtype=np.float64),
    }
    optional = {"depth_scale": depth_scale, "travel_dir": travel_dir, "roi": roi,
                "timestamp": timestamp, **(extra or {})}
    for name, value in optional.items():
        if value is not None:
            fields[name] = np.asarray(value, dtype=np.float64)
    path = Path(path)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=compresslevel) as archive:
        for name, array in fields.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(array),
                                          allow_pickle=False)
    return path
