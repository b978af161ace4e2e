"""Stage I, step 6 (SPEC §3.2.6): the joint that explains the per-frame motions.

Three models are fitted to the per-frame part poses P(t) (world frame, relative to frame 0):

- revolute: one axis a through a pivot p, an angle theta(t): P(t) = rot(a, p, theta(t));
- prismatic: one direction a, a distance d(t): P(t) = trans(d(t) a);
- free: the whole object moves (6-DoF per frame; no static part to attach a joint to).

Each model's residual is the RMS distance, over the part's points and the frames, between the
per-frame pose and the model's pose, as a fraction of the part's size (:func:`choose_joint`).
The pipeline chooses the type with :func:`select_joint`: each model, started from that fit and
re-fitted to every frame's tracks at once, is judged by how well it reprojects them. Then
:func:`refine_joint` re-optimises the chosen joint's own parameters over the whole clip with
the Stage I losses, so the result is a valid articulation by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from arthoi.config import Stage1Config
from arthoi.errors import ArthoiError
from arthoi.geometry import prismatic_pose, revolute_pose
from arthoi.stage1.motion import (MotionData, _lbfgs, binding_losses, project, render_loss,
                                  rotvec_to_matrix, smooth_weight, track_losses)


class ArticulationError(ArthoiError):
    """The video's motion has no valid articulation (no motion, or not one joint)."""


@dataclass
class Joint:
    """A fitted joint (world frame).

    Attributes:
        type: "revolute", "prismatic" or "free".
        axis: [3] unit direction (revolute: rotation axis, right-handed; prismatic: slide).
        pivot: [3] a point on the revolute axis (closest to the part's centre); the part's
            centre for the others.
        states: [T] radians (revolute) or metres (prismatic) relative to frame 0 (state 0 is
            the asset's initial state); zeros for free.
        poses: [T, 4, 4] the part's motion the joint produces, x(t) = P(t) x(0).
        residual: RMS distance (fraction of the part's bounding-box diagonal) between the
            per-frame motion and this joint.
    """

    type: str
    axis: np.ndarray
    pivot: np.ndarray
    states: np.ndarray
    poses: np.ndarray
    residual: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def limits(self) -> tuple[float, float]:
        return float(self.states.min()), float(self.states.max())


def _residual(poses: np.ndarray, model: np.ndarray, pts: np.ndarray, size: float) -> float:
    a = np.einsum("tij,nj->tni", poses[:, :3, :3], pts) + poses[:, None, :3, 3]
    b = np.einsum("tij,nj->tni", model[:, :3, :3], pts) + model[:, None, :3, 3]
    return float(np.sqrt(((a - b) ** 2).sum(-1).mean()) / max(size, 1e-9))


def _signed(axis: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip the axis so that the largest excursion is positive (limits read [0, hi])."""
    if states[np.argmax(np.abs(states))] < 0:
        return -axis, -states
    return axis, states


def _motion_summary(poses: np.ndarray, pts: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The part's size (bounding-box diagonal of pts [M, 3], m), the largest rotation of
    poses [T, 4, 4] (degrees) and its centre's travel per frame [T] (m)."""
    from arthoi.geometry import rotation_angle

    size = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    max_rot = float(np.degrees(rotation_angle(poses[:, :3, :3]).max()))
    centre = pts.mean(0)
    travel = np.linalg.norm(np.einsum("tij,j->ti", poses[:, :3, :3], centre)
                            + poses[:, :3, 3] - centre, axis=1)
    return size, max_rot, travel


def fit_revolute(poses: np.ndarray, pts: np.ndarray, axis: np.ndarray | None = None) -> Joint:
    """A hinge fitted to per-frame poses [T, 4, 4]: its axis the principal direction of
    their rotation vectors (or the given one), the angles their components along it, the
    pivot by least squares."""
    from scipy.spatial.transform import Rotation

    T = len(poses)
    r = Rotation.from_matrix(poses[:, :3, :3]).as_rotvec()
    if axis is None:
        axis = np.linalg.eigh(r.T @ r)[1][:, -1]
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    theta = r @ axis
    axis, theta = _signed(axis, theta)
    centre = pts.mean(0)
    A, b = [], []
    for t in range(T):
        R = revolute_pose(axis, np.zeros(3), theta[t])[:3, :3]
        A.append(np.eye(3) - R)
        b.append(poses[t, :3, 3])
    A.append(1e-3 * axis[None])  # fixes the free position along the axis at the centre's
    b.append(1e-3 * np.array([axis @ centre]))
    pivot = np.linalg.lstsq(np.concatenate(A), np.concatenate(b), rcond=None)[0]
    model = np.stack([revolute_pose(axis, pivot, th) for th in theta])
    return Joint("revolute", axis, pivot, theta, model)


def fit_prismatic(poses: np.ndarray, pts: np.ndarray) -> Joint:
    """A slide fitted to per-frame poses [T, 4, 4] of the part (points pts [M, 3], world):
    its direction the principal one of the part centre's travel, the distances that travel's
    components."""
    centre = pts.mean(0)
    d = np.einsum("tij,j->ti", poses[:, :3, :3], centre) + poses[:, :3, 3] - centre
    axis = np.linalg.eigh(d.T @ d)[1][:, -1]
    dist = d @ axis
    axis, dist = _signed(axis, dist)
    model = np.stack([prismatic_pose(axis, s) for s in dist])
    return Joint("prismatic", axis, centre, dist, model)


def free_joint(poses: np.ndarray, pts: np.ndarray) -> Joint:
    return Joint("free", np.array([0.0, 0.0, 1.0]), pts.mean(0), np.zeros(len(poses)),
                 np.asarray(poses, np.float64).copy())


def choose_joint(poses: np.ndarray, pts: np.ndarray, whole_object: bool,
                 config: Stage1Config = Stage1Config()) -> tuple[Joint, dict]:
    """Fit every model and pick one; returns the joint and the evidence.

    Raises:
        ArticulationError: no single joint explains the motion (both residuals too large).
    """
    size, max_rot, travel = _motion_summary(poses, pts)
    rev, pri = fit_revolute(poses, pts), fit_prismatic(poses, pts)
    rev.residual = _residual(poses, rev.poses, pts, size)
    pri.residual = _residual(poses, pri.poses, pts, size)
    evidence = {
        "revolute_residual": rev.residual, "prismatic_residual": pri.residual,
        "max_rotation_deg": max_rot, "max_travel_m": float(travel.max()),
        "part_size_m": size, "whole_object_moves": bool(whole_object),
    }
    if whole_object:
        joint = free_joint(poses, pts)
        evidence["reason"] = "the whole object moves: a free rigid body"
    elif max_rot < config.prismatic_max_rotation_deg:
        joint = pri
        evidence["reason"] = (f"the part turns at most {max_rot:.1f} deg "
                              f"(< {config.prismatic_max_rotation_deg} deg): it slides")
    else:
        joint = rev if rev.residual <= pri.residual else pri
        evidence["reason"] = (f"{joint.type} explains the motion best (residual "
                              f"{joint.residual:.4f} vs {max(rev.residual, pri.residual):.4f})")
    evidence["type"] = joint.type
    if not whole_object and joint.residual > config.max_joint_residual:
        raise ArticulationError(
            f"the part's motion is not explained by one joint: best residual "
            f"{min(rev.residual, pri.residual):.3f} of the part's size (revolute "
            f"{rev.residual:.3f}, prismatic {pri.residual:.3f}; limit "
            f"{config.max_joint_residual}); largest rotation {max_rot:.1f} deg, travel "
            f"{travel.max() * 100:.1f} cm")
    return joint, evidence


def track_error_px(data: MotionData, joint: Joint) -> float:
    """Median reprojection error (px) of the part's tracks (``data.track_*``) under the
    joint's motion, over their visible frames after the first (inf without any)."""
    errs = []
    with torch.no_grad():
        for t in range(1, data.num_frames):
            vis = data.track_vis[t]
            if not bool(vis.any()):
                continue
            P = torch.as_tensor(joint.poses[t], dtype=torch.float32)
            x = data.track_x[vis] @ P[:3, :3].T + P[:3, 3]
            errs.append((project(data, x) - data.track_px[t, vis]).norm(dim=-1))
    return float(torch.cat(errs).median()) if errs else float("inf")


def _hinge_directions(pts: np.ndarray) -> list[np.ndarray]:
    """Candidate hinge axes (world, z up): vertical, and the two principal horizontal
    directions of the part's points pts [M, 3]."""
    xy = pts[:, :2] - pts[:, :2].mean(0)
    V = np.linalg.eigh(xy.T @ xy)[1]
    return [np.array([0.0, 0.0, 1.0])] + [np.array([V[0, k], V[1, k], 0.0]) for k in (1, 0)]


def select_joint(data: MotionData, poses: np.ndarray, pts: np.ndarray, whole_object: bool,
                 moved: np.ndarray, config: Stage1Config = Stage1Config()
                 ) -> tuple[Joint, dict]:
    """The joint type chosen by how well each joint, fitted in its own parameters to every
    frame's tracks at once, reprojects them (the evidence per-frame poses give is weak: one
    view leaves each frame's pose ambiguous between rotation and translation, a joint over
    the clip is not). Revolute and prismatic are started from the per-frame motion
    (:func:`choose_joint`'s fits) and refined on the tracks (``refine_joint``, render-free);
    the revolute one wins only if it reprojects the tracks better by
    ``revolute_margin_px`` (a hinge whose pivot is far away imitates a slide), or when the
    per-frame motion turns too much to slide. Returns the (unrefined-by-rendering) joint and
    the evidence, which adds each type's median track error.

    Raises:
        ArticulationError: even the better joint leaves the tracks more than
            ``max_track_error_px`` off (no single joint explains the motion).
    """
    if whole_object or not config.use_tracking or len(pts) < 3:
        return choose_joint(poses, pts, whole_object, config)
    size, max_rot, travel = _motion_summary(poses, pts)
    fitted, err = {}, {}
    # A hinge fit from noisy per-frame poses can settle in a poor minimum; it is also started
    # from the hinges people meet (vertical, and along the part's horizontal extents), and the
    # start that reprojects the tracks best is kept.
    starts = [("revolute", fit_revolute(poses, pts))]
    starts += [("revolute", fit_revolute(poses, pts, a)) for a in _hinge_directions(pts)]
    starts.append(("prismatic", fit_prismatic(poses, pts)))
    for kind, j in starts:
        j.residual = _residual(poses, j.poses, pts, size)
        j = refine_joint(data, j, moved, render=False)
        e = track_error_px(data, j)
        if kind not in err or e < err[kind]:
            fitted[kind], err[kind] = j, e
    evidence = {
        "revolute_residual": fitted["revolute"].residual,
        "prismatic_residual": fitted["prismatic"].residual,
        "revolute_track_px": err["revolute"], "prismatic_track_px": err["prismatic"],
        "max_rotation_deg": max_rot, "max_travel_m": float(travel.max()),
        "part_size_m": size, "whole_object_moves": False,
    }
    # Tied, the hinge wins only if the part turns, per frame and as the fitted hinge (a hinge
    # with a far pivot and small angles imitates a slide).
    hinge_turn = float(np.degrees(np.abs(fitted["revolute"].states).max()))
    turns = min(max_rot, hinge_turn) >= config.prismatic_max_rotation_deg
    if err["revolute"] + config.revolute_margin_px <= err["prismatic"]:
        kind = "revolute"
        evidence["reason"] = (f"a hinge reprojects the tracks better ({err['revolute']:.2f} "
                              f"vs {err['prismatic']:.2f} px sliding)")
    elif turns and err["revolute"] <= err["prismatic"]:
        kind = "revolute"
        evidence["reason"] = (f"the part turns {max_rot:.1f} deg and a hinge reprojects the "
                              f"tracks as well ({err['revolute']:.2f} vs "
                              f"{err['prismatic']:.2f} px)")
    else:
        kind = "prismatic"
        evidence["reason"] = (f"a slide reprojects the tracks as well as a hinge "
                              f"({err['prismatic']:.2f} vs {err['revolute']:.2f} px)")
    evidence["type"] = kind
    best = min(err.values())
    if best > config.max_track_error_px:
        raise ArticulationError(
            f"the part's motion is not explained by one joint: fitted to the tracks, a hinge "
            f"leaves them {err['revolute']:.1f} px off and a slide {err['prismatic']:.1f} px "
            f"(limit {config.max_track_error_px} px); largest rotation {max_rot:.1f} deg, "
            f"travel {travel.max() * 100:.1f} cm")
    return fitted[kind], evidence


def _joint_poses(kind: str, u: torch.Tensor, p: torch.Tensor, s: torch.Tensor):
    a = u / u.norm()
    if kind == "revolute":
        R = rotvec_to_matrix(s[:, None] * a)
        t = p - (R @ p[:, None])[..., 0]
    else:
        R = torch.eye(3).expand(len(s), 3, 3)
        t = s[:, None] * a
    return R, t


def _state_smoothness(s: torch.Tensor, sigma: float, order: int) -> torch.Tensor:
    """L_s on the joint states s [T]: mean squared first or second difference over sigma."""
    d = torch.diff(s, n=order if len(s) > order else 1)
    return (d / sigma).pow(2).mean()


def refine_joint(data: MotionData, joint: Joint, moved: np.ndarray, coupling=None,
                 coupled: np.ndarray | None = None, render: bool = True) -> Joint:
    """Re-optimise the joint's own parameters (axis, pivot, one state per frame; state 0 held
    at 0) over the whole clip with the tracks, binding, smoothness and (on a few frames per
    step) rendering losses. Free joints are returned as they are. With a ``coupling`` (the
    single-stage baseline) its per-frame parameters (``coupled`` [T, D], updated in place)
    are optimised too, with its losses. ``render=False`` stops after the render-free fit."""
    c = data.config
    if joint.type == "free" or (c.joint_iterations == 0 and c.joint_track_iterations == 0):
        return joint
    T = data.num_frames
    u = torch.tensor(joint.axis, dtype=torch.float32, requires_grad=True)
    p = torch.tensor(joint.pivot, dtype=torch.float32, requires_grad=True)
    s_free = torch.tensor(joint.states[1:], dtype=torch.float32, requires_grad=True)
    sigma = c.smooth_sigma_rad if joint.type == "revolute" else c.smooth_sigma_m
    w_smooth = smooth_weight(data)
    moved_ids = np.nonzero(moved)[0]
    moved_t = torch.as_tensor(moved_ids)
    if c.use_tracking and c.joint_track_iterations:
        # Render-free first: the tracks of every frame at once constrain the joint's few
        # parameters far better than each frame's six.
        def track_objective(v):
            uu, pp, ss = v[:3], v[3:6], torch.cat([torch.zeros(1), v[6:]])
            R, tr = _joint_poses(joint.type, uu, pp, ss)
            loss = w_smooth * _state_smoothness(ss, sigma, c.smooth_order)
            loss = loss + c.w_tracks * track_losses(data, R, tr)[1:].mean()
            if c.use_binding and c.w_binding > 0 and len(data.pairs) and len(moved_ids):
                loss = loss + c.w_binding * binding_losses(data, R[moved_t],
                                                           tr[moved_t]).mean()
            return loss

        v = _lbfgs(track_objective, torch.cat([u.detach(), p.detach(), s_free.detach()]),
                   c.joint_track_iterations)
        with torch.no_grad():
            u.copy_(v[:3])
            p.copy_(v[3:6])
            s_free.copy_(v[6:])
    params = [u, s_free] + ([p] if joint.type == "revolute" else [])
    iterations = c.joint_iterations if render else 0
    z = None
    if coupling is not None:
        z = torch.tensor(coupled, dtype=torch.float32, requires_grad=True)
        params.append(z)
    opt = torch.optim.Adam(params, lr=c.joint_lr)
    rng = np.random.default_rng(0)
    for _ in range(iterations):
        opt.zero_grad()
        s = torch.cat([torch.zeros(1), s_free])
        R, tr = _joint_poses(joint.type, u, p, s)
        loss = w_smooth * _state_smoothness(s, sigma, c.smooth_order)
        if c.use_tracking and c.w_tracks > 0:
            loss = loss + c.w_tracks * track_losses(data, R, tr)[1:].mean()
        if c.use_binding and c.w_binding > 0 and len(data.pairs) and len(moved_ids):
            loss = loss + c.w_binding * binding_losses(data, R[moved_t], tr[moved_t]).mean()
        if c.use_rendering and c.w_rec > 0 and len(moved_ids):
            k = min(c.joint_render_frames, len(moved_ids))
            pick = rng.choice(moved_ids, size=k, replace=False)
            loss = loss + c.w_rec * sum(render_loss(data, int(t), R[t], tr[t])
                                        for t in pick) / k
        if coupling is not None:
            loss = loss + sum(sum(coupling.loss(t, z[t], R[t], tr[t]).values())
                              for t in range(T)) / T
        loss.backward()
        opt.step()
    if coupling is not None:
        coupled[:] = z.detach().double().numpy()
    with torch.no_grad():
        s = torch.cat([torch.zeros(1), s_free]).double().numpy()
        axis = (u / u.norm()).double().numpy()
        pivot = p.detach().double().numpy()
    axis, s = _signed(axis, s)
    if joint.type == "revolute":
        # Report the pivot as the axis point closest to the part's centre.
        centre = data.centre.double().numpy()
        pivot = pivot + axis * ((centre - pivot) @ axis)
    return with_states(Joint(joint.type, axis, pivot, s, joint.poses, joint.residual,
                             joint.extra), s)


def with_states(joint: Joint, states: np.ndarray) -> Joint:
    """The joint with other states [T] (and the poses they give); axis and pivot kept."""
    make = revolute_pose if joint.type == "revolute" else (
        lambda a, _p, st: prismatic_pose(a, st))
    poses = np.stack([make(joint.axis, joint.pivot, st) for st in states])
    return Joint(joint.type, joint.axis, joint.pivot, np.asarray(states, np.float64), poses,
                 joint.residual, dict(joint.extra))


@torch.no_grad()
def _state_costs(data: MotionData, joint: Joint, t: int, cand: np.ndarray,
                 rendered: bool) -> np.ndarray:
    """The per-frame objective (tracks, binding and, when ``rendered``, rendering) at frame t
    with the part at each joint state of ``cand`` [K]. Returns [K]."""
    c = data.config
    u = torch.as_tensor(joint.axis, dtype=torch.float32)
    p = torch.as_tensor(joint.pivot, dtype=torch.float32)
    R, tr = _joint_poses(joint.type, u, p, torch.as_tensor(cand, dtype=torch.float32))
    out = torch.zeros(len(cand))
    if c.use_tracking and c.w_tracks > 0:
        out += c.w_tracks * track_losses(data, R, tr, torch.full((len(cand),), t))
    if c.use_binding and c.w_binding > 0 and len(data.pairs):
        out += c.w_binding * binding_losses(data, R, tr)
    if rendered:
        out += c.w_rec * torch.stack([render_loss(data, t, R[k], tr[k])
                                      for k in range(len(cand))])
    return out.double().numpy()


def _chain_minimum(cand: np.ndarray, unary: np.ndarray, weight: float) -> np.ndarray:
    """The exact minimiser over one candidate per frame (cand, unary [T, K]) of
    sum_t unary[t, k_t] + weight * sum_t (cand[t, k_t] - cand[t-1, k_t-1])^2 (Viterbi).
    Returns the chosen index per frame [T]."""
    T = len(cand)
    acc = unary[0].copy()
    back = np.zeros(cand.shape, np.int64)
    for t in range(1, T):
        step = acc[None, :] + weight * (cand[t][:, None] - cand[t - 1][None, :]) ** 2
        back[t] = step.argmin(1)
        acc = unary[t] + step.min(1)
    k = np.empty(T, np.int64)
    k[-1] = int(acc.argmin())
    for t in range(T - 1, 0, -1):
        k[t - 1] = back[t, k[t]]
    return k


def _quadratic_polish(states: np.ndarray, cost: np.ndarray, seen: np.ndarray,
                      seen_cost: np.ndarray, weight: float) -> np.ndarray:
    """Sub-grid states from the grid choice: each frame's cost is modelled by the parabola
    through its chosen state ``states`` [T] (cost [T]) and the nearest evaluated states either
    side (``seen``, ``seen_cost`` [T, M]), and the sum of these parabolas plus
    weight * sum_t (s_t - s_{t-1})^2 is minimised exactly (one linear solve), each state kept
    between its two neighbours. A grid choice alone moves by a whole grid step when float
    noise tips one candidate over its neighbour; the parabola's vertex moves with the noise.
    Frame 0, frames at the grid's edge and frames whose parabola is not convex keep their
    grid state."""
    T = len(states)
    lo, hi = states.copy(), states.copy()
    M = np.zeros((T, T))
    rhs = np.zeros(T)
    for t in range(T):
        d = seen[t] - states[t]
        below, above = d < -1e-12, d > 1e-12
        a = 0.0
        if t > 0 and below.any() and above.any():
            i = np.flatnonzero(below)[d[below].argmax()]
            j = np.flatnonzero(above)[d[above].argmin()]
            x = np.array([d[i], 0.0, d[j]])
            a, b, _ = np.polyfit(x, [seen_cost[t, i], cost[t], seen_cost[t, j]], 2)
            lo[t], hi[t] = states[t] + d[i], states[t] + d[j]
        if a <= 1e-12:  # fixed: frame 0, the grid's edge, or no curvature to trust
            M[t, t], rhs[t] = 1.0, states[t]
            continue
        # d/ds of a (s - s_t)^2 + b (s - s_t) + the smoothness with both neighbours
        M[t, t] = 2 * a
        rhs[t] = 2 * a * states[t] - b
        for n in (t - 1, t + 1):
            if 0 <= n < T:
                M[t, t] += 2 * weight
                M[t, n] -= 2 * weight
    return np.clip(np.linalg.solve(M, rhs), lo, hi)


def track_states(data: MotionData, joint: Joint, half: float, steps: int = 41) -> Joint:
    """The joint with each frame's state re-chosen on the tracks (and binding) alone: the best
    of ``steps`` states within ``half`` (rad or m) of the current one; frames without a seen
    track, and frame 0, keep theirs."""
    states = joint.states.copy()
    offsets = np.linspace(-half, half, steps)
    for t in range(1, data.num_frames):
        if not bool(data.track_vis[t].any()):
            continue
        cand = states[t] + offsets
        states[t] = cand[int(_state_costs(data, joint, t, cand, False).argmin())]
    return with_states(joint, states)


def search_states(data: MotionData, joint: Joint, moved: np.ndarray) -> Joint:
    """Re-choose every frame's joint state along the fitted axis by exhaustive 1-D search.

    Gradient steps on the rendering loss stall where it is flat or has a nearer local minimum
    (a door edge-on, a lid half hidden); along the joint a frame's state is one number, so
    the whole per-frame objective (tracks, binding, and rendering on the ``moved`` [T] frames)
    can be evaluated on a grid around the current state (``state_search_deg`` or
    ``state_search_m`` either side, ``state_search_steps`` candidates), and the states of all
    frames chosen together with the smoothness term exactly (:func:`_chain_minimum`). Two
    finer rounds (the choice and its neighbours at a half and a quarter of the coarse
    spacing) narrow it to an eighth of a coarse step, and :func:`_quadratic_polish` sets it
    between the grid points (so float noise in the costs moves it little). Frame 0 stays at state
    0. Free joints and ``state_search_steps`` = 0 return the joint as it is; otherwise the
    states before the search are kept in ``extra["state_search"]["before"]``.
    """
    c = data.config
    T = data.num_frames
    if joint.type == "free" or c.state_search_steps == 0 or T < 2:
        return joint
    half = np.deg2rad(c.state_search_deg) if joint.type == "revolute" else c.state_search_m
    sigma = c.smooth_sigma_rad if joint.type == "revolute" else c.smooth_sigma_m
    weight = smooth_weight(data) / sigma ** 2
    rendered = np.asarray(moved, bool) & (c.use_rendering and c.w_rec > 0)
    states = joint.states.copy()
    step = 2 * half / (c.state_search_steps - 1)
    chosen = None  # each frame's cost at ``states``, known after the first round
    seen_s, seen_cost = [], []  # every evaluated (state, cost), [T] per round
    # The coarse grid, then the choice and its neighbours at half and a quarter of its
    # spacing (the coarse choice is the grid point nearest the best state).
    for offsets in (np.linspace(-half, half, c.state_search_steps),
                    np.array([-step, 0, step]) / 2, np.array([-step, 0, step]) / 4):
        cand = states[:, None] + offsets[None, :]
        cand[0] = 0.0
        unary = np.zeros(cand.shape)
        new = np.ones(len(offsets), bool) if chosen is None else offsets != 0
        for t in range(1, T):
            unary[t, new] = _state_costs(data, joint, t, cand[t, new], bool(rendered[t]))
            if chosen is not None:
                unary[t, ~new] = chosen[t]
        seen_s.append(cand[:, new])
        seen_cost.append(unary[:, new])
        k = _chain_minimum(cand, unary, weight)
        states = cand[np.arange(T), k]
        chosen = unary[np.arange(T), k]
    states = _quadratic_polish(states, chosen, np.concatenate(seen_s, 1),
                               np.concatenate(seen_cost, 1), weight)
    out = with_states(joint, states)
    out.extra["state_search"] = {"before": joint.states.tolist()}
    return out


__all__ = ["ArticulationError", "Joint", "choose_joint", "fit_prismatic", "fit_revolute",
           "free_joint", "refine_joint", "search_states", "select_joint", "track_error_px",
           "track_states",
           "with_states"]
