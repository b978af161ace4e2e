"""Object metrics (SPEC §4): rotation error, joint state error, axis direction and position
errors, joint-type accuracy, part-label IoU. Poses are world-frame x(t) = P(t) x(0)."""

from __future__ import annotations

import numpy as np


def _relative(P: np.ndarray) -> np.ndarray:
    """[T, 4, 4] motion relative to frame 0: P(t) P(0)^-1."""
    from arthoi.geometry import invert_se3

    P = np.asarray(P, np.float64)
    return P @ invert_se3(P[0])[None]


def rotation_errors_deg(pred_poses: np.ndarray, gt_poses: np.ndarray) -> np.ndarray:
    """[T] geodesic angle (deg) between the predicted and true rotation of the moving part
    relative to frame 0: arccos((tr(R_p R_g^T) - 1) / 2)."""
    Rp = _relative(pred_poses)[:, :3, :3]
    Rg = _relative(gt_poses)[:, :3, :3]
    tr = np.einsum("tij,tij->t", Rp, Rg)  # tr(R_p R_g^T)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def axis_direction_error_deg(d_pred: np.ndarray, d_gt: np.ndarray) -> float:
    """arccos(|d_p . d_g|) in degrees (sign-agnostic)."""
    a = np.asarray(d_pred, float) / np.linalg.norm(d_pred)
    b = np.asarray(d_gt, float) / np.linalg.norm(d_gt)
    return float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))


def axis_position_error_m(o_pred, d_pred, o_gt, d_gt, parallel_eps: float = 1e-6) -> float:
    """Distance between the two axis lines (metres): |(o_g - o_p) . (d_p x d_g)| / |d_p x d_g|;
    when nearly parallel, |(o_g - o_p) x d_g| (d_g unit)."""
    dp = np.asarray(d_pred, float) / np.linalg.norm(d_pred)
    dg = np.asarray(d_gt, float) / np.linalg.norm(d_gt)
    w = np.asarray(o_gt, float) - np.asarray(o_pred, float)
    n = np.cross(dp, dg)
    nn = np.linalg.norm(n)
    if nn < parallel_eps:
        return float(np.linalg.norm(np.cross(w, dg)))
    return float(abs(w @ n) / nn)


def state_errors(pred_states, d_pred, gt_states, d_gt) -> np.ndarray:
    """[T] |s_p - s_g| per frame, both relative to frame 0 (the asset's state), the predicted
    sign aligned with the true axis (a joint flipped end to end is the same joint).
    Radians or metres, as the states."""
    sp = np.asarray(pred_states, float) - float(pred_states[0])
    sg = np.asarray(gt_states, float) - float(gt_states[0])
    sign = 1.0 if float(np.dot(d_pred, d_gt)) >= 0 else -1.0
    return np.abs(sign * sp - sg)


def part_label_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """|pred & gt| / |pred | gt| of the moving-part Gaussians (1 when both are empty)."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    union = (pred | gt).sum()
    return float((pred & gt).sum() / union) if union else 1.0


def articulation_metrics(pred: dict, gt: dict, pred_labels=None, gt_labels=None) -> dict:
    """Every object metric of one scene.

    Args:
        pred: run articulation ("type", "axis", "pivot", "states", "part_poses").
        gt: ground truth articulation ("type", "axis", "pivot", "states") and "part_poses".
    Returns:
        rotation_error_deg (mean over frames), rotation_error_max_deg, type_correct,
        axis_direction_error_deg / axis_position_error_cm (revolute and prismatic / revolute
        only, when both types have an axis), state_error (deg or cm, when the types agree),
        part_iou.
    """
    out: dict = {"type": pred["type"], "gt_type": gt["type"],
                 "type_correct": pred["type"] == gt["type"]}
    rot = rotation_errors_deg(np.asarray(pred["part_poses"]), np.asarray(gt["part_poses"]))
    out["rotation_error_deg"] = float(rot.mean())
    out["rotation_error_max_deg"] = float(rot.max())
    if pred["type"] == gt["type"] and gt["type"] in ("revolute", "prismatic"):
        out["axis_direction_error_deg"] = axis_direction_error_deg(pred["axis"], gt["axis"])
        err = state_errors(pred["states"], pred["axis"], gt["states"], gt["axis"])
        if gt["type"] == "revolute":
            out["axis_position_error_cm"] = 100 * axis_position_error_m(
                pred["pivot"], pred["axis"], gt["pivot"], gt["axis"])
            out["state_error_deg"] = float(np.degrees(err).mean())
        else:
            out["state_error_cm"] = float(100 * err.mean())
    if pred_labels is not None and gt_labels is not None:
        out["part_iou"] = part_label_iou(pred_labels, gt_labels)
    return out
