"""The tool pose as a transform (devices/mount.py): the written-out quaternion matrix
is scipy's, normalised as scipy normalises, and a quaternion with no rotation is refused."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from devices.mount import world_tool_transform


def test_the_pose_matrix_is_scipys_for_any_quaternion() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.normal(size=4) * rng.uniform(0.1, 3.0)  # not unit: the robot rounds
        p = rng.normal(size=3) * 500.0
        T = world_tool_transform(p, q)
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        assert np.allclose(T[:3, :3], R, atol=1e-12)
        assert np.allclose(T[:3, 3], p / 1000.0) and np.array_equal(T[3], [0, 0, 0, 1])
    flip = world_tool_transform(np.zeros(3), np.array([0.0, 1.0, 0.0, 0.0]))  # 180 deg about x
    assert np.allclose(flip[:3, :3], np.diag([1.0, -1.0, -1.0]))


def test_a_quaternion_without_rotation_is_refused() -> None:
    with pytest.raises(ValueError, match="zero norm"):
        world_tool_transform(np.zeros(3), np.zeros(4))
