"""Load the exported simulator files in MuJoCo, set the joint to each recovered state, and
measure how far the simulated moving part is from the recovered pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def mujoco_pose_errors(model_path: str | Path, states: np.ndarray, poses: np.ndarray,
                       body: str = "part") -> tuple[float, float]:
    """Largest (translation m, rotation deg) error over the states between the MuJoCo body
    ``body`` at joint state s and the recovered pose P(s) [T, 4, 4] (world frame).

    For a free joint, the free joint's qpos is set from each pose instead of a state.
    """
    import mujoco

    from arthoi.geometry import invert_se3, make_se3, quat_from_matrix, rotation_angle

    m = mujoco.MjModel.from_xml_path(str(model_path))
    d = mujoco.MjData(m)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        raise ValueError(f"{model_path}: no body named {body!r}")
    free = m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE

    def body_pose(s, P):
        if free:
            d.qpos[:3] = P[:3, 3]
            d.qpos[3:7] = quat_from_matrix(P[:3, :3])
        else:
            d.qpos[0] = s
        mujoco.mj_kinematics(m, d)
        return make_se3(d.xmat[bid].reshape(3, 3).copy(), d.xpos[bid].copy())

    # The body's frame need not be the world's at state 0 (URDF puts it at the joint): compare
    # the motion it makes, B(s) B(0)^-1, with P(s).
    B0_inv = invert_se3(body_pose(0.0, np.eye(4)))
    worst_t = worst_r = 0.0
    for s, P in zip(states, poses):
        D = body_pose(s, P) @ B0_inv
        worst_t = max(worst_t, float(np.abs(D[:3, 3] - P[:3, 3]).max()))
        worst_r = max(worst_r, float(np.degrees(rotation_angle(D[:3, :3] @ P[:3, :3].T))))
    return worst_t, worst_r
