"""Rigid-body geometry helpers shared by every stage (numpy, float64)."""

from arthoi.geometry.transforms import (
    axis_angle_matrix,
    invert_se3,
    look_at_T_cw,
    make_se3,
    revolute_pose,
    prismatic_pose,
    quat_from_matrix,
    rotation_angle,
)

__all__ = [
    "axis_angle_matrix",
    "invert_se3",
    "look_at_T_cw",
    "make_se3",
    "prismatic_pose",
    "quat_from_matrix",
    "revolute_pose",
    "rotation_angle",
]
