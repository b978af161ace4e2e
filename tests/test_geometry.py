import numpy as np
import pytest

from arthoi.geometry import (axis_angle_matrix, invert_se3, look_at_T_cw, quat_from_matrix,
                             revolute_pose, rotation_angle)
from arthoi.scene.format import Camera


def test_revolute_pose_keeps_axis_points_fixed():
    axis, pivot = np.array([0, 0, 1.0]), np.array([0.3, -0.1, 0.5])
    P = revolute_pose(axis, pivot, 0.7)
    on_axis = pivot + 2.0 * axis
    assert np.allclose(P[:3, :3] @ on_axis + P[:3, 3], on_axis)
    assert np.isclose(rotation_angle(P[:3, :3]), 0.7)


def test_rotation_is_right_handed():
    R = axis_angle_matrix([0, 0, 1], np.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_quaternion_order_is_wxyz():
    q = quat_from_matrix(axis_angle_matrix([1, 0, 0], np.pi / 2))
    assert np.allclose(q, [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])


def test_invert_se3():
    T = revolute_pose([1, 2, 3], [0.1, 0.2, 0.3], 1.1)
    assert np.allclose(invert_se3(T) @ T, np.eye(4))


def test_look_at_opencv_convention():
    # A camera at +y looking at the origin: world +z (up) is image up (v decreases),
    # world -x is image right for a camera facing -y.
    T_cw = look_at_T_cw([0, 3, 0], [0, 0, 0])
    K = np.array([[100, 0, 50], [0, 100, 50], [0, 0, 1.0]])
    cam = Camera(K, T_cw, 100, 100)
    uv, z = cam.project(np.array([[0, 0, 0], [0, 0, 0.5], [-0.5, 0, 0]]))
    assert np.allclose(uv[0], [50, 50]) and z[0] == pytest.approx(3.0)
    assert uv[1, 1] < 50  # up in the world is up in the image
    assert uv[2, 0] > 50  # -x is to the right
