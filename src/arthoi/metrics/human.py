"""Human-object interaction metrics (SPEC §4): Contact% (2 cm, and the CHOIS-style 5 cm
variant), Penetration% (by vertices and by frames), foot sliding (CHOIS), smoothness (jerk)
and MPJPE. Everything is in the world frame, metres in, the units named by each function out.

The object enters as signed-distance callables ``sdf(t, X [M, 3]) -> [M]`` (metres, negative
inside) giving the object (or its moving part) at its frame-``t`` state, so the same metrics
serve ground-truth geometry and reconstructions.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

SDF = Callable[[int, np.ndarray], np.ndarray]


def contact_percent(hand_points: np.ndarray, part_sdf: SDF, frames: np.ndarray,
                    threshold: float = 0.02) -> float:
    """Percentage of the interaction ``frames`` ([T] bool) in which the closest of the hand
    points [T, M, 3] (both hands' vertices) lies within ``threshold`` of the moving part's
    surface (|sdf| <= threshold). NaN when there is no interaction frame."""
    idx = np.nonzero(np.asarray(frames, bool))[0]
    if len(idx) == 0:
        return float("nan")
    hit = [float(np.abs(part_sdf(int(t), hand_points[t])).min()) <= threshold for t in idx]
    return 100.0 * float(np.mean(hit))


def penetration(vertices: np.ndarray, object_sdf: SDF, deep: float = 0.02
                ) -> tuple[float, float]:
    """(mean over frames of the percentage of body vertices [T, V, 3] inside the object
    (sdf < 0), percentage of frames with a vertex deeper than ``deep``)."""
    share, deep_frames = [], []
    for t in range(len(vertices)):
        d = object_sdf(t, vertices[t])
        share.append(float((d < 0).mean()))
        deep_frames.append(bool((d < -deep).any()))
    return 100.0 * float(np.mean(share)), 100.0 * float(np.mean(deep_frames))


def foot_sliding_cm(foot_joints: np.ndarray, heights: np.ndarray, floor_normal=(0.0, 0.0, 1.0),
                    floor_offset: float = 0.0) -> float:
    """CHOIS foot sliding (cm per frame). foot_joints [T, F, 3] (e.g. both ankles and toes),
    heights [F] the height limit H of each (ankle 0.08 m, toe 0.04 m). For each joint, over
    the frame pairs (t, t+1) where its height h(t) above the floor is below H, the horizontal
    displacement weighted by (2 - 2^(h/H)) is summed and divided by the number of frames T;
    the result is the mean over the joints."""
    n = np.asarray(floor_normal, float)
    n = n / np.linalg.norm(n)
    X = np.asarray(foot_joints, float)
    h = X @ n - floor_offset  # [T, F]
    step = X[1:] - X[:-1]
    step = step - (step @ n)[..., None] * n
    disp = np.linalg.norm(step, axis=-1)  # [T-1, F]
    H = np.asarray(heights, float)[None]
    low = h[:-1] < H
    w = 2.0 - 2.0 ** (h[:-1] / H)
    per_joint = np.where(low, np.abs(disp * w), 0.0).sum(0) / len(X)
    return 100.0 * float(per_joint.mean())


def jerk(joints: np.ndarray, fps: float) -> float:
    """Mean jerk magnitude (m/s^3) of joints [T, J, 3]: third finite difference times fps^3."""
    X = np.asarray(joints, float)
    if len(X) < 4:
        return float("nan")
    j = X[3:] - 3 * X[2:-1] + 3 * X[1:-2] - X[:-3]
    return float(np.linalg.norm(j, axis=-1).mean() * fps ** 3)


def mpjpe_cm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean per-joint position error (cm) of [T, J, 3] joints, world frame, no alignment."""
    return 100.0 * float(np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=-1).mean())
