"""Substrate plane calibration: find the bare substrate in a cloud and the rigid correction
that makes it z = 0.

Heights are measured from z = 0, so a camera mount that is 2 degrees off or 3 mm low biases
every bead height. The thesis (section 3.1) found the substrate with RANSAC and levelled the
cloud from the normal's two angles (its eq. 3.2); here the levelling is the minimal rotation
taking the normal to +z, which is equivalent and has no singularity. Pure: arrays in, numbers
out; the command in cellctl/commands/calibrate.py does the I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 100
MIN_INLIER_FRACTION = 0.20


@dataclass(frozen=True)
class PlaneCalibration:
    """A fitted substrate plane and the correction that levels it."""

    plane: tuple[float, float, float, float]  # a x + b y + c z + d = 0; unit normal, c > 0
    inlier_fraction: float  # share of the points within the threshold of the plane
    rms_mm: float  # rms distance of the inliers to the plane
    tilt_deg: float  # angle between the normal and +z
    offset_mm: float  # height of the plane at the inliers' xy centroid (+ is above z = 0)
    correction: np.ndarray  # (4, 4) rigid: world points -> levelled points (plane at z = 0)
    points: int  # finite points the fit was given
    centroid_m: tuple[float, float, float]  # of the inliers, before correction


def fit_substrate_plane(
    points_world_m: np.ndarray,
    *,
    distance_threshold_m: float = 0.0005,
    ransac_n: int = 3,
    iterations: int = 1000,
    seed: int = 0,
) -> PlaneCalibration:
    """Fit the dominant plane of `points_world_m` ((N, 3), metres, world z up).

    RANSAC (Open3D's segment_plane) picks the inliers; the plane is then refitted to them by
    least squares, because a plane through three sampled points is only as good as those
    three points, while the refit averages the noise of all of them.
    Raises ValueError when there are too few points or no plane holds enough of them.
    """
    pts = np.asarray(points_world_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"expected an (N, 3) array of points in metres, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    n = len(pts)
    if n < MIN_POINTS:
        raise ValueError(
            f"only {n} valid points (need at least {MIN_POINTS}); point the camera at bare "
            f"substrate within its depth range"
        )
    if not distance_threshold_m > 0:
        raise ValueError(f"distance threshold must be positive, got {distance_threshold_m} m")

    import open3d as o3d  # slow to import: only when calibrating

    o3d.utility.random.seed(int(seed))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, ransac_inliers = cloud.segment_plane(
        distance_threshold=float(distance_threshold_m),
        ransac_n=int(ransac_n),
        num_iterations=int(iterations),
    )
    inliers = np.zeros(n, dtype=bool)
    inliers[np.asarray(ransac_inliers, dtype=np.intp)] = True
    if inliers.sum() >= 3:
        # Refit, then re-select against the refitted plane and refit once more.
        normal, centroid = _least_squares_plane(pts[inliers])
        inliers = np.abs((pts - centroid) @ normal) <= distance_threshold_m
    fraction = float(inliers.mean())
    if fraction < MIN_INLIER_FRACTION or inliers.sum() < 3:
        raise ValueError(
            f"no substrate plane: the best plane holds {fraction:.1%} of {n} points within "
            f"{distance_threshold_m * 1000:g} mm (need at least {MIN_INLIER_FRACTION:.0%}); "
            f"point the camera at bare substrate, or raise the threshold if it is that noisy"
        )
    normal, centroid = _least_squares_plane(pts[inliers])
    d = -float(normal @ centroid)
    residuals = pts[inliers] @ normal + d
    return PlaneCalibration(
        plane=(float(normal[0]), float(normal[1]), float(normal[2]), d),
        inlier_fraction=fraction,
        rms_mm=float(np.sqrt(np.mean(residuals**2)) * 1000),
        tilt_deg=float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0)))),
        offset_mm=float(_height_at(normal, d, centroid[0], centroid[1]) * 1000),
        correction=levelling_transform(normal, centroid),
        points=n,
        centroid_m=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
    )


def _least_squares_plane(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normal (oriented +z) and centroid of the total-least-squares plane."""
    centroid = pts.mean(axis=0)
    # The normal is the direction of least spread: the last right singular vector.
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    normal = vt[-1]
    if normal[2] < 0:
        normal = -normal
    return normal / np.linalg.norm(normal), centroid


def _height_at(normal: np.ndarray, d: float, x: float, y: float) -> float:
    """z of the plane above (x, y)."""
    if abs(normal[2]) < 1e-9:
        raise ValueError("the fitted plane is vertical; point the camera down at the substrate")
    return -(normal[0] * x + normal[1] * y + d) / normal[2]


def rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """The minimal rotation (Rodrigues) taking the unit `normal` to +z."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)  # |axis| = sin(angle)
    sin, cos = float(np.linalg.norm(axis)), float(n @ z)
    if sin < 1e-12:
        if cos > 0:
            return np.eye(3)
        return np.diag([1.0, -1.0, -1.0])  # upside down: half a turn about x
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + k + k @ k * ((1.0 - cos) / sin**2)


def levelling_transform(normal: np.ndarray, point_on_plane: np.ndarray) -> np.ndarray:
    """Rigid 4x4 that rotates the plane level about `point_on_plane`, then lowers it to z = 0;
    x and y of that point are unchanged."""
    rot = rotation_to_z(normal)
    p = np.asarray(point_on_plane, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = p - rot @ p - np.array([0.0, 0.0, p[2]])
    return m
