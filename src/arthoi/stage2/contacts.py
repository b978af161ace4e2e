"""Interaction frames and 3D hand-contact targets (SPEC §3.3.1-2).

The part moves only while a hand holds it, at a point fixed on the part. For each grasp (a run
of frames where the Stage-I joint state changes), each hand's candidate held point is lifted
from the image onto the reconstructed object: the pixels where the hand's region (a disk
around its MediaPipe hand keypoints, within the human mask) covers the part's rendered mask,
or the part pixels nearest the hand when it is hidden, intersected with the part moved by
P(t) and taken back to the part's frame (median over the grasp). A hand holds the part when
its keypoints follow that point's projection while the part moves (``hold_evidence``):
overlap in the image alone is not enough, a hand hanging in front of a door overlaps it
without holding it. Of the hands near their held points in 3D (the initial motion's hand
within ``hold_gap_m``), the one that follows most of the point's motion holds, unless it
follows no better than a hand that stays still (a few pixels of Stage-I jitter after the part
stopped, which no hand made, ``hold_max_error``); the other too
when it also follows closely, within the keypoints' noise (a box carried in two hands);
neither when its held point travels far more than the initial motion's hand (a Stage-I
motion the hand did not make; across the line of sight only when the hand is hidden, its
depth a guess). A hand clearly seen in front of the part grips it where it would touch it
along its lines of sight (``first_touch``), not at the surface seen behind it.
A hold spans the grasp, trimmed where the hand has left the point and extended while it stays
there (approach and release) in the image and, in the initial motion, in 3D. Targets are the
held points moved with the part. Frames: world; pixels OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from arthoi.geometry import invert_se3

HANDS = ("left", "right")
# MediaPipe landmarks of each hand: wrist, pinky, index, thumb.
_HAND_LANDMARKS = {"left": (15, 17, 19, 21), "right": (16, 18, 20, 22)}


@dataclass
class ContactTargets:
    """Per-frame hand contacts on the moving part (T frames, hands ordered left, right).

    Attributes:
        interaction: [T] bool, interaction candidates (the state changes or a hand holds).
        active: [T, 2] bool, the hand is in contact.
        targets: [T, 2, 3] world target points (NaN where inactive): the held point moved
            by P(t), ``target_offset_m`` toward the camera.
        local: [T, 2, 3] the held points on the part's surface in its initial-state frame
            (NaN where inactive).
        pixels: [T, 2] hand-on-part pixels seen in active frames (0 where the hand was hidden).
        grasps: per grasp, its frames, each hand's evidence (``hold_evidence``'s following
            error, pixels followed and the held point's travel), the hands that hold, and
            those refused with the reason.
    """

    interaction: np.ndarray
    active: np.ndarray
    targets: np.ndarray
    local: np.ndarray
    pixels: np.ndarray
    grasps: list[dict] = field(default_factory=list)


def progress(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[T] mean distance (m) of the part's points [M, 3] from where they are in frame 0, under
    the motion poses [T, 4, 4]: a joint state for any joint type (free bodies included)."""
    X = np.einsum("tij,mj->tmi", poses[:, :3, :3], points) + poses[:, None, :3, 3]
    return np.linalg.norm(X - X[:1], axis=-1).mean(1)


def moving_frames(states: np.ndarray, fraction: float, half_window: int = 1) -> np.ndarray:
    """[T] bool: the median state over frames t..t+h differs from that over t-h..t (h =
    ``half_window``) by more than ``fraction`` of the state's range per frame (times h + 1).
    A solved state jittering about a still part leaves the medians alike; motion, a sudden
    push included, moves one away from the other. At the clip's ends a window keeps its h + 1
    frames, shifted inside the clip: a median of fewer is one frame's outlier (Stage I's
    drawer_1: a last frame 3.7 cm off, with nothing moving in the video)."""
    s = np.asarray(states, float)
    T = len(s)
    span = float(s.max() - s.min()) if T else 0.0
    out = np.zeros(T, bool)
    if span <= 0:
        return out
    h = int(half_window)
    last = max(T - h - 1, 0)  # the last start of a whole window
    for t in range(T):
        b, a = min(max(t - h, 0), last), min(t, last)
        before, after = np.median(s[b:b + h + 1]), np.median(s[a:a + h + 1])
        out[t] = abs(after - before) > fraction * span * (h + 1)
    return out


def hand_regions(keypoints, human_masks: np.ndarray, scale: float, min_radius: float,
                 centres: np.ndarray | None = None) -> np.ndarray:
    """[T, 2, H, W] bool image region of each hand: a disk around its keypoints (radius
    ``scale`` x their spread, at least ``min_radius`` px) within the human mask, centred on
    ``centres`` [T, 2, 2] (pixels) where given and finite, else on the keypoints' centre."""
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
            if centres is not None and np.isfinite(centres[t, k]).all():
                c = centres[t, k]
            disk = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r * r
            out[t, k] = disk & human_masks[t]
    return out


def hand_centres_2d(keypoints, min_confidence: float = 0.05
                    ) -> tuple[np.ndarray, np.ndarray]:
    """[T, 2, 2] image centre of each hand's keypoints (NaN where none is confident) and
    [T, 2] their mean confidence."""
    T = keypoints.uv.shape[0]
    out = np.full((T, 2, 2), np.nan)
    confidence = np.zeros((T, 2))
    for k, side in enumerate(HANDS):
        ids = list(_HAND_LANDMARKS[side])
        uv, conf = keypoints.uv[:, ids], keypoints.confidence[:, ids]
        ok = np.isfinite(uv).all(-1) & (conf > min_confidence)
        confidence[:, k] = np.where(ok, conf, 0.0).mean(1)
        for t in np.nonzero(ok.any(1))[0]:
            out[t, k] = uv[t, ok[t]].mean(0)
    return out, confidence


def _across_sight(d: np.ndarray, X: np.ndarray, eye: np.ndarray | None) -> np.ndarray:
    """Displacements d [n, 3] at points X [n, 3] (or one point [3]); with a camera centre
    ``eye`` [3], only their part across the line of sight from it to X (None: d)."""
    if eye is None:
        return d
    ray = X - eye
    ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    return d - (d * ray).sum(-1, keepdims=True) * ray


def _travel(X: np.ndarray, eye: np.ndarray | None = None) -> float:
    """Farthest distance (m) of the points X [n, 3] (world) from X[0]; with a camera centre
    ``eye`` [3], only the displacement across the line of sight from it to X[0]."""
    return float(np.linalg.norm(_across_sight(X - X[0], X[0], eye), axis=1).max())


def _gap(X: np.ndarray, H: np.ndarray, eye: np.ndarray | None = None) -> float:
    """Median distance (m) from the points X [n, 3] to the hand positions H [n, 3] (world);
    with a camera centre ``eye`` [3], only across each line of sight from it to X."""
    return float(np.median(np.linalg.norm(_across_sight(H - X, X, eye), axis=1)))


def _runs(x: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in x [T]."""
    d = np.diff(np.concatenate([[0], x.astype(int), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def grasp_runs(moving: np.ndarray, max_gap: int) -> list[tuple[int, int]]:
    """[start, end) of each grasp: runs of moving frames, joined across still gaps of at most
    ``max_gap`` frames (the hand holds a door it pauses)."""
    out: list[list[int]] = []
    for s, e in _runs(moving):
        if out and s - out[-1][1] <= max_gap:
            out[-1][1] = e
        else:
            out.append([s, e])
    return [(int(s), int(e)) for s, e in out]


def hold_evidence(camera, poses: np.ndarray, point: np.ndarray, centres: np.ndarray,
                  start: int, end: int, noise_px: float) -> dict:
    """How well a hand follows a point fixed on the part while it moves.

    Over the grasp's frames where the hand is detected, with o the median offset from the
    point's projection p(t) to the hand's centre h(t) and p̄ the median projection:
    ``error`` = Σ |h - p - o| / (Σ |p - p̄| + n noise), the worst third of the frames left out
    (a holding hand hidden behind the part for a while, its keypoints guessed, still counts).
    A hand that holds has error near 0; one that stays still, 1, wherever it is; one that
    moves otherwise, more. Neither the offset between the hand's centre and the point nor
    the frame the grasp starts at matters. ``followed`` = mean over the same frames of
    |p - p̄| - |h - p - o| (pixels): how much of the point's image motion the hand went
    along with; a point near the hinge barely moves, so a hand beside it follows little
    however still it is. ``offset_px`` = mean |h - p - o| over those frames: within the
    keypoints' noise for a hand that holds, whatever the point's motion.

    Args:
        poses: [T, 4, 4] the part's motion; point: [3] in the part's initial-state frame.
        centres: [T, 2] the hand's image centre (NaN where not detected).
        start, end: the grasp's frames [start, end).
        noise_px: the keypoints' own noise.

    Returns a dict: ``error``; ``followed``; ``travel`` (pixels the point's projection moves
    over the grasp); ``residual`` [T] |h - p - o| (inf where the hand is not detected),
    which ``hold_span`` uses.
    """
    X = np.einsum("tij,j->ti", poses[:, :3, :3], point) + poses[:, :3, 3]
    uv, _ = camera.project(X)
    seen = np.nonzero(np.isfinite(centres[start:end]).all(1))[0] + start
    travel = float(np.linalg.norm(uv[start:end] - uv[start], axis=1).max())
    residual = np.full(len(uv), np.inf)
    if len(seen) < max(2, (end - start) // 2):  # hidden most of the grasp: no evidence
        return {"error": np.inf, "followed": -np.inf, "offset_px": np.inf, "travel": travel,
                "residual": residual}
    offset = np.median(centres[seen] - uv[seen], axis=0)
    found = np.isfinite(centres).all(1)
    residual[found] = np.linalg.norm(centres[found] - uv[found] - offset, axis=1)
    spread = np.linalg.norm(uv[seen] - np.median(uv[seen], axis=0), axis=1)
    keep = np.argsort(residual[seen])[:max(2, int(np.ceil(len(seen) * 2 / 3)))]
    r, m = residual[seen][keep], spread[keep]
    return {"error": float(r.sum() / (m.sum() + len(keep) * noise_px)),
            "followed": float((m - r).mean()), "offset_px": float(r.mean()),
            "travel": travel, "residual": residual}


def hold_span(residual: np.ndarray, start: int, end: int, release_px: float,
              max_frames: int, clear: np.ndarray | None = None,
              close: np.ndarray | None = None) -> tuple[int, int]:
    """The frames a hand holds, from a grasp [start, end) and its residual
    (``hold_evidence``): first the grasp's ends are trimmed while the hand is seen clearly
    (``clear`` [T] bool; every frame when None) more than ``release_px`` beyond its median
    residual over the grasp (a part whose reconstructed motion drifts on after the hand let
    go; a hand hidden behind the part, its keypoints guessed, is not evidence that it let
    go), and while the hand is not near the point in 3D (``close`` [T] bool, if given: a
    hidden hand that left a part whose reconstructed motion goes on); then the hold grows,
    at each end the trimming left where it was, while the hand stays at the held point, its
    residual at most ``release_px`` above the hold's at that end, for at most ``max_frames``
    frames each way, and while it is near the point in 3D (a hand coming toward the camera
    onto the handle stays on its image long before it arrives); a frame where the hand is
    not seen ends it."""
    T = len(residual)
    close = np.ones(T, bool) if close is None else close
    grasp = (start, end)
    while end - start > 1 and not close[start]:
        start += 1
    while end - start > 1 and not close[end - 1]:
        end -= 1
    inside = residual[start:end][np.isfinite(residual[start:end])]
    if len(inside):
        limit = float(np.median(inside)) + release_px
        clear = np.ones(T, bool) if clear is None else clear
        while end - start > 1 and clear[start] and not residual[start] <= limit:
            start += 1
        while end - start > 1 and clear[end - 1] and not residual[end - 1] <= limit:
            end -= 1
    s, e = start, end
    # An end the trimming moved stays: the residual creeping up frame by frame would let
    # the extension walk back over the frames the trimming took (box_0's left hand).
    near = residual[start:start + 3] if start == grasp[0] else np.empty(0)
    near = near[np.isfinite(near)]
    if len(near):
        limit = float(np.median(near)) + release_px
        while s > 0 and start - s < max_frames and residual[s - 1] <= limit and close[s - 1]:
            s -= 1
    far = residual[max(start, end - 3):end] if end == grasp[1] else np.empty(0)
    far = far[np.isfinite(far)]
    if len(far):
        limit = float(np.median(far)) + release_px
        while e < T and e - end < max_frames and residual[e] <= limit and close[e]:
            e += 1
    return s, e


def first_touch(eye: np.ndarray, X: np.ndarray, tree, radius: float, step: float = 0.005,
                reach: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Where a hand seen in front of a surface touches it.

    Along each line of sight from ``eye`` [3] to X [M, 3] (the surface seen behind the hand),
    the first point within ``radius`` of the surface (points in ``tree``, a cKDTree) is where
    a hand that thick lying on the surface would be; the held point is the surface point
    nearest it. Seen face on this is X itself; at a grazing angle (a hand on a box's top
    seen from the side) the surface behind the hand lies far beyond the grip.

    Returns the held points [M, 3] and the directions [M, 3] from them toward the hand.
    """
    d = X - eye
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    back = np.arange(0.0, reach + step, step)  # distance before X along the line of sight
    S = X[:, None] - back[None, :, None] * u[:, None]
    dist, idx = tree.query(S.reshape(-1, 3))
    near = (dist.reshape(len(X), -1) <= radius) & (back[None] < length[:, None])
    near[:, 0] = True
    k = near.shape[1] - 1 - np.argmax(near[:, ::-1], axis=1)  # the farthest from X
    rows = np.arange(len(X))
    held = np.where((k == 0)[:, None], X, tree.data[idx.reshape(len(X), -1)[rows, k]])
    out = S[rows, k] - held
    flat = np.linalg.norm(out, axis=1) < 1e-9  # face on: the hand is toward the eye
    out[flat] = -u[flat]
    return held, out


def choose_holders(evidence: list, hand_joints: np.ndarray, config) -> tuple[list, dict]:
    """Which hands hold in one grasp, from each hand's ``hold_evidence`` (None: no held
    point) extended with ``gap`` (m), ``path`` [G, 3] (the held point over the grasp's G
    frames, world), ``eye`` (None for a hand clearly seen) and the initial motion's hand
    centres ``hand_joints`` [G, 2, 3] over the grasp. Returns the holders' indices (0 left,
    1 right) and, per refused hand, why (docs/stage2.md §1)."""
    near = [k for k in range(2)
            if evidence[k] is not None and evidence[k]["gap"] <= config.hold_gap_m]
    refused = {HANDS[k]: (f"its held point moves {evidence[k]['travel']:.1f} px in the "
                          "image, which a still hand follows as well")
               for k in near if evidence[k]["travel"] < config.hold_min_travel_px}
    near = [k for k in near if HANDS[k] not in refused]
    best = max(near, key=lambda k: evidence[k]["followed"], default=None)
    if best is not None and not evidence[best]["error"] < config.hold_max_error:
        refused[HANDS[best]] = (f"it follows the held point no better than a still hand "
                                f"would (error {evidence[best]['error']:.2f})")
        best = None
    holders = [k for k in near if k == best or (
        HANDS[k] not in refused and evidence[k]["error"] <= config.hold_error
        and evidence[k]["offset_px"] <= config.hold_noise_px)]
    for k in holders:
        point_m = _travel(evidence[k]["path"], evidence[k]["eye"])
        hand_m = _travel(hand_joints[:, k], evidence[k]["eye"])
        if point_m > config.hold_travel_ratio * hand_m + config.hold_travel_slack_m:
            refused[HANDS[k]] = (f"the held point travels {point_m:.2f} m while the hand "
                                 f"moves {hand_m:.2f} m")
    return [k for k in holders if HANDS[k] not in refused], refused


def find_contacts(obs, camera, gaussians, labels: np.ndarray, poses: np.ndarray,
                  hand_joints: np.ndarray, config, full_view=None) -> ContactTargets:
    """Contact frames and 3D targets.

    Args:
        obs: ``Observations`` (keypoints and human masks are used).
        camera: the scene camera.
        gaussians: the object's Gaussians (initial state, world frame).
        labels: [N] bool Stage-I moving part.
        poses: [T, 4, 4] Stage-I part motion.
        hand_joints: [T, 2, 3] the initial motion's hand centres (left, right), world: a
            clearly seen hand's image region is centred on its projection, and a held point
            that travels far more than the hand holding it is refused (the object's motion
            is then not what the hand did).
        config: ``Stage2Config``.
        full_view: the whole object rendered with the part moved (``render_object``), if the
            caller has it.
    """
    from arthoi.perception.object_view import render_object
    from arthoi.stage1.pipeline import _backproject, surface_depth

    T = len(poses)
    part = gaussians.subset(labels)
    full = full_view or render_object(gaussians, camera, labels, poses)
    # The part where nothing of the object hides it; grown, so the hand's edge meets it.
    visible = full.mask() & (full.part > 0.5)
    kernel = np.ones((2 * config.part_dilate_px + 1,) * 2, np.uint8)
    part_masks = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in visible])
    centres, confidence = hand_centres_2d(obs.keypoints)
    # A clearly seen hand's region is centred on the fitted body's hand: on the standard
    # suite it lies nearer the true palm than the keypoints' centre for 15 of 16 clear hands
    # (median 1.7-5.7 px against 2.9-8.9 px); a hidden hand's body follows a guessed arm.
    body_uv = camera.project(hand_joints.reshape(-1, 3))[0].reshape(T, 2, 2)
    body_uv[confidence < config.hand_clear_confidence] = np.nan
    regions = hand_regions(obs.keypoints, obs.human_masks, config.hand_radius_scale,
                           config.hand_min_radius_px, body_uv)
    pixels = (regions & part_masks[:, None]).reshape(T, 2, -1).sum(-1)
    moving = moving_frames(progress(poses, part.means[::max(len(part) // 500, 1)]),
                           config.state_moving_fraction, config.moving_window_frames)
    inv = invert_se3(np.asarray(poses, np.float64))
    tree = cKDTree(part.means)
    rng = np.random.default_rng(0)

    def lift(t: int, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The hand's held point at frame t in the part's frame and the unit direction from
        it toward the hand: the part under the hand's region, where the hand touches it along
        those lines of sight (``first_touch``) when the hand is clearly seen (else it may be
        behind the part: the part seen there), or (no such pixels) the visible part pixels
        nearest the hand's centre, within reach; a hand not clearly seen is toward the
        camera."""
        if not np.isfinite(centres[t, k]).all() or not visible[t].any():
            return None
        under = regions[t, k] & visible[t]
        seen = under.sum() >= config.min_contact_pixels
        if seen:
            ys, xs = np.nonzero(under)
            if len(ys) > config.max_lift_pixels:
                pick = rng.choice(len(ys), config.max_lift_pixels, replace=False)
                ys, xs = ys[pick], xs[pick]
        else:
            ys, xs = np.nonzero(visible[t])
            d2 = (xs - centres[t, k, 0]) ** 2 + (ys - centres[t, k, 1]) ** 2
            order = np.argsort(d2)[:config.max_lift_pixels]
            if d2[order[0]] > config.hold_reach_px ** 2:
                return None
            ys, xs = ys[order], xs[order]
        px = np.stack([xs, ys], 1).astype(np.float64)
        z, hit = surface_depth(gaussians, camera, px, pose_labels=(poses[t], labels))
        good = (hit >= 0) & np.isfinite(z)
        good[good] &= labels[hit[good]]
        if not good.any():
            return None
        X = _backproject(camera, px[good], z[good]) @ inv[t, :3, :3].T + inv[t, :3, 3]
        eye = inv[t, :3, :3] @ camera.center + inv[t, :3, 3]
        if seen and confidence[t, k] >= config.hand_clear_confidence:
            X, out = first_touch(eye, X, tree, config.hand_surface_m)
        else:
            out = eye - X
        out = out / np.linalg.norm(out, axis=1, keepdims=True)
        mean_out = out.mean(0)
        return np.median(X, 0), mean_out / max(np.linalg.norm(mean_out), 1e-12)

    active = np.zeros((T, 2), bool)
    local = np.full((T, 2, 3), np.nan)
    grasps = []
    for start, end in grasp_runs(moving, config.grasp_gap_frames):
        evidence = []
        for k in range(2):
            lifts = [x for t in range(max(0, start - 2), end) if (x := lift(t, k)) is not None]
            if not lifts:
                evidence.append(None)
                continue
            point = np.median(np.stack([x[0] for x in lifts]), 0)
            out = np.mean([x[1] for x in lifts], 0)
            ev = hold_evidence(camera, poses, point, centres[:, k], start, end,
                               config.hold_noise_px)
            X = poses[start:end, :3, :3] @ point + poses[start:end, :3, 3]
            # A hand the detector does not see clearly (behind the body) has a guessed depth
            # in the initial motion: only what is across the line of sight is evidence.
            seen = float(np.median(confidence[start:end, k])) >= config.hand_clear_confidence
            eye = None if seen else camera.center
            evidence.append(ev | {"point": point, "out": out / max(np.linalg.norm(out), 1e-12),
                                  "path": X, "eye": eye,
                                  "gap": _gap(X, hand_joints[start:end, k], eye)})
        holders, refused = choose_holders(evidence, hand_joints[start:end], config)
        for k in holders:
            ev = evidence[k]
            X = poses[:, :3, :3] @ ev["point"] + poses[:, :3, 3]
            dist = np.linalg.norm(_across_sight(hand_joints[:, k] - X, X, ev["eye"]), axis=1)
            s, e = hold_span(ev["residual"], start, end, config.release_px,
                             config.max_hold_frames,
                             confidence[:, k] >= config.hand_clear_confidence,
                             dist <= ev["gap"] + config.hold_extend_m)
            active[s:e, k] = True
            local[s:e, k] = evidence[k]["point"] + config.target_offset_m * evidence[k]["out"]
        grasps.append({"frames": [start, end], "holders": [HANDS[k] for k in holders],
                       "refused": refused,
                       "evidence": {HANDS[k]: None if ev is None else {
                           "error": float(ev["error"]), "followed_px": float(ev["followed"]),
                           "offset_px": float(ev["offset_px"]), "gap_m": ev["gap"],
                           "travel_px": float(ev["travel"])}
                           for k, ev in enumerate(evidence)}})
    targets = np.einsum("tij,tkj->tki", poses[:, :3, :3], local) + poses[:, None, :3, 3]
    return ContactTargets(moving | active.any(1), active, targets, local, pixels * active,
                          grasps)
