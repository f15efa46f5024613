"""Depth frame to slice points: crop in pixels, deproject, move into the bead frame.

Pure numpy: the frame arrives as arrays (cellctl.inputs reads files). The order matters for
speed: the slice rectangle is projected into the image first and only that crop is
deprojected (the thesis's "crop first"), so a full D405 frame costs a few thousand pixels,
not 400 000.

Frames: world z is up with z = 0 on the substrate, in metres. The bead frame has x across the
bead, y along travel and z up, in millimetres, with x and y measured from the slice centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile, failed
from cellctl.profiler.sensor import correct, raw_previous, view_of
from cellctl.profiler.shapes import BeadShape
from cellctl.profiler.slice import profile_slice

_MIN_DEPTH_M = 1e-6  # a corner closer than this to the camera plane counts as behind it


def deproject(
    depth_m: np.ndarray, K: np.ndarray, rows: slice = slice(None), cols: slice = slice(None),
    depth_scale_m: float | None = None,
) -> np.ndarray:
    """Camera-frame points (N, 3) in metres of the valid pixels (finite, > 0) in the crop.

    Pinhole model: X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z, with u the column and v
    the row index of the full image (the crop keeps full-image pixel coordinates). With
    `depth_scale_m`, `depth_m` is the device's raw units (0 = no depth) and only the crop is
    converted, exactly as `CameraFrame.depth_m` converts the whole frame: the live path
    saves converting 400,000 pixels to profile 2,000.
    """
    d = depth_m[rows, cols]
    r0 = rows.start or 0
    c0 = cols.start or 0
    if depth_scale_m is None:
        valid = np.isfinite(d) & (d > 0)
        z = d[valid].astype(np.float64)
    else:
        valid = d > 0
        z = (d[valid].astype(np.float32) * np.float32(depth_scale_m)).astype(np.float64)
    # per-column / per-row ray slopes, masked like z: about twice as fast as nonzero + gather
    xr = (np.arange(c0, c0 + d.shape[1]) - K[0, 2]) / K[0, 0]
    yr = (np.arange(r0, r0 + d.shape[0]) - K[1, 2]) / K[1, 1]
    x = np.broadcast_to(xr, d.shape)[valid] * z
    y = np.broadcast_to(yr[:, None], d.shape)[valid] * z
    return np.column_stack([x, y, z])


@dataclass(frozen=True)
class SliceGeometry:
    """Where one slice lies on the substrate, in world metres.

    The slice is the rectangle origin + a * along + c * across with |a| <= half_along_m and
    |c| <= half_across_m; `up` is world +z. Kept separate from the pixels so the same rectangle
    drives both the crop and the final point selection.
    """

    origin: np.ndarray  # (3,) slice centre on the surface the bead lies on (z = 0: substrate)
    along: np.ndarray  # (3,) travel direction (dx, dy, 0)
    across: np.ndarray  # (3,) along x z_up = (dy, -dx, 0)
    half_along_m: float
    half_across_m: float

    @property
    def up(self) -> np.ndarray:
        return np.array([0.0, 0.0, 1.0])

    def standing_on(self, top_mm: float) -> SliceGeometry:
        """The same slice on a layer whose top is `top_mm` above the plate: a later layer's
        bead stands there (capture/pipeline.py, profiler/bead.py)."""
        origin = np.array([self.origin[0], self.origin[1], top_mm / 1000.0])
        return SliceGeometry(origin, self.along, self.across, self.half_along_m,
                             self.half_across_m)

    @property
    def y_mm(self) -> float:
        """The slice centre's world coordinate along travel, in mm (the slice's y position)."""
        return float(self.origin @ self.along) * 1000.0

    def corners(self, z_m: float = 0.0) -> np.ndarray:
        """The rectangle's 4 corners (4, 3) in world metres, z_m above the origin's height."""
        sa = np.array([1.0, 1.0, -1.0, -1.0])[:, None] * self.half_along_m
        sc = np.array([1.0, -1.0, -1.0, 1.0])[:, None] * self.half_across_m
        pts = self.origin + sa * self.along + sc * self.across
        pts[:, 2] = self.origin[2] + z_m
        return pts

    def bead_rotation(self) -> np.ndarray:
        """Rows across, along, up: world vectors to bead-frame (x, y, z) components."""
        return np.vstack([self.across, self.along, self.up])


def _travel_axes(travel_dir: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | str:
    if travel_dir is None:
        d = np.array([0.0, 1.0])
    else:
        d = np.asarray(travel_dir, dtype=np.float64).reshape(-1)
        norm = float(np.hypot(d[0], d[1])) if d.size == 2 else float("nan")
        if not (np.isfinite(norm) and norm > 1e-9):
            return f"travel_dir must be a non-zero world xy vector, got {d}"
        d = d / norm
    return np.array([d[0], d[1], 0.0]), np.array([d[1], -d[0], 0.0])


def slice_geometry(
    T_world_camera: np.ndarray,
    *,
    travel_dir: np.ndarray | None = None,
    roi: np.ndarray | None = None,
    span_mm: float,
    slice_mm: float,
) -> SliceGeometry | str:
    """The slice rectangle on the substrate, or the reason there is none.

    Without roi the slice sits where the optical axis meets z = 0 (the point the camera is
    aimed at), slice_mm long along travel and +-span_mm across. With roi (x_min, x_max, y_min,
    y_max, world metres) it is centred on the roi, its half-extents the roi's extents projected
    on the along/across axes (exactly the roi when travel is along x or y).
    """
    axes = _travel_axes(travel_dir)
    if isinstance(axes, str):
        return axes
    along, across = axes
    if roi is not None:
        r = np.asarray(roi, dtype=np.float64).reshape(-1)
        if r.size != 4 or not np.isfinite(r).all() or r[1] <= r[0] or r[3] <= r[2]:
            return f"roi must be (x_min, x_max, y_min, y_max) in metres with min < max, got {r}"
        origin = np.array([0.5 * (r[0] + r[1]), 0.5 * (r[2] + r[3]), 0.0])
        ext = np.array([r[1] - r[0], r[3] - r[2]])
        half_along = 0.5 * float(np.abs(along[:2]) @ ext)
        half_across = 0.5 * float(np.abs(across[:2]) @ ext)
        return SliceGeometry(origin, along, across, half_along, half_across)
    T = np.asarray(T_world_camera, dtype=np.float64)
    centre, axis = T[:3, 3], T[:3, 2]
    if not axis[2] < -1e-6:
        return (f"the camera's optical axis does not point down towards the substrate "
                f"(axis {np.round(axis, 3).tolist()} in world; z must be negative)")
    t = -centre[2] / axis[2]
    if not t > 0:
        return (f"the substrate (z = 0) is behind the camera (camera at z = "
                f"{centre[2]:.4f} m): the optical axis never meets it")
    origin = centre + t * axis
    origin[2] = 0.0
    return SliceGeometry(origin, along, across, slice_mm / 2000.0, span_mm / 1000.0)


def project_slice_box(
    geometry: SliceGeometry, K: np.ndarray, T_world_camera: np.ndarray, z_max_mm: float = 30.0
) -> tuple[np.ndarray, np.ndarray] | str | None:
    """Image (u, v) of the slice box's 8 corners (its rectangle from the base to z_max above
    it); None when the whole box is behind the camera, a string when only part of it is (its
    projection is then unbounded)."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    world = np.vstack([geometry.corners(0.0), geometry.corners(z_max_mm / 1000.0)])
    cam = (world - t) @ R  # R^T (p - t) for each row
    front = cam[:, 2] > _MIN_DEPTH_M
    if not front.any():
        return None
    if not front.all():
        return "partly behind the camera"
    return K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]


def slice_in_view(
    geometry: SliceGeometry,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    image_shape: tuple[int, ...],
    z_max_mm: float,
    margin_px: float = 2.0,
) -> bool:
    """Whether the whole slice box projects inside the image (a slice cut by the image border
    would measure a bead it only half sees)."""
    projected = project_slice_box(geometry, K, T_world_camera, z_max_mm)
    if projected is None or isinstance(projected, str):
        return False
    u, v = projected
    h, w = int(image_shape[0]), int(image_shape[1])
    return bool(u.min() >= margin_px and v.min() >= margin_px and u.max() <= w - 1 - margin_px
                and v.max() <= h - 1 - margin_px)


def crop_box(
    geometry: SliceGeometry,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    image_shape: tuple[int, ...],
    z_max_mm: float = 30.0,
    margin_px: int = 2,
) -> tuple[slice, slice] | str:
    """The image rows/cols that can see the slice, or the reason none can.

    The slice box (its rectangle from z = 0 to z_max) is projected into the image through
    its 8 corners; their bounding box plus a margin, clipped to the image, holds every pixel
    whose surface point can fall inside the slice. A box partly behind the camera projects
    without bound, so it gets the whole image (correct, just slower).
    """
    h, w = int(image_shape[0]), int(image_shape[1])
    projected = project_slice_box(geometry, K, T_world_camera, z_max_mm)
    if projected is None:
        return "the slice rectangle is behind the camera"
    if isinstance(projected, str):
        return slice(0, h), slice(0, w)
    u, v = projected
    c0 = max(int(np.floor(u.min())) - margin_px, 0)
    c1 = min(int(np.ceil(u.max())) + 1 + margin_px, w)
    r0 = max(int(np.floor(v.min())) - margin_px, 0)
    r1 = min(int(np.ceil(v.max())) + 1 + margin_px, h)
    if c0 >= c1 or r0 >= r1:
        return (f"the slice rectangle lies outside the {w}x{h} image (it projects to columns "
                f"{u.min():.0f}..{u.max():.0f}, rows {v.min():.0f}..{v.max():.0f})")
    return slice(r0, r1), slice(c0, c1)


def _bad_inputs(depth_m: np.ndarray, K: np.ndarray, T: np.ndarray) -> str | None:
    if depth_m.ndim != 2:
        return f"depth must be an HxW image, got shape {depth_m.shape}"
    if K.shape != (3, 3) or not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        return "K must be finite 3x3 pinhole intrinsics with fx, fy > 0"
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return "T_world_camera must be a finite 4x4 transform"
    return None


def frame_slice_points(
    depth_m: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    params: ProfilerParams,
    *,
    travel_dir: np.ndarray | None = None,
    roi: np.ndarray | None = None,
    plane_correction: np.ndarray | None = None,
    geometry: SliceGeometry | None = None,
    depth_scale_m: float | None = None,
) -> tuple[np.ndarray, float] | str:
    """The slice's surface points (N, 3) in the bead frame in mm, and the slice's y_mm.

    x and y are measured from the slice centre; y_mm is that centre's world coordinate along
    travel. `plane_correction` (4x4, world to corrected world, e.g. from a substrate-plane
    calibration) is applied before everything, so the slice also sits on the corrected z = 0.
    `geometry` (the capture scheduler's slice at a mark, any direction, any base height) is
    used as given instead of one derived from travel_dir/roi; bead-frame z is then measured
    from its origin's height. With `depth_scale_m`, `depth_m` is raw device units
    (`deproject`). A string return is the reason there are no points.
    """
    depth = np.asarray(depth_m)
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_camera, dtype=np.float64)
    if plane_correction is not None:
        T = np.asarray(plane_correction, dtype=np.float64) @ T
    bad = _bad_inputs(depth, K, T)
    if bad:
        return bad
    geom = geometry if geometry is not None else slice_geometry(
        T, travel_dir=travel_dir, roi=roi, span_mm=params.span_mm, slice_mm=params.slice_mm)
    if isinstance(geom, str):
        return geom
    box = crop_box(geom, K, T, depth.shape)
    if isinstance(box, str):
        return box
    rows, cols = box
    pts = deproject(depth, K, rows, cols, depth_scale_m)
    if pts.shape[0] == 0:
        return (f"no bead: no valid depth pixels in the slice's crop (rows {rows.start}:"
                f"{rows.stop}, cols {cols.start}:{cols.stop})")
    # camera -> world -> bead frame as one affine map, scaled to mm
    B = geom.bead_rotation()
    M = 1000.0 * (B @ T[:3, :3])
    offset = 1000.0 * (B @ (T[:3, 3] - geom.origin))
    bead = M @ pts.T  # (3, N): row-wise is about twice as fast as pts @ M.T here
    bead += offset[:, None]
    keep = (np.abs(bead[1]) <= 1000.0 * geom.half_along_m) & (
        np.abs(bead[0]) <= 1000.0 * geom.half_across_m)
    if not keep.any():
        return (f"no bead: none of the {pts.shape[0]} valid depth pixels in the crop fall "
                f"inside the slice rectangle")
    return np.compress(keep, bead, axis=1).T, geom.y_mm  # a third of bead[:, keep]'s cost


def profile_frame(
    depth_m: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    params: ProfilerParams,
    *,
    travel_dir: np.ndarray | None = None,
    roi: np.ndarray | None = None,
    plane_correction: np.ndarray | None = None,
    geometry: SliceGeometry | None = None,
    shape: BeadShape | None = None,
    previous: SliceProfile | None = None,
    neighbour_hint_mm: float | None = None,
    substrate_z_mm: float | None = None,
    depth_scale_m: float | None = None,
) -> SliceProfile:
    """Profile the slice one depth frame sees. Never raises on data: a frame without a
    measurable bead (invalid depth, camera not looking at the substrate, slice outside the
    image) comes back with ok=False and the reason. A non-default `params.sensor` corrects the
    width and height for how the camera sees this slice (cellctl.profiler.sensor)."""
    sensor = params.sensor
    T = T_world_camera
    guarded = substrate_z_mm is not None and sensor.smear_px > 0
    if not sensor.identity or guarded:  # both need the slice's geometry: derive it once here
        if plane_correction is not None:
            T = np.asarray(plane_correction, dtype=np.float64) @ np.asarray(T, np.float64)
            plane_correction = None
        if geometry is None:
            geometry = slice_geometry(T, travel_dir=travel_dir, roi=roi,
                                      span_mm=params.span_mm, slice_mm=params.slice_mm)
            if isinstance(geometry, str):
                return failed(geometry, method=params.method)
        previous = raw_previous(previous)
    got = frame_slice_points(depth_m, K, T, params, travel_dir=travel_dir,
                             roi=roi, plane_correction=plane_correction, geometry=geometry,
                             depth_scale_m=depth_scale_m)
    if isinstance(got, str):
        return failed(got, method=params.method)
    points, y_mm = got
    # profile_slice pivots its de-yaw on y_mm, so the points' y must share its origin.
    points[:, 1] += y_mm
    # the view (geometry is set here whenever either needs it): for the guard and the correction
    view = (view_of(T, geometry.along, geometry.origin)
            if geometry is not None and (guarded or not sensor.identity) else None)
    guard = sensor.guard_mm(K, view.distance_mm) if guarded and view is not None else 0.0
    prof = profile_slice(points, params, shape=shape, previous=previous, y_mm=y_mm,
                         neighbour_hint_mm=neighbour_hint_mm, substrate_z_mm=substrate_z_mm,
                         drop_guard_mm=guard)
    if sensor.identity or not prof.ok:
        return prof
    return correct(prof, sensor, view)
