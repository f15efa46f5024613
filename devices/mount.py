"""Where the camera is when it exposes: tool pose x camera mount (x plane correction).

T_world_camera = C @ T_world_tool(pose) @ T_tool_camera, in metres:
- T_world_tool from the robot's pose (position in mm, quaternion w, x, y, z in the work object,
  which is the world the slices live in);
- T_tool_camera from `camera.mount` (the thesis's equation 3.1, measured with calipers);
- C, `camera.plane_correction`, from `cellctl calibrate plane`: the small rigid correction that
  puts the measured substrate at z = 0, i.e. what the calipers got wrong.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.config.schema import CameraSection


def tool_camera_transform(translation_mm: list[float], rotation_deg: list[float]) -> np.ndarray:
    """T_tool_camera (4x4, metres) from the mount's translation and extrinsic xyz rotation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rotation_deg, degrees=True).as_matrix()
    T[:3, 3] = np.asarray(translation_mm, dtype=np.float64) / 1000.0
    return T


def world_tool_transform(position_mm: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """T_world_tool (4x4, metres) of a robot pose."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    n = w * w + x * x + y * y + z * z
    if not n > 0.0:
        raise ValueError(f"the pose's quaternion {list(quat_wxyz)} has no rotation (zero norm)")
    s = 2.0 / n  # the unit quaternion's matrix, normalised on the way (as scipy's from_quat),
    # written out: scipy's Rotation costs 0.1 ms a call, once per frame in the capture path
    T = np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w), position_mm[0] / 1000.0],
        [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w), position_mm[1] / 1000.0],
        [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y), position_mm[2] / 1000.0],
        [0.0, 0.0, 0.0, 1.0]])
    return T


class CameraMount:
    """The fixed part of the chain, built once from config."""

    def __init__(self, camera: CameraSection) -> None:
        self.T_tool_camera = tool_camera_transform(camera.mount.translation_mm,
                                                   camera.mount.rotation_deg)
        self.correction = np.asarray(camera.plane_correction, dtype=np.float64)

    def world_camera(self, position_mm: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
        """T_world_camera for the tool at this pose."""
        return self.correction @ world_tool_transform(position_mm, quat_wxyz) @ self.T_tool_camera

    def uncorrected(self, position_mm: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
        """T_world_camera without the plane correction: what the calibration itself starts from."""
        return world_tool_transform(position_mm, quat_wxyz) @ self.T_tool_camera
