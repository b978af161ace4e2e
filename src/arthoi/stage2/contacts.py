"""Interaction frames and 3D hand-contact targets (SPEC §3.3.1-2).

A hand is in contact in a frame when its image region (a disk around its MediaPipe hand
keypoints, within the human mask) covers enough of the Stage-I moving part's rendered mask.
The covered pixels are lifted onto the reconstructed object's surface at that frame (ray-splat
intersection with the part moved by P(t)), so every target lies on the part and, kept in the
part's own frame, moves with it. Frames where the joint state changes must be held by a hand:
if none is seen on the part, the hand nearest its mask is; if no hand is seen at all (hidden
behind the part or the body), the grasp of the nearest frame that has one is kept, fixed on the
part. A run of contact frames extends while the initial hand stays near the held point.
Frames: world; pixels OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from arthoi.geometry import invert_se3

HANDS = ("left", "right")
# MediaPipe landmarks of each hand: wrist, pinky, index, thumb.
_HAND_LANDMARKS = {"left": (15, 17, 19, 21), "right": (16, 18, 20, 22)}


@dataclass
class ContactTargets:
    """Per-frame hand contacts on the moving part (T frames, hands ordered left, right).

    Attributes:
        interaction: [T] bool, interaction candidates (the state changes or a hand is on the
            part).
        active: [T, 2] bool, the hand is in contact.
        targets: [T, 2, 3] world target points (NaN where inactive).
        local: [T, 2, 3] the same points in the part's initial-state frame, P(t)^-1 K(t).
        pixels: [T, 2] hand-on-part pixels seen (0 where the contact was inferred).
    """

    interaction: np.ndarray
    active: np.ndarray
    targets: np.ndarray
    local: np.ndarray
    pixels: np.ndarray


def progress(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[T] mean distance (m) of the part's points [M, 3] from where they are in frame 0, under
    the motion poses [T, 4, 4]: a joint state for any joint type (free bodies included)."""
    X = np.einsum("tij,mj->tmi", poses[:, :3, :3], points) + poses[:, None, :3, 3]
    return np.linalg.norm(X - X[:1], axis=-1).mean(1)


def moving_frames(states: np.ndarray, fraction: float) -> np.ndarray:
    """[T] bool: the state changes by more than ``fraction`` of its range from the previous or
    to the next frame."""
    s = np.asarray(states, float)
    span = float(s.max() - s.min())
    out = np.zeros(len(s), bool)
    if span <= 0:
        return out
    step = np.abs(np.diff(s)) > fraction * span
    out[1:] |= step
    out[:-1] |= step
    return out


def hand_regions(keypoints, human_masks: np.ndarray, scale: float, min_radius: float
                 ) -> np.ndarray:
    """[T, 2, H, W] bool image region of each hand: a disk around its keypoints (radius
    ``scale`` x their spread, at least ``min_radius`` px) within the human mask."""
    T, H, W = human_masks.shape
    out = np.zeros((T, 2, H, W), bool)
    yy, xx = np.mgrid[0:H, 0:W]
    for t in range(T):
        for k, side in enumerate(HANDS):
            ids = list(_HAND_LANDMARKS[side])
            uv = keypoints.uv[t, ids]
            ok = np.isfinite(uv).all(1) & (keypoints.confidence[t, ids] > 0.05)
            if not ok.any():
                continue
            c = uv[ok].mean(0)
            r = max(scale * float(np.linalg.norm(uv[ok] - c, axis=1).max()), min_radius)
            disk = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r * r
            out[t, k] = disk & human_masks[t]
    return out


def _runs(x: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in x [T]."""
    d = np.diff(np.concatenate([[0], x.astype(int), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def clean_runs(x: np.ndarray, min_run: int) -> np.ndarray:
    """Fill gaps shorter than ``min_run`` frames between contacts, then drop contact runs
    shorter than it."""
    x = x.copy()
    runs = _runs(x)
    for (_, e0), (s1, _) in zip(runs[:-1], runs[1:]):
        if s1 - e0 < min_run:
            x[e0:s1] = True
    for s, e in _runs(x):
        if e - s < min_run:
            x[s:e] = False
    return x


def propagate_holds(active: np.ndarray, local: np.ndarray, poses: np.ndarray,
                    hand_joints: np.ndarray, moving: np.ndarray, release_m: float,
                    max_frames: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Carry grasps to frames without image evidence (copies returned).

    - The part moves only while it is held, at a point fixed on the part: a moving frame
      (``moving`` [T]) where no hand is active keeps the grasp of the nearest frame with one.
    - A hand that stays where it held the part still holds it: each contact run extends, both
      ways, by at most ``max_frames``, while the hand (``hand_joints`` [T, 2, 3], world)
      moves less than ``release_m`` farther from the held point than it was at the run's end
      (a hand resting near the part is not holding it for the whole clip).

    Args:
        active: [T, 2] bool; local: [T, 2, 3] held points in the part's frame (finite where
            active); poses: [T, 4, 4] the part's motion.
    """
    active, local = active.copy(), local.copy()
    T = len(active)
    held = np.nonzero(active.any(1))[0]
    if len(held):
        for t in np.nonzero(moving & ~active.any(1))[0]:
            s = held[np.argmin(np.abs(held - t))]
            for k in np.nonzero(active[s])[0]:
                active[t, k], local[t, k] = True, local[s, k]
    for k in range(2):
        for s0, e0 in _runs(active[:, k]):
            for end, step in ((e0 - 1, 1), (s0, -1)):
                X = poses[end, :3, :3] @ local[end, k] + poses[end, :3, 3]
                d0 = np.linalg.norm(hand_joints[end, k] - X)
                t = end + step
                while 0 <= t < T and not active[t, k] and abs(t - end) <= max_frames:
                    Xt = poses[t, :3, :3] @ local[end, k] + poses[t, :3, 3]
                    if np.linalg.norm(hand_joints[t, k] - Xt) - d0 > release_m:
                        break
                    active[t, k], local[t, k] = True, local[end, k]
                    t += step
    return active, local


def find_contacts(obs, camera, gaussians, labels: np.ndarray, poses: np.ndarray,
                  hand_joints: np.ndarray, config, full_view=None) -> ContactTargets:
    """Contact frames and 3D targets.

    Args:
        obs: ``Observations`` (keypoints and human masks are used).
        camera: the scene camera.
        gaussians: the object's Gaussians (initial state, world frame).
        labels: [N] bool Stage-I moving part.
        poses: [T, 4, 4] Stage-I part motion.
        hand_joints: [T, 2, 3] the initial motion's hand centres (left, right), world.
        config: ``Stage2Config``.
        full_view: the whole object rendered with the part moved (``render_object``), if the
            caller has it.
    """
    from arthoi.perception.object_view import render_object
    from arthoi.stage1.pipeline import _backproject, surface_depth

    T = len(poses)
    part = gaussians.subset(labels)
    full = full_view or render_object(gaussians, camera, labels, poses)
    # The part where nothing of the object hides it, grown so the hand's edge meets it.
    visible = full.mask() & (full.part > 0.5)
    kernel = np.ones((2 * config.part_dilate_px + 1,) * 2, np.uint8)
    part_masks = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in visible])
    regions = hand_regions(obs.keypoints, obs.human_masks, config.hand_radius_scale,
                           config.hand_min_radius_px)
    on_part = regions & part_masks[:, None]
    pixels = on_part.reshape(T, 2, -1).sum(-1)
    moving = moving_frames(progress(poses, part.means[::max(len(part) // 500, 1)]),
                           config.state_moving_fraction)
    seen = pixels >= config.min_contact_pixels
    # A moving part is held: by the hand seen on it, else by the hand nearest its mask.
    for t in np.nonzero(moving & ~seen.any(1))[0]:
        if not part_masks[t].any():
            continue
        dist = cv2.distanceTransform((~part_masks[t]).astype(np.uint8), cv2.DIST_L2, 3)
        near = [float(dist[regions[t, k]].min()) if regions[t, k].any() else np.inf
                for k in range(2)]
        if np.isfinite(min(near)):
            seen[t, int(np.argmin(near))] = True
    interaction = moving | seen.any(1)

    rng = np.random.default_rng(0)
    targets = np.full((T, 2, 3), np.nan)
    for t in range(T):
        for k in range(2):
            if not seen[t, k]:
                continue
            ys, xs = np.nonzero(on_part[t, k] if pixels[t, k] else part_masks[t])
            if pixels[t, k] == 0:  # inferred: the part pixels nearest the hand
                c = np.argwhere(regions[t, k]).mean(0)
                order = np.argsort((ys - c[0]) ** 2 + (xs - c[1]) ** 2)
                ys, xs = ys[order[:config.max_lift_pixels]], xs[order[:config.max_lift_pixels]]
            elif len(ys) > config.max_lift_pixels:
                pick = rng.choice(len(ys), config.max_lift_pixels, replace=False)
                ys, xs = ys[pick], xs[pick]
            px = np.stack([xs, ys], 1).astype(np.float64)
            z, hit = surface_depth(gaussians, camera, px, pose_labels=(poses[t], labels))
            good = (hit >= 0) & np.isfinite(z)
            good[good] &= labels[hit[good]]
            if not good.any():
                continue
            X = _backproject(camera, px[good], z[good])
            target = np.median(X, 0)
            toward = camera.center - target
            target = target + config.target_offset_m * toward / np.linalg.norm(toward)
            if np.linalg.norm(target - hand_joints[t, k]) <= config.max_contact_gap_m:
                targets[t, k] = target
    active = np.isfinite(targets).all(-1)
    for k in range(2):
        active[:, k] = clean_runs(active[:, k], config.min_contact_run)
    # In the part's frame a held point does not move: frames of a contact run without a
    # target of their own take the nearest one's.
    inv = invert_se3(np.asarray(poses, np.float64))
    local = np.einsum("tij,tkj->tki", inv[:, :3, :3], targets) + inv[:, None, :3, 3]
    for k in range(2):
        have = np.nonzero(active[:, k] & np.isfinite(local[:, k]).all(-1))[0]
        for t in np.nonzero(active[:, k])[0]:
            if len(have) == 0:
                active[t, k] = False
            elif not np.isfinite(local[t, k]).all():
                local[t, k] = local[have[np.argmin(np.abs(have - t))], k]
    active, local = propagate_holds(active, local, poses, hand_joints, moving,
                                    config.release_distance_m, config.max_hold_frames)
    local[~active] = np.nan
    targets = np.einsum("tij,tkj->tki", poses[:, :3, :3], local) + poses[:, None, :3, 3]
    return ContactTargets(interaction, active, targets, local, pixels * active)
