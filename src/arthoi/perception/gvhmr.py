"""Import GVHMR's ``hmr4d_results.pt`` (zju3dv/GVHMR) as an :class:`InitialMotion` (SMPL-X).

GVHMR's ``tools/demo/demo.py`` saves ``torch.save(pred)`` with
``pred = {"smpl_params_global": {...}, "smpl_params_incam": {...}, "K_fullimg": [T, 3, 3], ...}``,
each params dict holding ``global_orient`` [T, 3], ``body_pose`` [T, 63] (21 SMPL-X body joints),
``betas`` [T, 10] and ``transl`` [T, 3], for its SMPL-X neutral model with 12-component PCA hands
at zero (the mean hand pose, ``flat_hand_mean=False``).

Frames. ``smpl_params_global`` lives in GVHMR's own gravity-aligned y-up frame, whose origin and
heading are arbitrary (the first frame's), so it cannot be matched to our world without extra
information. ``smpl_params_incam`` is in GVHMR's camera frame (OpenCV axes: x right, y down,
z forward), which for our static camera is our camera: with ``T_wc`` the scene camera's
camera-to-world pose, an in-camera SMPL-X vertex v_c maps to the world as v_w = R_wc v_c + t_wc.
So we use ``smpl_params_incam``: the root rotation becomes R_wc R_c R_ZUP^T in our backend's
convention (:mod:`arthoi.body.smplx_model` bakes R_ZUP into the root), and the pelvis lands at
R_wc (J_0(betas) + transl_c) + t_wc.

GVHMR estimates its own intrinsics ``K_fullimg`` (from the image size) when none are given. If
its focal length differs from the scene camera's, the in-camera depth is off by their ratio; we
keep each frame's pelvis pixel and rescale its depth by f_scene / f_gvhmr (the body's image size
stays the same to first order).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import roma
import torch

from arthoi.body.base import BodyParams
from arthoi.body.smplx_model import NUM_BODY_JOINTS, R_ZUP, SmplxBody
from arthoi.errors import SceneError
from arthoi.perception.body_fit import InitialMotion

_KEYS = ("global_orient", "body_pose", "betas", "transl")


def _read_results(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    if not path.is_file():
        raise SceneError(path, "GVHMR results file does not exist")
    try:
        pred = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- any unpickling failure means a bad file
        raise SceneError(path, f"cannot read GVHMR results ({e.__class__.__name__}: "
                               f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(pred, dict) or not isinstance(pred.get("smpl_params_incam"), dict):
        raise SceneError(path, "not a GVHMR hmr4d_results.pt: no 'smpl_params_incam' dict")
    incam = pred["smpl_params_incam"]
    missing = [k for k in _KEYS if k not in incam]
    if missing:
        raise SceneError(path, f"smpl_params_incam lacks {', '.join(missing)}")
    arrays = {}
    for k in _KEYS:
        v = incam[k]
        if not torch.is_tensor(v):
            raise SceneError(path, f"smpl_params_incam.{k} is not a tensor")
        arrays[k] = v.detach().double().cpu().numpy()
    t = arrays["transl"].shape[0]
    expect = {"global_orient": (t, 3), "body_pose": (t, 3 * NUM_BODY_JOINTS),
              "transl": (t, 3)}
    for k, shp in expect.items():
        if arrays[k].shape != shp:
            raise SceneError(path, f"smpl_params_incam.{k} must be {list(shp)}, "
                                   f"got {list(arrays[k].shape)}")
    if arrays["betas"].ndim != 2 or arrays["betas"].shape[0] != t:
        raise SceneError(path, f"smpl_params_incam.betas must be [T, B], "
                               f"got {list(arrays['betas'].shape)}")
    if t == 0 or not all(np.isfinite(a).all() for a in arrays.values()):
        raise SceneError(path, "GVHMR results are empty or hold non-finite values")
    K = pred.get("K_fullimg")
    if K is not None:
        K = K.detach().double().cpu().numpy() if torch.is_tensor(K) else None
        if K is not None:
            K = np.broadcast_to(K.reshape(-1, 3, 3), (t, 3, 3)) if K.size in (9, 9 * t) else None
    return arrays, K


def load_gvhmr(path: str | Path, smplx_body: SmplxBody, camera) -> InitialMotion:
    """Read GVHMR results and place the body in our world with the scene camera.

    Args:
        path: ``hmr4d_results.pt``.
        smplx_body: the SMPL-X backend (the user's ``SMPLX_NEUTRAL.npz``, as GVHMR uses).
        camera: the scene camera (``K`` [3, 3], ``T_cw`` [4, 4]); see the module docstring.
    Returns:
        :class:`InitialMotion` with ``model="smplx"``, ``source="gvhmr"``; one shape (the mean
        of GVHMR's per-frame betas); ``keypoints2d_error_px`` NaN (no keypoints were fitted).
    Raises:
        SceneError: naming the file, when it is missing, unreadable or malformed.
    """
    path = Path(path)
    a, K_g = _read_results(path)
    t = a["transl"].shape[0]
    nb = smplx_body.num_betas
    betas = np.zeros((t, nb))
    k = min(nb, a["betas"].shape[1])
    betas[:, :k] = a["betas"][:, :k]
    T_cw = np.asarray(camera.T_cw, np.float64)
    R_wc, t_wc = T_cw[:3, :3].T, -T_cw[:3, :3].T @ T_cw[:3, 3]

    with torch.no_grad():
        J0 = torch.stack([smplx_body.rest_joints(torch.tensor(b))[0] for b in betas])
    pelvis_c = J0.double().numpy() + a["transl"]  # [T, 3] camera frame
    if K_g is not None:
        K = np.asarray(camera.K, np.float64)
        f_ratio = (K[0, 0] + K[1, 1]) / (K_g[:, 0, 0] + K_g[:, 1, 1])  # [T]
        pix = np.einsum("tij,tj->ti", K_g, pelvis_c)
        pix = pix / pix[:, 2:]
        depth = pelvis_c[:, 2] * f_ratio
        pelvis_c = depth[:, None] * (pix @ np.linalg.inv(K).T)
    pelvis_w = pelvis_c @ R_wc.T + t_wc
    R_c = roma.rotvec_to_rotmat(torch.tensor(a["global_orient"])).numpy()
    R_root = np.einsum("ij,tjk,kl->til", R_wc, R_c, R_ZUP.T)
    pose = np.zeros((t, len(smplx_body.joint_names) - 1, 3))
    pose[:, :NUM_BODY_JOINTS] = a["body_pose"].reshape(t, NUM_BODY_JOINTS, 3)
    f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    params = BodyParams(global_orient=f32(roma.rotmat_to_rotvec(torch.tensor(R_root)).numpy()),
                        transl=f32(pelvis_w), body_pose=f32(pose),
                        shape=f32(betas.mean(0)))
    with torch.no_grad():
        joints = smplx_body.forward(params).joints.numpy()
    return InitialMotion(params=params, joints=joints, joint_names=list(smplx_body.joint_names),
                         keypoints2d_error_px=np.full(t, np.nan, np.float32),
                         interpolated=np.zeros(t, bool), model="smplx", source="gvhmr")
