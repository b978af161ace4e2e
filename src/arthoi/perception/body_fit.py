"""The initial human motion: the body model fitted to 2D keypoints through the known camera.

Given MediaPipe keypoints (:mod:`arthoi.perception.keypoints`), the scene camera and the floor,
:func:`fit_initial_motion` estimates per frame the root orientation, root position and body pose,
and one shape for the clip, by minimising over the whole clip at once (L-BFGS, batched over frames):

- a confidence-weighted robust (Geman-McClure) reprojection error of the model's landmarks;
- bone directions against MediaPipe's 3D world landmarks (scale-free: only directions are used,
  expressed in the camera frame, so depth ambiguities of the 2D term are resolved);
- the floor: no landmark below the plane, and the lowest foot point on it (the person stands);
- priors: shape near the mean adult, pose near a relaxed standing pose, elbows and knees bending
  only about their hinge and only forwards;
- temporal smoothness (velocity and acceleration of the landmarks), and soles on the floor
  that do not slide.

The optimisation starts from a robust per-clip placement: each frame's heading from the hip and
shoulder lines of MediaPipe's world landmarks (upright on the floor), the body's scale and each
frame's position from one linear least-squares reprojection of the rest-pose landmarks under the
floor constraint, median-filtered over time; a first stage then fits the root to the legs alone.
Frames without a detection, or whose detection is inconsistent with the rest of the clip (a
false detection elsewhere in the image), are interpolated from their neighbours, fitted with a
low weight, and flagged in :attr:`InitialMotion.interpolated`.

Frames: world z-up (metres), OpenCV camera (``T_cw`` world-to-camera), pixels with centres at
integer (x=col, y=row).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import roma
import torch

from arthoi.body.base import BodyModel, BodyParams
from arthoi.config import BodyFitConfig
from arthoi.errors import ArthoiError, SceneError
from arthoi.perception.keypoints import (LANDMARK_NAMES, LIMB_BONES, Keypoints, LandmarkMap,
                                         landmark_map)
from arthoi.runtime import torch_threads

MOTION_FORMAT = "arthoi.initial_motion/1"
_L = {n: i for i, n in enumerate(LANDMARK_NAMES)}
# Landmarks fitted in 2D; the face and the hand tips get lower weights (config).
_FACE = [_L[n] for n in LANDMARK_NAMES[:11]]
_HAND = [_L[f"{s}_{f}"] for s in ("left", "right") for f in ("pinky", "index", "thumb")]
_BODY = [i for i in range(len(LANDMARK_NAMES)) if i not in _FACE + _HAND]
_LEGS = [_L[f"{s}_{f}"] for s in ("left", "right")
         for f in ("hip", "knee", "ankle", "heel", "foot_index")]


@dataclass
class InitialMotion:
    """A body motion for the clip, in the world frame.

    Attributes:
        params: body parameters for T frames (one shape).
        joints: [T, J, 3] world joint positions (metres), ordered as ``joint_names``.
        joint_names: [J] the body model's joint names.
        keypoints2d_error_px: [T] mean distance (pixels) between the fitted model's projected
            landmarks and the keypoints it was fitted to (confident body landmarks); NaN where
            there were none (e.g. an imported motion).
        interpolated: [T] bool, the frame had no (trusted) detection and was filled from its
            neighbours.
        model: body model name ("anny", "smplx").
        source: what produced it ("mediapipe", "gvhmr").
        timings: seconds spent per stage.
    """

    params: BodyParams
    joints: np.ndarray
    joint_names: list[str]
    keypoints2d_error_px: np.ndarray
    interpolated: np.ndarray
    model: str
    source: str = "mediapipe"
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    def save(self, path: str | Path) -> None:
        """Write an .npz with keys ``format``, ``model``, ``source``, ``global_orient`` [T, 3],
        ``transl`` [T, 3], ``body_pose`` [T, J-1, 3], ``shape`` [S], ``joints`` [T, J, 3],
        ``joint_names`` [J], ``keypoints2d_error_px`` [T], ``interpolated`` [T] (all world frame,
        metres, axis-angle in the model's convention)."""
        from arthoi.io import write_npz

        write_npz(path, format=np.array(MOTION_FORMAT), model=np.array(self.model),
                  source=np.array(self.source), **self.params.to_numpy(),
                  joints=self.joints.astype(np.float32), joint_names=np.array(self.joint_names),
                  keypoints2d_error_px=self.keypoints2d_error_px.astype(np.float32),
                  interpolated=self.interpolated.astype(bool))

    @classmethod
    def load(cls, path: str | Path) -> "InitialMotion":
        path = Path(path)
        keys = ("global_orient", "transl", "body_pose", "shape", "joints", "joint_names",
                "keypoints2d_error_px", "interpolated", "model")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in keys if k not in z.files]
                if missing:
                    raise SceneError(path, f"not an initial motion: missing {', '.join(missing)}")
                d = {k: z[k] for k in z.files}
        except SceneError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise SceneError(path, f"cannot read initial motion ({e.__class__.__name__})") from None
        t, j = d["joints"].shape[:2] if d["joints"].ndim == 3 else (-1, -1)
        if (t < 0 or d["global_orient"].shape != (t, 3) or d["transl"].shape != (t, 3)
                or d["body_pose"].shape != (t, j - 1, 3) or d["joint_names"].shape != (j,)
                or d["interpolated"].shape != (t,) or d["keypoints2d_error_px"].shape != (t,)):
            raise SceneError(path, "inconsistent array shapes in initial motion")
        params = BodyParams(*(torch.from_numpy(d[k].astype(np.float32)) for k in
                              ("global_orient", "transl", "body_pose", "shape")))
        return cls(params, d["joints"].astype(np.float32), [str(n) for n in d["joint_names"]],
                   d["keypoints2d_error_px"].astype(np.float32), d["interpolated"].astype(bool),
                   str(d["model"]), str(d["source"]) if "source" in d else "mediapipe")


# --- per-model rig: which joints the fit moves, and the relaxed pose -------------------------


@dataclass
class FitRig:
    """Model-specific choices of the fit.

    Attributes:
        free: names of the joints whose rotation is optimised (others stay at rest).
        free_index: [K] their positions in ``body_pose`` (joint index - 1).
        relaxed: [K, 3] axis-angle of the relaxed standing pose (the pose prior's mean).
        prior_weight: [K] pose-prior weight per free joint (stiff spine, free limbs).
        hinges: (free slot, unit axis [3] in the joint's parameter frame, min and max angle)
            for elbows and knees: they bend about that axis, one way only.
        limb_joints: the 12 limb joints MediaPipe constrains (shoulders, elbows, wrists, hips,
            knees, ankles), for evaluation.
        sole_ids: [S] vertices spread over both soles: the body's lowest points when standing
            (the floor terms use them).
    """

    free: list[str]
    free_index: torch.Tensor
    relaxed: torch.Tensor
    prior_weight: torch.Tensor
    hinges: list[tuple[int, torch.Tensor, float, float]]
    limb_joints: list[str]
    sole_ids: torch.Tensor


_ANNY_FREE = {  # joint -> pose-prior weight
    "spine05": 4.0, "spine04": 4.0, "spine03": 4.0, "spine02": 4.0, "spine01": 4.0,
    "neck01": 2.0, "head": 2.0,
    "clavicle.L": 8.0, "clavicle.R": 8.0, "shoulder01.L": 8.0, "shoulder01.R": 8.0,
    "upperarm01.L": 0.2, "upperarm01.R": 0.2, "lowerarm01.L": 0.2, "lowerarm01.R": 0.2,
    "wrist.L": 1.0, "wrist.R": 1.0,
    "upperleg01.L": 0.5, "upperleg01.R": 0.5, "lowerleg01.L": 0.5, "lowerleg01.R": 0.5,
    "foot.L": 1.0, "foot.R": 1.0,
}
_SMPLX_FREE = {
    "spine1": 4.0, "spine2": 4.0, "spine3": 4.0, "neck": 2.0, "head": 2.0,
    "left_collar": 8.0, "right_collar": 8.0, "left_shoulder": 0.2, "right_shoulder": 0.2,
    "left_elbow": 0.2, "right_elbow": 0.2, "left_wrist": 1.0, "right_wrist": 1.0,
    "left_hip": 0.5, "right_hip": 0.5, "left_knee": 0.5, "right_knee": 0.5,
    "left_ankle": 1.0, "right_ankle": 1.0,
}


def _joint_names(body: BodyModel) -> dict[str, str]:
    """Generic limb names -> model joint names."""
    out = {}
    for side, s in (("left", "L"), ("right", "R")):
        if body.name == "anny":
            names = {"shoulder": f"upperarm01.{s}", "elbow": f"lowerarm01.{s}",
                     "wrist": f"wrist.{s}", "hip": f"upperleg01.{s}",
                     "knee": f"lowerleg01.{s}", "ankle": f"foot.{s}"}
        else:
            names = {k: f"{side}_{k}" for k in ("shoulder", "elbow", "wrist", "hip", "knee",
                                                 "ankle")}
        out |= {f"{side}_{k}": v for k, v in names.items()}
    return out


def fit_rig(body: BodyModel) -> FitRig:
    """The free joints, relaxed pose and hinges of ``body`` (Anny or SMPL-X)."""
    if body.name == "anny":
        free, frame = _ANNY_FREE, np.eye(3)  # Anny's local-ref axes are world-aligned
    elif body.name == "smplx":
        from arthoi.body.smplx_model import R_ZUP

        free, frame = _SMPLX_FREE, R_ZUP  # SMPL-X rotations act in its canonical (y-up) axes
    else:
        raise ArthoiError(f"no fitting rig for body model {body.name!r}")
    names = list(free)
    slot = {n: i for i, n in enumerate(names)}
    jn = _joint_names(body)
    with torch.no_grad():
        out = body.forward(body.zero_params(1))
    J = out.joints[0].double().numpy()
    V = out.vertices[0].double().numpy()
    idx = body.joint_index
    soles = []
    for side in ("left", "right"):
        fv = body.foot_vertex_ids(side)
        low = fv[V[fv, 2] < V[fv, 2].min() + 0.01]
        # Spread along the foot (heel to toes): evenly spaced ranks of the forward coordinate.
        order = low[np.argsort(V[low, 1])]
        soles.append(order[np.linspace(0, len(order) - 1, min(8, len(order))).round().astype(int)])
    relaxed = np.zeros((len(names), 3))
    hinges = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        sh, el, wr = (J[idx(jn[f"{side}_{k}"])] for k in ("shoulder", "elbow", "wrist"))
        hp, kn, an = (J[idx(jn[f"{side}_{k}"])] for k in ("hip", "knee", "ankle"))
        # Arms hanging beside the body, slightly out (from the model's rest A- or T-pose).
        arm = (el - sh) / np.linalg.norm(el - sh)
        target = np.array([sgn * 0.15, 0.0, -1.0]) / np.hypot(0.15, 1.0)
        axis = np.cross(arm, target)
        ang = np.arctan2(np.linalg.norm(axis), arm @ target)
        relaxed[slot[jn[f"{side}_shoulder"]]] = frame.T @ (axis / np.linalg.norm(axis) * ang)
        # Hinges, from the rest geometry (facing -y): the forearm bends forwards, the shin
        # backwards, and a positive angle is that bend. Both backends rotate a child in axes
        # that its parent carries (Anny's local-ref: the rest pose's world-aligned axes; SMPL-X:
        # its parent's), so the axis is the rest one whatever the relaxed upper arm does.
        # A joint bent at rest (Anny's elbows) may straighten up to ~6 degrees short of flat.
        for joint, (a0, a1, a2), bend_dir, amax in (
                ("elbow", (sh, el, wr), [0.0, -1.0, 0.0], 2.6),
                ("knee", (hp, kn, an), [0.0, 1.0, 0.0], 2.4)):
            d = (a2 - a1) / np.linalg.norm(a2 - a1)
            a = np.cross(d, bend_dir)
            up = (a1 - a0) / np.linalg.norm(a1 - a0)
            rest_bend = float(np.arccos(np.clip(up @ d, -1.0, 1.0)))
            hinges.append((slot[jn[f"{side}_{joint}"]],
                           torch.tensor(frame.T @ (a / np.linalg.norm(a)), dtype=torch.float32),
                           -max(rest_bend - 0.1, 0.0), amax))
    return FitRig(
        free=names,
        free_index=torch.tensor([idx(n) - 1 for n in names]),
        relaxed=torch.tensor(relaxed, dtype=torch.float32),
        prior_weight=torch.tensor([free[n] for n in names], dtype=torch.float32),
        hinges=hinges,
        limb_joints=[jn[f"{s}_{k}"] for s in ("left", "right")
                     for k in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")],
        sole_ids=torch.tensor(np.concatenate(soles), dtype=torch.long),
    )


# --- the fit --------------------------------------------------------------------------------


def _interp_time(a: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Linear interpolation over time of [T, ...] from the frames where ``ok``; the first and
    last good frames are held beyond the ends."""
    t = np.arange(len(a))
    flat = a.reshape(len(a), -1)
    good = np.nonzero(ok)[0]
    out = np.stack([np.interp(t, good, flat[good, i]) for i in range(flat.shape[1])], 1)
    return out.reshape(a.shape)


def reject_false_detections(keypoints: Keypoints, neighbours: int = 9, max_shift: float = 0.5,
                            max_scale: float = 1.5) -> np.ndarray:
    """[T] bool: detections that are consistent with the clip (False where rejected or missing).

    MediaPipe sometimes "finds" the person on another object for a few frames. A detection is
    rejected when its centre (median of its confident keypoints) lies more than ``max_shift``
    body heights from the median centre of the ``neighbours`` detections nearest in time
    (itself included), or its 2D height differs from theirs by more than ``max_scale`` times.
    Nearest detections, not a fixed window: a burst of false frames amid missed ones is
    judged against the real person's frames around it.
    """
    det = np.asarray(keypoints.detected, bool) & np.isfinite(keypoints.uv).all(axis=(1, 2))
    idx = np.nonzero(det)[0]
    if len(idx) < 3:
        return det
    centre = np.zeros((len(idx), 2))
    height = np.zeros(len(idx))
    for k, t in enumerate(idx):
        ok = keypoints.confidence[t] >= 0.5
        pts = keypoints.uv[t, ok] if ok.sum() >= 4 else keypoints.uv[t]
        centre[k] = np.median(pts, axis=0)
        height[k] = max(float(np.ptp(pts[:, 1])), 1.0)
    keep = det.copy()
    n = min(neighbours, len(idx))
    for k, t in enumerate(idx):
        near = np.argsort(np.abs(idx - t), kind="stable")[:n]
        c, h = np.median(centre[near], axis=0), np.median(height[near])
        if (np.linalg.norm(centre[k] - c) > max_shift * h
                or not 1.0 / max_scale <= height[k] / h <= max_scale):
            keep[t] = False
    return keep


def fill_missing(keypoints: Keypoints, min_confidence: float, interpolated_confidence: float,
                 detected: np.ndarray | None = None):
    """Interpolate frames without a detection from the nearest detected frames.

    Args:
        detected: [T] the detections to trust (default: ``keypoints.detected``).
    Returns:
        uv [T, 33, 2]; confidence [T, 33], zero below ``min_confidence`` and scaled by
        ``interpolated_confidence`` on filled frames; world [T, 33, 3]; interpolated [T] bool.
    Raises:
        ArthoiError: when no frame has a detection.
    """
    det = np.asarray(keypoints.detected if detected is None else detected, bool)
    det = det & np.isfinite(keypoints.uv).all(axis=(1, 2))
    if not det.any():
        raise ArthoiError("no person detected in any frame; cannot fit the body")
    uv, conf, world = keypoints.uv, keypoints.confidence, keypoints.world
    conf = np.where(conf >= min_confidence, conf, 0.0)
    miss = ~det
    if miss.any():
        uv = _interp_time(uv, det)
        conf = _interp_time(conf, det) * np.where(miss, interpolated_confidence, 1.0)[:, None]
    world_ok = det & np.isfinite(world).all(axis=(1, 2))
    if world_ok.any() and not world_ok.all():
        world = _interp_time(world, world_ok)
    return uv.copy(), conf.copy(), world.copy(), miss


def _median_filter(x: np.ndarray, k: int) -> np.ndarray:
    """Running median over time of [T, ...] with an odd window k (edges shrink)."""
    h = k // 2
    return np.stack([np.median(x[max(0, i - h):i + h + 1], axis=0) for i in range(len(x))])


def initial_placement(uv: np.ndarray, conf: np.ndarray, world: np.ndarray, rest_lm: np.ndarray,
                      rest_soles: np.ndarray, root_rest: np.ndarray, K: np.ndarray,
                      T_cw: np.ndarray,
                      floor: tuple[np.ndarray, float], window: int = 9,
                      scale_range: tuple[float, float] = (0.85, 1.2),
                      outlier_px: float = 8.0, smooth_weight: float = 0.5,
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-frame root rotation and position, and the body's scale, from the keypoints and floor.

    Rotation: upright on the floor, turned to MediaPipe's hip and shoulder lines (its world axes
    are the camera's), median-filtered over time. Position and scale: with X_i = s R_t q_i + c_t
    for rest landmarks q_i (relative to the root), the reprojection constraints are linear in
    the camera-frame root y_t = R_cw c_t + t_cw and the scale s; alone they are homogeneous (a
    bigger person farther away looks the same), and the floor, which the lowest sole point of
    each frame touches, fixes the scale. One weighted least-squares solve over the clip (two
    reweighting passes for outliers), then a running median of the positions.

    Args:
        uv, conf, world: [T, 33, 2], [T, 33], [T, 33, 3] keypoints.
        rest_lm: [33, 3] landmarks of the relaxed rest pose (root rotation 0, transl 0).
        rest_soles: [S, 3] sole points of that pose.
        root_rest: [3] the root joint at rest.
        K, T_cw: camera intrinsics and world-to-camera pose.
        floor: (unit normal [3], offset) of the plane n . x = offset.
        window: running-median length (frames).
        scale_range: bounds of the body's scale relative to the mean shape.
        outlier_px: Cauchy scale of the reprojection residuals (pixels).
        smooth_weight: weight of the frame-to-frame root rows (metres^-2 relative to a
            reprojection row).
    Returns:
        global_orient [T, 3] axis-angle, transl [T, 3] root positions (world), scale s.
    """
    R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
    R_wc = R_cw.T
    n, off = np.asarray(floor[0], np.float64), float(floor[1])
    # Upright (the body's rest z axis along the floor normal), turned about the normal so that
    # its left (+x at rest, for Anny and SMPL-X alike) is the person's left in MediaPipe's world
    # landmarks (hips and shoulders). Leaning and bending are left to the pose.
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, n)
    ang = np.arctan2(np.linalg.norm(axis), z @ n)
    R0 = roma.rotvec_to_rotmat(torch.tensor(
        axis / max(np.linalg.norm(axis), 1e-12) * ang)).numpy()
    pairs = [(_L["left_hip"], _L["right_hip"]), (_L["left_shoulder"], _L["right_shoulder"])]
    T = len(uv)
    rots = np.zeros((T, 3, 3))
    x0 = R0[:, 0]
    for t in range(T):
        left = np.zeros(3)
        for a, b in pairs:
            if np.isfinite(world[t, [a, b]]).all():
                left += min(conf[t, a], conf[t, b]) * (world[t, a] - world[t, b])
        left = R_wc @ left
        left -= (left @ n) * n
        if np.linalg.norm(left) < 1e-6:  # no usable torso: keep the previous heading
            rots[t] = rots[t - 1] if t else R0
            continue
        yaw = np.arctan2(np.cross(x0, left) @ n, x0 @ left)
        rots[t] = roma.rotvec_to_rotmat(torch.tensor(n * yaw)).numpy() @ R0
    mean = roma.special_procrustes(torch.tensor(rots.mean(0))).numpy()
    rel = roma.rotmat_to_rotvec(torch.tensor(np.einsum("ij,tjk->tik", mean.T, rots))).numpy()
    rots = np.einsum("ij,tjk->tik", mean,
                     roma.rotvec_to_rotmat(torch.tensor(_median_filter(rel, window))).numpy())

    body = np.array(_BODY)
    xn = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1) @ np.linalg.inv(K).T
    q = rest_lm - root_rest
    N = len(body)
    rows, rhs, wts = [], [], []
    for t in range(T):
        g = q[body] @ (R_cw @ rots[t]).T  # [N, 3] rotated rest landmarks, camera axes
        x, y = xn[t, body, 0], xn[t, body, 1]
        A = np.zeros((2 * N, 3 * T + 1))
        A[:N, 3 * t], A[:N, 3 * t + 2], A[:N, -1] = 1.0, -x, g[:, 0] - x * g[:, 2]
        A[N:, 3 * t + 1], A[N:, 3 * t + 2], A[N:, -1] = 1.0, -y, g[:, 1] - y * g[:, 2]
        rows.append(A)
        rhs.append(np.zeros(2 * N))
        wts.append(np.tile(conf[t, body], 2))
        # The lowest sole point touches the floor: n . (s R q_f + R_wc (y - t_cw)) = off.
        qs = rest_soles - root_rest
        qf = qs[int(np.argmin(qs @ rots[t].T @ n))]
        a = np.zeros((1, 3 * T + 1))
        a[0, 3 * t:3 * t + 3] = R_wc.T @ n
        a[0, -1] = n @ rots[t] @ qf
        rows.append(a)
        rhs.append(np.array([off + n @ R_wc @ t_cw]))
        wts.append(np.array([1.0]))
    # Consecutive root positions stay close (rows sqrt(w) (y_t - y_t-1) = 0): a frame whose
    # keypoints are mostly outliers is held by its neighbours instead of drifting along its rays.
    for t in range(1, T):
        a = np.zeros((3, 3 * T + 1))
        a[:, 3 * t:3 * t + 3], a[:, 3 * t - 3:3 * t] = np.eye(3), -np.eye(3)
        rows.append(a)
        rhs.append(np.zeros(3))
        wts.append(np.full(3, smooth_weight))
    A, b, w0 = np.concatenate(rows), np.concatenate(rhs), np.concatenate(wts)
    kind = np.concatenate([np.full(len(r), k) for r, k in zip(
        rhs, [0, 1] * T + [2] * (T - 1))])  # 0 reprojection, 1 floor, 2 smoothness
    w0[kind == 1] = 10.0  # a hard-ish constraint next to ~20 unit-weight rows per frame
    w = w0.copy()
    for _ in range(4):
        sw = np.sqrt(w)
        sol = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)[0]
        # Reprojection residuals are normalised image errors times depth: Cauchy-reweight
        # them with a scale of ``outlier_px`` at the clip's depth.
        r = A @ sol - b
        depth = max(float(np.median(sol[2:-1:3])), 0.5)
        c = depth * outlier_px / float(np.mean(K[[0, 1], [0, 1]]))
        w = w0.copy()
        w[kind == 0] = w0[kind == 0] / (1.0 + (r[kind == 0] / c) ** 2)
    s = float(np.clip(sol[-1], *scale_range))
    if s != sol[-1]:  # re-solve the positions at the clipped scale
        A2, b2 = A[:, :-1], b - A[:, -1] * s
        sw = np.sqrt(w)
        sol = np.append(np.linalg.lstsq(A2 * sw[:, None], b2 * sw, rcond=None)[0], s)
    ycam = sol[:-1].reshape(T, 3)
    if np.median(ycam[:, 2]) <= 0.1:
        raise ArthoiError("cannot place the body in front of the camera from the keypoints; "
                          "check the camera (K, T_cw) and the floor of the scene")
    cs = _median_filter((ycam - t_cw) @ R_wc.T, window)
    go = roma.rotmat_to_rotvec(torch.tensor(rots)).numpy()
    return go, cs + root_rest * s, s


def shape_for_scale(body: BodyModel, scale: float) -> torch.Tensor:
    """A shape whose stature is ``scale`` times the mean shape's (Anny: its "height"
    phenotype, found by interpolation over a few samples); other models keep their mean."""
    shape = body.default_shape().clone()
    if body.name != "anny" or "height" not in body.shape_names:
        return shape
    k = body.shape_names.index("height")
    vals = np.linspace(0.0, 1.0, 6)
    stature = []
    for v in vals:
        p = body.zero_params(1)
        p.shape = shape.clone()
        p.shape[k] = float(v)
        with torch.no_grad():
            z = body.forward(p).vertices[0, :, 2]
        stature.append(float(z.max() - z.min()))
    stature = np.array(stature)
    target = scale * stature[np.argmin(np.abs(vals - float(shape[k])))]
    shape[k] = float(np.interp(target, stature, vals))  # stature grows with "height"
    return shape


def _geman_mcclure(r2: torch.Tensor) -> torch.Tensor:
    return r2 / (1.0 + r2)


def fit_initial_motion(keypoints: Keypoints, camera, body: BodyModel,
                       floor: tuple[np.ndarray, float] = (np.array([0.0, 0.0, 1.0]), 0.0),
                       config: BodyFitConfig | None = None) -> InitialMotion:
    """Fit ``body`` to the clip's keypoints. See the module docstring for the objective.

    Args:
        keypoints: detections for T frames, in the camera's image (pixels, OpenCV convention).
        camera: anything with ``K`` [3, 3], ``T_cw`` [4, 4], ``width``, ``height`` (a scene's
            :class:`~arthoi.scene.format.Camera`).
        body: the body model (Anny or SMPL-X).
        floor: (unit normal [3], offset): the floor plane n . x = offset, world frame.
        config: :class:`BodyFitConfig`.
    Returns:
        :class:`InitialMotion` (world frame).
    """
    cfg = config or BodyFitConfig()
    cfg.validate()
    with torch_threads(cfg.num_threads):
        return _fit(keypoints, camera, body, floor, cfg)


def _fit(keypoints: Keypoints, camera, body: BodyModel, floor, cfg: BodyFitConfig
         ) -> InitialMotion:
    if tuple(keypoints.image_size) != (int(camera.width), int(camera.height)):
        raise ArthoiError(f"keypoints are for a {keypoints.image_size} image but the camera is "
                          f"{camera.width}x{camera.height}")
    timings = {}
    t0 = time.perf_counter()
    trusted = reject_false_detections(keypoints, cfg.outlier_neighbours, cfg.outlier_shift,
                                      cfg.outlier_scale)
    uv_np, conf_np, world_np, interpolated = fill_missing(
        keypoints, cfg.min_landmark_confidence, cfg.interpolated_confidence, trusted)
    T = keypoints.num_frames
    rig = fit_rig(body)
    lmap = landmark_map(body)
    K = np.asarray(camera.K, np.float64)
    T_cw = np.asarray(camera.T_cw, np.float64)
    normal = np.asarray(floor[0], np.float64)
    normal = normal / np.linalg.norm(normal)
    offset = float(floor[1])

    # Relaxed rest landmarks with the mean shape, for the initial placement.
    shape0 = body.default_shape().float()
    p0 = body.zero_params(1)
    p0.body_pose[:, rig.free_index] = rig.relaxed
    n_lm = len(lmap.vertex_ids)
    vids = torch.cat([lmap.vertex_ids, rig.sole_ids])
    with torch.no_grad():
        o0 = body.forward(p0, vertex_ids=vids)
        rest_lm = lmap.apply(o0.joints, o0.vertices[:, :n_lm], o0.joint_frames)[0].double().numpy()
        rest_soles = o0.vertices[0, n_lm:].double().numpy()
        root_rest = o0.joints[0, 0].double().numpy()
    go0, c0, scale = initial_placement(uv_np, conf_np, world_np, rest_lm, rest_soles, root_rest,
                                       K, T_cw, (normal, offset), cfg.placement_window)
    if cfg.fit_shape:
        shape0 = shape_for_scale(body, scale).float()
    timings["placement"] = time.perf_counter() - t0

    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    objective = FitObjective(uv_np, conf_np, world_np, camera, (normal, offset), cfg, rig)

    go = f32(go0).clone().requires_grad_(True)
    tr = f32(c0).clone().requires_grad_(True)
    q = rig.relaxed[None].repeat(T, 1, 1).clone().requires_grad_(True)
    lo, hi = 1e-3, 1 - 1e-3
    shape_logit = torch.logit(shape0.clamp(lo, hi)).clone().requires_grad_(cfg.fit_shape)
    is_phenotype = body.name == "anny"

    def shape_value() -> torch.Tensor:
        return torch.sigmoid(shape_logit) if is_phenotype else shape_logit

    if not is_phenotype:  # SMPL-X betas: unconstrained, start at zero
        shape_logit = shape0.clone().requires_grad_(cfg.fit_shape)

    def params(shape: torch.Tensor) -> BodyParams:
        pose = torch.zeros(T, len(body.joint_names) - 1, 3)
        pose = pose.index_copy(1, rig.free_index, q)
        return BodyParams(go, tr, pose, shape)

    def landmarks(shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[T, 33, 3] landmarks and [T, S, 3] sole points."""
        out = body.forward(params(shape), vertex_ids=vids)
        X = lmap.apply(out.joints, out.vertices[:, :n_lm], out.joint_frames)
        return X, out.vertices[:, n_lm:]

    def loss_terms(shape: torch.Tensor, stage: int) -> dict[str, torch.Tensor]:
        X, soles = landmarks(shape)
        terms = objective.terms(X, soles, q, stage)
        if stage > 0:
            if is_phenotype:
                terms["shape"] = cfg.w_shape * (((shape - 0.5) / cfg.shape_sigma) ** 2).mean()
            else:
                terms["shape"] = cfg.w_shape * (shape ** 2).mean()
        return terms

    def run(stage: int, iters: int, variables: list[torch.Tensor], lr: float) -> dict:
        last = {}

        def closure():
            opt.zero_grad()
            shape = shape_value() if cfg.fit_shape and stage > 0 else shape_value().detach()
            terms = loss_terms(shape, stage)
            loss = sum(terms.values())
            loss.backward()
            last.update(terms)
            return loss

        if cfg.optimizer == "lbfgs":
            opt = torch.optim.LBFGS(variables, lr=1.0, max_iter=iters,
                                    history_size=cfg.lbfgs_history,
                                    line_search_fn="strong_wolfe", tolerance_grad=1e-9,
                                    tolerance_change=1e-12)
            if iters:
                opt.step(closure)
        else:
            opt = torch.optim.Adam(variables, lr=lr)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(iters, 1),
                                                               eta_min=lr * 0.1)
            for _ in range(iters):
                opt.step(closure)
                sched.step()
        return {k: float(v.detach()) for k, v in last.items()}

    t1 = time.perf_counter()
    run(0, cfg.iterations_global, [go, tr], cfg.learning_rate)
    timings["global"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    variables = [go, tr, q] + ([shape_logit] if cfg.fit_shape else [])
    final_terms = run(1, cfg.iterations, variables, cfg.learning_rate)
    timings["pose"] = time.perf_counter() - t2

    if not all(torch.isfinite(v).all() for v in (go, tr, q, shape_logit)):
        raise ArthoiError("the body fit diverged (non-finite parameters); check the camera and "
                          "the keypoints' image size")
    with torch.no_grad():
        shape = shape_value().detach()
        p = params(shape).detach()
        out = body.forward(p)
        X = lmap.apply(out.joints, out.vertices[:, lmap.vertex_ids], out.joint_frames)
        Y = X @ objective.R_cw.T + objective.t_cw
        proj = ((Y @ objective.K.T)[..., :2] / Y[..., 2:].clamp_min(1e-3)).numpy()
    err = np.linalg.norm(proj - uv_np, axis=-1)  # [T, 33]
    ok = conf_np[:, _BODY] >= 0.5
    e = np.where(ok, err[:, _BODY], 0.0).sum(1) / np.maximum(ok.sum(1), 1)
    e = np.where(ok.any(1), e, np.nan)
    timings["total"] = time.perf_counter() - t0
    timings |= {f"loss_{k}": v for k, v in final_terms.items()}
    return InitialMotion(params=p, joints=out.joints.numpy().astype(np.float32),
                         joint_names=list(body.joint_names), keypoints2d_error_px=e,
                         interpolated=interpolated, model=body.name, source="mediapipe",
                         timings=timings)


class FitObjective:
    """The fit's loss over a clip but for the shape prior, as a function of the body's
    landmarks X [T, 33, 3] and sole points [T, S, 3] (world) and the rig's free-joint rotations
    q [T, K, 3]. Stage II keeps it as its human-reconstruction term: the initial motion is
    then where the body rests unless the interaction terms move it.

    Args:
        uv_np, conf_np, world_np: ``fill_missing``'s keypoints [T, 33, 2], their confidences
            [T, 33] and MediaPipe's world landmarks [T, 33, 3] (camera axes).
        floor: (unit normal [3], offset).
    """

    def __init__(self, uv_np: np.ndarray, conf_np: np.ndarray, world_np: np.ndarray, camera,
                 floor: tuple[np.ndarray, float], cfg: BodyFitConfig, rig: FitRig):
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        self.cfg, self.rig = cfg, rig
        self.uv, self.w2d = keypoint_weights(uv_np, conf_np, cfg)
        self.legs = torch.zeros(len(LANDMARK_NAMES))
        self.legs[_LEGS] = 1.0
        self.K = f32(camera.K)
        self.R_cw, self.t_cw = f32(camera.T_cw[:3, :3]), f32(camera.T_cw[:3, 3])
        self.normal, self.offset = f32(floor[0]), float(floor[1])
        self.sigma = cfg.robust_sigma * float(camera.height)
        # MediaPipe bone directions (its world axes are the camera's).
        self.bones = torch.tensor([[_L[a], _L[b]] for a, b in LIMB_BONES])
        world = f32(np.nan_to_num(world_np))
        d = world[:, self.bones[:, 1]] - world[:, self.bones[:, 0]]
        self.mp_dir = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        conf_t = f32(conf_np)
        w = torch.minimum(conf_t[:, self.bones[:, 0]], conf_t[:, self.bones[:, 1]])
        w = w ** cfg.confidence_power
        seen = f32(np.isfinite(world_np).all(-1))[:, self.bones].min(-1).values > 0
        self.w_bone = torch.where(seen, w, torch.zeros_like(w))

    def terms(self, X: torch.Tensor, soles: torch.Tensor, q: torch.Tensor, stage: int = 1
              ) -> dict[str, torch.Tensor]:
        """The loss terms; ``stage`` 0 places the upright body by its legs alone (no bone
        directions, no pose prior: a bent torso must come from the spine and hips in stage 1,
        not from tilting the whole body)."""
        cfg, bi = self.cfg, self.bones
        Y = X @ self.R_cw.T + self.t_cw
        w = self.w2d * self.legs if stage == 0 else self.w2d
        terms = {"kp2d": reprojection_loss(Y, self.uv, w, self.K, self.sigma)}
        if stage > 0:
            d = Y[:, bi[:, 1]] - Y[:, bi[:, 0]]
            d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            err = (self.w_bone * ((d - self.mp_dir) ** 2).sum(-1)).sum()
            terms["bones"] = cfg.w_bones * err / self.w_bone.sum().clamp_min(1e-6)
        h = torch.cat([X, soles], 1) @ self.normal - self.offset  # [T, 33 + S] heights
        terms["floor"] = cfg.w_floor_penetration * torch.relu(-h).pow(2).sum(-1).mean()
        if cfg.floor_contact:
            hs = h[:, X.shape[1]:]
            # Softmax-weighted height: the lowest points dominate, and unlike -T logsumexp(-h/T)
            # it equals h when a flat sole puts many points at one height (no bias).
            lowest = (torch.softmax(-hs / cfg.floor_softmin, -1) * hs).sum(-1)
            terms["contact"] = cfg.w_floor_contact * (lowest ** 2).mean()
        T = X.shape[0]
        if T > 1 and cfg.w_foot_skate > 0:
            terms["skate"] = cfg.w_foot_skate * skate_penalty(soles, self.normal, self.offset,
                                                              cfg.foot_contact_height)
        if T > 2:
            acc = X[2:] - 2 * X[1:-1] + X[:-2]
            vel = X[1:] - X[:-1]
            terms["smooth"] = (cfg.w_acceleration * (acc ** 2).sum(-1).mean()
                               + cfg.w_velocity * (vel ** 2).sum(-1).mean())
        if stage > 0:
            dq = q - self.rig.relaxed
            terms["pose"] = cfg.w_pose * ((dq ** 2).sum(-1) * self.rig.prior_weight).mean()
            terms["limits"] = cfg.w_limits * hinge_penalty(q, self.rig)
        return terms


def keypoint_weights(uv_np: np.ndarray, conf_np: np.ndarray, cfg: BodyFitConfig
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoint targets [T, 33, 2] (NaN -> 0) and their weights [T, 33]: confidence ** power
    times the landmark group's weight, 0 where the keypoint is missing."""
    uv = torch.as_tensor(uv_np, dtype=torch.float32)
    w2d = (torch.as_tensor(conf_np, dtype=torch.float32) ** cfg.confidence_power
           * torch.as_tensor(_landmark_weights(cfg), dtype=torch.float32)[None])
    w2d = torch.where(torch.isfinite(uv).all(-1), w2d, torch.zeros_like(w2d))
    return torch.nan_to_num(uv), w2d


def reprojection_loss(Y: torch.Tensor, uv: torch.Tensor, w: torch.Tensor, K: torch.Tensor,
                      sigma: float) -> torch.Tensor:
    """Weighted mean Geman-McClure reprojection error of camera-frame points Y [T, L, 3]
    against pixels uv [T, L, 2] (weights w [T, L]; ``sigma`` pixels)."""
    proj = (Y @ K.T)[..., :2] / Y[..., 2:].clamp_min(0.05)
    r2 = ((proj - uv) ** 2).sum(-1) / sigma ** 2
    return (w * _geman_mcclure(r2)).sum() / w.sum().clamp_min(1e-6)


def skate_penalty(soles: torch.Tensor, normal: torch.Tensor, offset: float, height: float
                  ) -> torch.Tensor:
    """Mean squared horizontal velocity of sole points [T, S, 3] between frames, gated by
    exp(-h / height) of their height above the floor (detached: no escape upwards)."""
    hs = (soles @ normal - offset).detach()
    gate = torch.exp(-(hs[1:] + hs[:-1]).clamp_min(0) / (2 * height))
    v = soles[1:] - soles[:-1]
    v = v - (v @ normal)[..., None] * normal
    return (gate * (v ** 2).sum(-1)).mean()


def hinge_penalty(q: torch.Tensor, rig: FitRig) -> torch.Tensor:
    """Mean over frames of the elbow/knee hinge violations of free-joint rotations q [T, K, 3]:
    rotation off the hinge axis, over- and back-bending (squared radians)."""
    lim = 0.0
    for slot, axis, amin, amax in rig.hinges:
        r = q[:, slot]
        ang = r @ axis
        off = r - ang[:, None] * axis
        lim = lim + (off ** 2).sum(-1) + torch.relu(amin - ang) ** 2 + torch.relu(ang - amax) ** 2
    return lim.mean()


def _landmark_weights(cfg: BodyFitConfig) -> np.ndarray:
    w = np.ones(len(LANDMARK_NAMES))
    w[_FACE] = cfg.w_face
    w[_HAND] = cfg.w_hand
    return w


def project_landmarks(motion: InitialMotion, body: BodyModel, camera) -> np.ndarray:
    """[T, 33, 2] the motion's landmarks projected into the camera (pixels)."""
    lmap: LandmarkMap = landmark_map(body)
    with torch.no_grad():
        out = body.forward(motion.params, vertex_ids=lmap.vertex_ids)
        X = lmap.from_output(out).double().numpy()
    uv, _ = camera.project(X)
    return uv
