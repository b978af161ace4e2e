"""SE(3) helpers. Matrices are 4x4 homogeneous, quaternions (w, x, y, z)."""

from __future__ import annotations

import numpy as np


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = t
    return out


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of [..., 4, 4] rigid transforms."""
    T = np.asarray(T, np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """[3, 3] rotation by ``angle`` (rad, right-handed) about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def revolute_pose(axis: np.ndarray, pivot: np.ndarray, angle: float) -> np.ndarray:
    """[4, 4] rotation by ``angle`` about the line through ``pivot`` along ``axis``."""
    R = axis_angle_matrix(axis, angle)
    p = np.asarray(pivot, np.float64)
    return make_se3(R, p - R @ p)


def prismatic_pose(axis: np.ndarray, distance: float) -> np.ndarray:
    """[4, 4] translation by ``distance`` along the unit ``axis``."""
    a = np.asarray(axis, np.float64)
    return make_se3(np.eye(3), distance * a / np.linalg.norm(a))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) of [..., 3, 3] rotations."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """[..., 4] unit quaternions (w, x, y, z) with w >= 0 from [..., 3, 3] rotations."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # scipy order: x, y, z, w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def look_at_T_cw(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera transform (OpenCV: x right, y down, z forward) looking from eye to target."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_wc = np.stack([x, y, z], axis=1)  # camera axes as world columns
    return invert_se3(make_se3(R_wc, eye))
