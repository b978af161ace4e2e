"""Whole-clip refinement of the body on the fixed object (SPEC §3.3.3), and the grasp.

Variables: per frame the root rotation and position and the rotations of the fitting rig's
free joints (``perception.body_fit.fit_rig``); the shape stays the initial motion's. Loss:

    L = w_fit L_fit + w_sil L_sil + w_p L_p + w_k L_k + w_c L_c + w_fs L_fs + w_floor L_floor

- L_fit: the initial fit's own objective (``perception.body_fit.FitObjective``: robust 2D
  keypoints, MediaPipe's bone directions, floor, planted soles, landmark smoothness, relaxed
  pose, elbow/knee hinge limits), whose minimum the initial motion is: the other terms move
  the body only as far as the object asks;
- L_sil: sampled body vertices projecting outside the human mask pay their distance to it
  (the object's silhouette counts as mask: it may hide the body);
- L_p: pose, root rotation and root position near the initial motion;
- L_k: for each active hand, the nearest of its vertices to the target (soft minimum);
- L_c: sum over collision vertices of max(0, delta - sdf_obj(v, t)), per frame;
- L_fs: horizontal sole velocity while the sole is on the floor;
- L_floor: sampled body vertices below the floor.

Frames: world (z up), pixels OpenCV.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from arthoi.body.base import BodyModel, BodyParams
from arthoi.config import Stage2Config
from arthoi.perception.body_fit import (
    FitObjective,
    fill_missing,
    fit_rig,
    reject_false_detections,
    skate_penalty,
)
from arthoi.perception.keypoints import landmark_map
from arthoi.runtime import torch_threads
from arthoi.stage2.contacts import HANDS, ContactTargets
from arthoi.stage2.sdf import ObjectSDF


@dataclass
class HumanMotion:
    """The refined body (T frames, world frame).

    Attributes:
        params: body parameters (shape as the initial motion's).
        joints: [T, J, 3]; vertices: [T, V, 3].
        joint_names: [J].
        contacts: [T, 2] bool, hand (left, right) in contact.
        grasp: [T, 2] finger curl (radians) applied to each hand.
        losses: final loss terms; timings: seconds per step.
    """

    params: BodyParams
    joints: np.ndarray
    vertices: np.ndarray
    joint_names: list[str]
    contacts: np.ndarray
    grasp: np.ndarray
    losses: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def _bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Sample img [T, H, W] at pixels uv [T, M, 2] (OpenCV centres) -> [T, M]; clamped."""
    T, H, W = img.shape
    g = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)
    out = torch.nn.functional.grid_sample(img[:, None], g[:, None].clamp(-1, 1),
                                          mode="bilinear", align_corners=True)
    return out[:, 0, 0]


def _outside_distance(masks: np.ndarray) -> np.ndarray:
    """[T, H, W] float32 distance (pixels) from each pixel to the nearest mask pixel."""
    import cv2

    out = np.zeros(masks.shape, np.float32)
    for t, m in enumerate(masks):
        if m.any():
            out[t] = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
    return out


def refine_human(body: BodyModel, motion, keypoints, human_masks: np.ndarray,
                 occluders: np.ndarray, camera, floor: tuple[np.ndarray, float],
                 sdf: ObjectSDF | None, poses: np.ndarray, contacts: ContactTargets,
                 config, body_fit_config) -> HumanMotion:
    """Refine the initial motion (``InitialMotion``) on the object.

    Args:
        human_masks: [T, H, W] bool; occluders: [T, H, W] bool object silhouette per frame.
        floor: (normal [3], offset) plane n.x = offset.
        sdf: the object's signed distance (None: no collision term).
        poses: [T, 4, 4] the part's motion; contacts: from ``find_contacts``.
        config: ``Stage2Config``; body_fit_config: ``BodyFitConfig`` (keypoint weights).
    """
    with torch_threads(config.num_threads):
        return _refine(body, motion, keypoints, human_masks, occluders, camera, floor, sdf,
                       poses, contacts, config, body_fit_config)


def _refine(body, motion, keypoints, human_masks, occluders, camera, floor, sdf, poses,
            contacts, config, body_fit_config) -> HumanMotion:
    t0 = time.perf_counter()
    T = motion.num_frames
    rig = fit_rig(body)
    lmap = landmark_map(body)
    p0 = motion.params
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    rng = np.random.default_rng(0)

    # Vertex sets, skinned in one call: landmarks, soles, collision, silhouette, hands.
    hand_ids = [body.hand_vertex_ids(s) for s in HANDS]
    nv = body.num_vertices
    col = np.unique(np.concatenate([rng.choice(nv, min(config.collision_vertices, nv), False),
                                    *hand_ids]))
    sil = rng.choice(nv, min(config.silhouette_vertices, nv), False)
    # The palm side meets what the hand holds: drawn to the target, a fingertip or the back of
    # the hand would let the hand turn about it.
    touch_ids = [body.palm_vertex_ids(s) for s in HANDS] if config.contact_palm else hand_ids
    groups = [lmap.vertex_ids.numpy(), rig.sole_ids.numpy(), col, sil, *touch_ids]
    offs = np.cumsum([0] + [len(g) for g in groups])
    sl = [slice(int(a), int(b)) for a, b in zip(offs[:-1], offs[1:])]
    vids = torch.as_tensor(np.concatenate(groups), dtype=torch.long)

    # Targets and weights.
    trusted = reject_false_detections(keypoints, body_fit_config.outlier_neighbours,
                                      body_fit_config.outlier_shift,
                                      body_fit_config.outlier_scale)
    uv_np, conf_np, world_np, _ = fill_missing(
        keypoints, body_fit_config.min_landmark_confidence,
        body_fit_config.interpolated_confidence, trusted)
    # The scene loader makes the floor normal unit (scene.format): no second normalisation.
    fit = FitObjective(uv_np, conf_np, world_np, camera, floor, body_fit_config, rig)
    # The fit's camera and floor serve the other terms too.
    Kt, R_cw, t_cw, normal, offset = fit.K, fit.R_cw, fit.t_cw, fit.normal, fit.offset
    dist_out = f32(_outside_distance(human_masks | occluders))
    has_mask = f32(human_masks.reshape(T, -1).any(1))
    P = f32(poses)
    active = torch.as_tensor(contacts.active)
    targets = f32(np.nan_to_num(contacts.targets))
    use_contact = config.use_contact and bool(active.any())
    use_collision = config.use_collision and sdf is not None

    t_turn = time.perf_counter()
    if use_collision and config.turn_hands_out:
        p0 = turn_hands_out(body, p0, sdf, P, config)
    t_turn = time.perf_counter() - t_turn
    go0, tr0 = p0.global_orient.detach().float(), p0.transl.detach().float()
    q0 = p0.body_pose.detach().float()[:, rig.free_index]
    go, tr, q = (x.clone().requires_grad_(True) for x in (go0, tr0, q0))
    base_pose = p0.body_pose.detach().float()
    shape = p0.shape.detach().float()

    def params() -> BodyParams:
        return BodyParams(go, tr, base_pose.index_copy(1, rig.free_index, q), shape)

    def terms() -> dict[str, torch.Tensor]:
        out = body.forward(params(), vertex_ids=vids)
        V = out.vertices
        X = lmap.apply(out.joints, V[:, sl[0]], out.joint_frames)
        L = {f"fit_{k}": config.w_fit * v for k, v in fit.terms(X, V[:, sl[1]], q).items()}
        if config.w_silhouette > 0:
            Ys = V[:, sl[3]] @ R_cw.T + t_cw
            px = (Ys @ Kt.T)[..., :2] / Ys[..., 2:].clamp_min(0.05)
            d2 = (_bilinear(dist_out, px) / config.silhouette_sigma_px) ** 2
            L["silhouette"] = config.w_silhouette * ((d2 / (1 + d2)).mean(1) * has_mask).mean()
        dq = ((q - q0) ** 2).sum(-1) * rig.prior_weight
        L["prior"] = config.w_prior * (
            dq.mean() / config.prior_sigma_rad ** 2
            + ((go - go0) ** 2).sum(-1).mean() / config.prior_sigma_rad ** 2
            + ((tr - tr0) ** 2).sum(-1).mean() / config.prior_sigma_m ** 2)
        if use_contact:
            loss = 0.0
            for k in range(2):
                if not active[:, k].any():
                    continue
                H = V[active[:, k]][:, sl[4 + k]]  # [Tk, Vh, 3]
                d = (H - targets[active[:, k], k][:, None]).norm(dim=-1)
                dmin = -0.005 * torch.logsumexp(-d / 0.005, dim=1)  # soft nearest vertex
                loss = loss + ((dmin.clamp_min(0) / config.contact_sigma_m) ** 2).sum()
            L["contact"] = config.w_contact * loss / active.sum()
        if use_collision:
            L["collision"] = config.w_collision * inside_depth(
                sdf, V[:, sl[2]], P, config.collision_margin_m).mean()
        soles = V[:, sl[1]]
        if config.use_foot_sliding and T > 1:
            L["foot_sliding"] = config.w_foot_sliding * skate_penalty(
                soles, normal, offset, config.foot_contact_height_m / 3)
        h = torch.cat([soles, V[:, sl[2]]], 1) @ normal - offset
        L["floor"] = config.w_floor * torch.relu(-h).pow(2).sum(-1).mean()
        return L

    opt = torch.optim.Adam([go, tr, q], lr=config.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(config.iterations, 1),
                                                       eta_min=config.learning_rate * 0.1)
    last: dict[str, float] = {}
    first: dict[str, float] = {}
    for it in range(config.iterations):
        opt.zero_grad()
        L = terms()
        loss = sum(L.values())
        loss.backward()
        opt.step()
        sched.step()
        last = {k: float(v.detach()) for k, v in L.items()}
        if it == 0:
            first = dict(last)
    timings = {"turn_hands": t_turn, "optimise": time.perf_counter() - t0 - t_turn}
    if not all(torch.isfinite(x).all() for x in (go, tr, q)):
        from arthoi.errors import ArthoiError

        raise ArthoiError("stage II diverged (non-finite body parameters)")

    t1 = time.perf_counter()
    p = params().detach()
    curl = np.zeros((T, 2))
    if config.grasp and sdf is not None and contacts.active.any():
        p, curl = close_fingers(body, p, sdf, poses, contacts.active, config)
    timings["grasp"] = time.perf_counter() - t1
    with torch.no_grad():
        out = body.forward(p)
    return HumanMotion(params=p, joints=out.joints.numpy().astype(np.float32),
                       vertices=out.vertices.numpy().astype(np.float32),
                       joint_names=list(body.joint_names), contacts=contacts.active.copy(),
                       grasp=curl,
                       losses={**{f"initial_{k}": v for k, v in first.items()}, **last},
                       timings=timings)


# --- hands out of the object ---------------------------------------------------------------

def inside_depth(sdf, V: torch.Tensor, poses: torch.Tensor, margin: float) -> torch.Tensor:
    """[T] L_c's sum over the vertices V [T, V, 3] (world) of max(0, margin - sdf), the
    object at poses [T, 4, 4]: how far they are inside it, or within ``margin`` of it."""
    return torch.relu(margin - sdf(V, poses)).sum(1)


@torch.no_grad()
def turn_hands_out(body: BodyModel, params: BodyParams, sdf, poses: torch.Tensor,
                   config: Stage2Config) -> BodyParams:
    """``params`` with each hand that is deeper than ``turn_hands_depth_m`` inside the object
    turned at the wrist to the rotation that leaves the least of it inside (composed with its
    own, a rotation vector within ``turn_hands_max_deg`` in each component); the other joints
    as they were.

    The initial fit places a hand from a few keypoints and its fingers may point into the
    object (box_0: 10 cm into the box top). Left to the whole-clip optimisation, the
    collision term pushes each vertex along its nearest surface's normal, and the arm moves
    (along the line of sight, where the keypoints cannot refute it) instead of the hand
    turning. Each run of deep frames gets one turn, found by a grid search (a coarse grid,
    then a finer one around its best) on the hand's vertices summed over the run's frames at
    their object states (poses [T, 4, 4]); each frame's turn is then the best within the fine
    grid around it, kept near it (``turn_hands_coherence``): turns chosen frame by frame jump
    between unrelated rotations of equal depth (box_0: 20-45° between neighbouring frames),
    and the fit's landmark smoothness then moves the arm to smooth the hand.
    """
    from scipy.spatial.transform import Rotation

    from arthoi.stage2.contacts import _runs

    pose = params.body_pose.detach().clone()
    coarse = np.radians(np.linspace(-config.turn_hands_max_deg, config.turn_hands_max_deg, 7))
    fine = (coarse[1] - coarse[0]) / 4 * np.arange(-2, 3)
    grids = [np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
             for g in (coarse, fine)]
    margin, limit = config.collision_margin_m, np.radians(config.turn_hands_max_deg)
    for side in HANDS:
        ids = torch.as_tensor(body.hand_vertex_ids(side))
        j = body.joint_index(body.hand_joint_names(side)[0]) - 1  # the wrist's body_pose row
        V = body.forward(BodyParams(params.global_orient, params.transl, pose, params.shape),
                         vertex_ids=ids).vertices
        deep = (sdf(V, poses).amin(1) < -config.turn_hands_depth_m).numpy()
        own = Rotation.from_rotvec(pose[:, j].numpy().astype(np.float64))

        def inside(t: int, offsets: np.ndarray) -> np.ndarray:
            """[n] summed depth of the hand's vertices at frame t, turned by each offset."""
            n = len(offsets)
            cand = pose[t].expand(n, -1, -1).clone()
            cand[:, j] = torch.as_tensor((own[t] * Rotation.from_rotvec(offsets)).as_rotvec(),
                                         dtype=pose.dtype)
            shape = params.shape if params.shape.ndim == 1 else params.shape[t].expand(n, -1)
            Vc = body.forward(BodyParams(params.global_orient[t].expand(n, -1),
                                         params.transl[t].expand(n, -1), cand, shape),
                              vertex_ids=ids).vertices
            return inside_depth(sdf, Vc, poses[t].expand(n, -1, -1), margin).numpy()

        for s, e in _runs(deep):
            common = np.zeros(3)
            for grid in grids:
                offsets = np.clip(common + grid, -limit, limit)
                # Among equally good turns the smallest (a tie-breaker: 1 cm of summed depth
                # per radian squared).
                cost = sum(inside(t, offsets) for t in range(s, e)) + 0.01 * (e - s) * (
                    offsets ** 2).sum(1)
                common = offsets[int(np.argmin(cost))]
            offsets = np.clip(common + grids[1], -limit, limit)
            near = config.turn_hands_coherence * ((offsets - common) ** 2).sum(1)
            for t in range(s, e):
                best = offsets[int(np.argmin(inside(t, offsets) + near))]
                pose[t, j] = torch.as_tensor((own[t] * Rotation.from_rotvec(best)).as_rotvec(),
                                             dtype=pose.dtype)
    return BodyParams(params.global_orient, params.transl, pose, params.shape)


# --- the grasp ------------------------------------------------------------------------------

def finger_chains(body: BodyModel, side: str) -> list[list[str]]:
    """The finger joint chains of one hand (root to tip), thumb first."""
    names = body.joint_names
    if body.name == "anny":
        s = "L" if side == "left" else "R"
        chains = [[n for n in (f"finger{f}-{k}.{s}" for k in (1, 2, 3)) if n in names]
                  for f in range(1, 6)]
    else:  # SMPL-X
        chains = [[n for n in (f"{side}_{f}{k}" for k in (1, 2, 3)) if n in names]
                  for f in ("thumb", "index", "middle", "ring", "pinky")]
    return [c for c in chains if c]


def _curl_axes(body: BodyModel, params: BodyParams, side: str) -> dict[str, np.ndarray]:
    """Per finger joint, the rotation axis (in the joint's parameter frame) that closes the
    finger toward the palm: across the knuckles, signed so the fingertip moves palm-wards.

    Assumes the backend rotates a child in axes its rest pose carries (Anny's local-ref
    convention), measured on the model's rest pose."""
    rest = body.zero_params(1)
    rest.shape = params.shape
    with torch.no_grad():
        out = body.forward(rest)
    J = out.joints[0].double().numpy()
    idx = body.joint_index
    chains = finger_chains(body, side)
    bases = [J[idx(c[0])] for c in chains[1:]]
    across = bases[0] - bases[-1]  # index knuckle to little-finger knuckle
    across /= np.linalg.norm(across)
    wrist_names = [n for n in body.joint_names if n in (f"wrist.{'L' if side == 'left' else 'R'}",
                                                       f"{side}_wrist")]
    wrist = J[idx(wrist_names[0])]
    along = np.mean(bases, 0) - wrist
    along /= np.linalg.norm(along)
    axes = {}
    for f, chain in enumerate(chains):
        for name in chain:
            axes[name] = across * (0.5 if f == 0 else 1.0)  # the thumb closes less
    # Which sign closes the hand: the palm faces sgn * along x across (left +1, right -1,
    # as the generator's rig measures it); a small curl must move the middle fingertip there.
    palm_side = np.cross(along, across) * (1.0 if side == "left" else -1.0)
    test = body.zero_params(1)
    test.shape = params.shape
    mid = chains[2]
    for name in mid:
        test.body_pose[0, idx(name) - 1] = torch.as_tensor(across * 0.5, dtype=torch.float32)
    with torch.no_grad():
        moved = body.forward(test).joints[0].double().numpy()
    tip = idx(mid[-1])
    if (moved[tip] - J[tip]) @ palm_side < 0:
        axes = {k: -v for k, v in axes.items()}
    return axes


def close_fingers(body: BodyModel, params: BodyParams, sdf: ObjectSDF, poses: np.ndarray,
                  active: np.ndarray, config) -> tuple[BodyParams, np.ndarray]:
    """Curl each contacting hand's fingers, frame by frame, as far as they go (up to
    ``grasp_max_deg``) before a finger vertex would pass ``collision_margin_m`` into the
    object (or deeper than the open hand already was), or before the hand's nearest vertex
    would be more than ``grasp_keep_contact_m`` farther from the object than with the hand
    open (fingers resting on a flat side must not curl off it); the curl then ramps in and
    out over two frames. Returns the new parameters and the curl [T, 2] (radians)."""
    T = params.num_frames
    levels = np.deg2rad(np.linspace(0.0, config.grasp_max_deg, 9))
    curl = np.zeros((T, 2))
    pose = params.body_pose.clone()
    P = torch.as_tensor(poses, dtype=torch.float32)
    for k, side in enumerate(HANDS):
        if not active[:, k].any():
            continue
        axes = _curl_axes(body, params, side)
        slots = torch.tensor([body.joint_index(n) - 1 for n in axes])
        A = torch.as_tensor(np.stack(list(axes.values())), dtype=torch.float32)  # [F, 3]
        fingers = np.concatenate([body._vertices_of_joints(c) for c in finger_chains(body, side)])
        hand = np.union1d(body.hand_vertex_ids(side), fingers)
        vid = torch.as_tensor(hand, dtype=torch.long)
        is_finger = torch.as_tensor(np.isin(hand, fingers))
        frames = np.nonzero(active[:, k])[0]

        def measure(trial: BodyParams, t: int) -> tuple[float, float]:
            """Deepest finger point and the hand's gap to the object (signed distances)."""
            with torch.no_grad():
                d = sdf(body.forward(trial, vertex_ids=vid).vertices, P[t:t + 1])[0]
            return float(d[is_finger].min()), max(float(d.min()), 0.0)

        for t in frames:
            best = 0.0
            # A finger already inside (the body's own error) may stay as deep.
            depth0, gap0 = measure(BodyParams(params.global_orient[t:t + 1],
                                              params.transl[t:t + 1], pose[t:t + 1],
                                              params.shape), t)
            floor = min(depth0, 0.0) - config.collision_margin_m
            for a in levels[1:]:
                trial = BodyParams(params.global_orient[t:t + 1], params.transl[t:t + 1],
                                   pose[t:t + 1].clone(), params.shape)
                trial.body_pose[0, slots] = pose[t, slots] + a * A
                depth, gap = measure(trial, t)
                if depth < floor or gap > gap0 + config.grasp_keep_contact_m:
                    break
                best = a
            curl[t, k] = best
        # Ramp in and out so the hand closes and opens over a few frames.
        c = curl[:, k].copy()
        for t in np.nonzero(~active[:, k])[0]:  # a holding hand keeps its own, checked curl
            near = [curl[s, k] * (1 - abs(s - t) / 3) for s in range(max(0, t - 2),
                                                                    min(T, t + 3))]
            c[t] = max([c[t]] + near)
        curl[:, k] = c
        pose[:, slots] = pose[:, slots] + torch.as_tensor(curl[:, k], dtype=torch.float32)[
            :, None, None] * A[None]
    return BodyParams(params.global_orient, params.transl, pose, params.shape), curl
