"""The scripted interaction: joint-state timeline, where the person stands, and the body motion
solved by inverse kinematics through the body model's differentiable forward.

Frames: world, z up. The person faces the object (Anny faces -y at zero yaw). The hand driving
the part is attached to the handle during contact: its palm point follows the grasp point as the
part moves, while the feet stay planted and no body vertex enters the object.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import roma
import torch

from arthoi.body.base import BodyModel, BodyParams
from arthoi.priors.procedural.assets import ProceduralObject
from arthoi.priors.procedural.primitives import Collider, Primitive, TorchSDF


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile on [0, 1] (zero velocity and acceleration at both ends)."""
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


@dataclass
class Timeline:
    """Per-frame script. states [T] joint state; contact [T] bool (hand on the handle);
    t_grasp / t_release: first and last contact frames; release: whether the hand lets go."""

    states: np.ndarray
    contact: np.ndarray
    t_reach: int
    t_grasp: int
    t_release: int
    release: bool


def plan_timeline(obj: ProceduralObject, action: str, frames: int,
                  rng: np.random.Generator) -> Timeline:
    lo, hi = obj.limits
    start, end = (lo, hi) if action in ("open", "push", "pull") else (hi, lo)
    t_reach = int(round(frames * rng.uniform(0.04, 0.1)))
    t_grasp = int(round(frames * rng.uniform(0.26, 0.32)))
    release = bool(rng.random() < 0.5)
    t_release = int(round(frames * rng.uniform(0.74, 0.8))) if release else frames - 1
    # The hand settles on the handle before it pulls, and holds still before it lets go.
    settle = max(2, int(round(0.05 * frames)))
    t_end_motion = (t_release - settle if release
                    else int(round(frames * rng.uniform(0.8, 0.92))))
    t_start_motion = t_grasp + settle
    t = np.arange(frames)
    tau = (t - t_start_motion) / max(t_end_motion - t_start_motion, 1)
    states = start + (end - start) * min_jerk(tau)
    contact = (t >= t_grasp) & (t <= t_release)
    return Timeline(states, contact, t_reach, t_grasp, t_release, release)


def follow_hand(obj: ProceduralObject, tl: Timeline, palms: dict[str, np.ndarray],
                grid: int = 2001, reach_tolerance: float = 0.03) -> Timeline:
    """Re-time the joint states so the part goes where the solved hands took it.

    The script asks the palm to follow the handle; the solved body only approximately does
    (reach, smoothness, collisions). Here the part follows the hand instead: while the hand
    holds the handle, the state is the one whose grasp point lies closest to the palm(s)
    (palms: side -> [T, 3] world palm centres), kept monotone in the scripted direction; before
    the hand starts pulling, after it lets go and while the palm is farther than
    reach_tolerance (m) from the handle's path the part stays still. So the part never moves
    without a hand on it and the hand never lags behind the handle.
    """
    start, end = float(tl.states[0]), float(tl.states[-1])
    if abs(end - start) < 1e-9:
        return tl
    s = np.linspace(start, end, grid)
    P = np.stack([obj.part_pose(x) for x in s])  # [G, 4, 4]
    cost = 0.0
    for g in obj.grasps:
        pt = P[:, :3, :3] @ g.point + P[:, :3, 3]  # [G, 3]
        cost = cost + ((palms[g.side][:, None] - pt[None]) ** 2).sum(-1)  # [T, G]
    k = np.argmin(cost, axis=1)
    best = s[k]
    # A palm that missed the handle (still reaching, or caught beside it) drives nothing: its
    # nearest point on the handle's path can lie far along it.
    near = np.sqrt(cost[np.arange(len(k)), k] / len(obj.grasps)) <= reach_tolerance
    moving = np.abs(tl.states - start) > 1e-6
    first = int(np.argmax(moving)) if moving.any() else len(s)
    states = np.full(len(tl.states), start)
    hold = tl.contact & near & (np.arange(len(states)) >= max(first - 1, tl.t_grasp))
    progress = np.where(hold, (best - start) / (end - start), 0.0)
    progress = np.maximum.accumulate(np.clip(progress, 0.0, 1.0))
    states = start + (end - start) * progress
    return replace(tl, states=states)


def hand_joints(names: list[str]) -> np.ndarray:
    """[J] bool: the forearm, hand and finger joints of a body model's joint names (they may
    move faster than the rest of the body)."""
    return np.array([n.startswith(("lowerarm", "wrist", "finger", "metacarpal")) for n in names])


def max_speeds(joints: np.ndarray, names: list[str], fps: float) -> tuple[float, float]:
    """Fastest speed (m/s) of a body joint and of a hand joint (:func:`hand_joints`) over a
    motion, joints [T, J, 3] (m) at ``fps``."""
    if len(joints) < 2:
        return 0.0, 0.0
    v = np.linalg.norm(np.diff(joints, axis=0), axis=-1).max(0) * fps  # [J]
    hand = hand_joints(names)
    return float(v[~hand].max(initial=0.0)), float(v[hand].max(initial=0.0))


def hold_untouched(states: np.ndarray, touching: np.ndarray) -> np.ndarray:
    """States [T] with every change between frames t-1 and t dropped unless the hand touches
    the handle on both frames (touching [T] bool): the part moves only when it is held."""
    steps = np.diff(states) * (touching[1:] & touching[:-1])
    return states[0] + np.concatenate([[0.0], np.cumsum(steps)])


def thicken_back(prim: Primitive, depth: float) -> Primitive:
    """The panel ``prim`` extended by ``depth`` behind its front face (the face towards +y at
    state 0, where the person stands). A thin door is a weak barrier for a gradient solver: a
    finger past its mid-plane is pushed out of the back. Behind a closed door is the object's
    inside anyway, and an open door's back is no place for a hand holding its front."""
    R = prim.pose[:3, :3]
    k = int(np.argmax(np.abs(R[1])))
    if prim.kind == "cylinder" and k != 2:
        return prim
    size = np.array(prim.size, float)
    size[k] += depth
    pose = prim.pose.copy()
    pose[:3, 3] -= R[:, k] * np.sign(R[1, k]) * depth / 2
    return Primitive(prim.kind, size, pose, prim.material, prim.moving, prim.role)


# --- the body's joints that the solver moves ------------------------------------------------

_FULL = ["spine05", "spine04", "spine03", "spine02", "spine01", "neck01",
         "clavicle.L", "shoulder01.L", "upperarm01.L", "wrist.L",
         "clavicle.R", "shoulder01.R", "upperarm01.R", "wrist.R",
         "upperleg01.L", "foot.L", "upperleg01.R", "foot.R"]
_REG = {"spine05": 1.0, "spine04": 0.5, "spine03": 0.5, "spine02": 0.5, "spine01": 0.5,
        "neck01": 3.0, "clavicle.L": 8.0, "clavicle.R": 8.0, "shoulder01.L": 8.0,
        "shoulder01.R": 8.0, "upperarm01.L": 0.3, "upperarm01.R": 0.3, "wrist.L": 1.0,
        "wrist.R": 1.0, "upperleg01.L": 1.0, "upperleg01.R": 1.0, "foot.L": 1.0, "foot.R": 1.0}


@dataclass
class BodyRig:
    """Model-specific geometry the solver needs, measured once on the rest pose."""

    hinge: dict[str, tuple[np.ndarray, float, float]]  # joint -> (axis, lo, hi), 1-DoF joints
    twist: dict[str, np.ndarray]  # joint -> forearm axis
    palm_ids: dict[str, np.ndarray]  # side -> vertex ids on the palm skin
    sole_ids: np.ndarray  # vertices on the soles
    body_sample_ids: np.ndarray  # vertex subset of the whole body used for collision
    arm_ids: dict[str, np.ndarray]  # side -> every forearm and hand vertex
    hand_ids: dict[str, np.ndarray]
    grip_ids: np.ndarray  # finger and palm vertices: they may wrap the handle
    relaxed: dict[str, np.ndarray]  # joint -> axis-angle of the relaxed standing pose
    floor_height: float  # root height that puts the soles on the floor
    shoulder_offset: dict[str, np.ndarray]  # side -> shoulder position relative to the root
    stature: float = 1.0  # body height / 1.7 m


def build_rig(body: BodyModel, shape: torch.Tensor) -> BodyRig:
    p = body.zero_params(1)
    p.shape = shape
    out = body.forward(p)
    V = out.vertices[0].detach().numpy().astype(np.float64)
    J = out.joints[0].detach().numpy().astype(np.float64)
    idx = body.joint_index
    fwd, back = np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0])
    hinge, twist, palm, hands, shoulder = {}, {}, {}, {}, {}
    relaxed = {}
    for side, s, sgn in (("left", "L", 1.0), ("right", "R", -1.0)):
        e, w = J[idx(f"lowerarm01.{s}")], J[idx(f"wrist.{s}")]
        arm = (w - e) / np.linalg.norm(w - e)
        a = np.cross(arm, fwd)
        hinge[f"lowerarm01.{s}"] = (a / np.linalg.norm(a), 0.0, 2.4)
        twist[f"lowerarm02.{s}"] = arm
        k, hip = J[idx(f"lowerleg01.{s}")], J[idx(f"upperleg01.{s}")]
        leg = (J[idx(f"foot.{s}")] - k) / np.linalg.norm(J[idx(f"foot.{s}")] - k)
        a = np.cross(leg, back)
        hinge[f"lowerleg01.{s}"] = (a / np.linalg.norm(a), 0.0, 2.2)
        # Palm frame: fingers f, across the knuckles s, palm normal (out of the palm skin) n.
        k3, k2, k5 = J[idx(f"finger3-1.{s}")], J[idx(f"finger2-1.{s}")], J[idx(f"finger5-1.{s}")]
        f = (k3 - w) / np.linalg.norm(k3 - w)
        n = np.cross(f, k2 - k5)
        n = sgn * n / np.linalg.norm(n)  # fingers bend towards this side (the palm)
        hv = body.hand_vertex_ids(side)
        hands[side] = hv
        c = w + 0.6 * (k3 - w)
        rel = V[hv] - c
        lateral = np.linalg.norm(rel - (rel @ n)[:, None] * n, axis=1)
        cand = hv[lateral < 0.025]
        depth = (V[cand] - c) @ n
        palm[side] = cand[np.argsort(-depth)[:12]]
        # Relaxed arms: from Anny's A-pose, bring each upper arm down beside the body.
        up = J[idx(f"upperarm01.{s}")]
        arm_dir = (e - up) / np.linalg.norm(e - up)
        target = np.array([sgn * 0.15, 0.0, -1.0])
        target /= np.linalg.norm(target)
        rot_axis = np.cross(arm_dir, target)
        ang = np.arcsin(np.clip(np.linalg.norm(rot_axis), 0, 1))
        relaxed[f"upperarm01.{s}"] = rot_axis / np.linalg.norm(rot_axis) * ang
        shoulder[side] = up - J[0]
    soles = []
    for side in ("left", "right"):
        fv = body.foot_vertex_ids(side)
        soles.append(fv[V[fv, 2] < V[:, 2].min() + 0.012])
    rng = np.random.default_rng(0)
    all_ids = np.arange(body.num_vertices)
    # Collision vertices: a sample of the body, and every vertex of the forearms and hands
    # (they work next to the object's surfaces).
    arms = {}
    for side, s in (("left", "L"), ("right", "R")):
        arm_joints = [j for j, n in enumerate(body.joint_names) if n.endswith(f".{s}")
                      and n.startswith(("lowerarm", "wrist", "finger", "metacarpal"))]
        arms[side] = np.nonzero(np.isin(body.vertex_joint(), arm_joints))[0]
    collide = np.sort(rng.choice(all_ids, size=min(2500, len(all_ids)), replace=False))
    # The fingers wrap the bar; the thumb stays on the near side and collides like the body.
    grip_joints = [j for j, n in enumerate(body.joint_names)
                   if n.startswith(("finger", "metacarpal")) and not n.startswith(
                       ("finger1-", "metacarpal1"))]
    grip = np.nonzero(np.isin(body.vertex_joint(), grip_joints))[0]
    return BodyRig(hinge, twist, palm, np.concatenate(soles), collide, arms, hands, grip, relaxed,
                   float(-V[:, 2].min() - J[0, 2]), shoulder,
                   float((V[:, 2].max() - V[:, 2].min()) / 1.7))


@dataclass
class Placement:
    position: np.ndarray  # [2] root xy
    yaw: float  # rotation about z; 0 faces -y


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def choose_placement(obj: ProceduralObject, targets: dict[str, np.ndarray], rig: BodyRig,
                     states: np.ndarray, rng: np.random.Generator, reach: float,
                     ) -> tuple[Placement, float]:
    """Grid-search where to stand so every hand target is within comfortable reach while the
    body stays clear of the object at every state.

    Returns the placement and the largest shoulder-to-target distance it leaves (m), which is
    infinite when no position keeps the body clear of the object.
    """
    from arthoi.priors.procedural.primitives import sdf_numpy

    pts = np.concatenate(list(targets.values()))
    centre = pts[:, :2].mean(0)
    xs = np.arange(-1.3, 1.3001, 0.05)
    ys = np.arange(0.15, 1.6001, 0.05)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    cand = np.stack([X.ravel(), Y.ravel()], 1)
    # Clearance of a body-sized column (probes around the root) from the object at every state.
    probes = []
    for z in (0.1, 0.5, 0.9, 1.3):
        for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            r = 0.2 if z < 0.8 else 0.27  # room to lean forward
            probes.append([r * np.cos(a), r * np.sin(a), z])
    probes = np.array(probes)
    step = max(len(states) // 8, 1)
    clear = np.full(len(cand), np.inf)
    prims = obj.primitives + obj.support
    for s in states[::step].tolist() + [states[-1]]:
        P = obj.part_pose(s)
        q = cand[:, None, :] + probes[None, :, :2]
        q3 = np.concatenate([q, np.broadcast_to(probes[None, :, 2:], q.shape[:2] + (1,))], -1)
        clear = np.minimum(clear, sdf_numpy(prims, q3, P).min(1))
    cost = np.where(clear > 0.05, 0.0, 1e6 * (1.0 + 0.05 - clear))  # clearance first
    worst = np.zeros(len(cand))
    for side, tp in targets.items():
        d = centre - cand
        yaw = np.arctan2(d[:, 0], -d[:, 1])  # R_z(yaw) @ (0, -1) points along d
        c, s = np.cos(yaw), np.sin(yaw)
        off = rig.shoulder_offset[side]
        sh = np.stack([cand[:, 0] + c * off[0] - s * off[1], cand[:, 1] + s * off[0] + c * off[1]],
                      1)
        sh_z = rig.floor_height + off[2]
        # Bending and crouching lower the shoulder by up to ~0.4 m for low handles.
        dz = np.clip(np.abs(tp[None, :, 2] - sh_z) - 0.4 * rig.stature, 0, None)
        dist = np.sqrt(((tp[None, :, :2] - sh[:, None]) ** 2).sum(-1) + dz ** 2)
        cost += (np.clip(dist - reach, 0, None) ** 2).sum(1) * 50
        worst = np.maximum(worst, dist.max(1))
        cost += (np.clip(0.3 - dist, 0, None) ** 2).sum(1) * 50
        horiz = np.sqrt(((tp[None, :, :2] - cand[:, None]) ** 2).sum(-1))
        cost += (np.clip(0.3 - horiz, 0, None) ** 2).sum(1) * 20
    cost += 0.05 * rng.random(len(cand))  # break ties differently per seed
    best = int(np.argmin(cost))
    d = centre - cand[best]
    far = float(worst[best]) if clear[best] > 0.05 else float("inf")
    return Placement(cand[best], float(np.arctan2(d[0], -d[1]))), far


@dataclass
class SolveResult:
    params: BodyParams
    palm_error: np.ndarray  # [T] distance (m) from the palm point to its target, contact frames
    min_sdf: np.ndarray  # [T] smallest signed distance of the collision vertices
    timeline: Timeline  # the script re-timed to follow the solved hands (see follow_hand)


def _hand_targets(obj, tl: Timeline, rest_palm: dict[str, np.ndarray]):
    """Per-frame palm targets [T, 3], palm normals [T, 3], bar axes [T, 3] and weights [T]."""
    T = len(tl.states)
    out = {}
    for g in obj.grasps:
        P = np.stack([obj.part_pose(s) for s in tl.states])
        pt = (P[:, :3, :3] @ g.point) + P[:, :3, 3]
        nrm = P[:, :3, :3] @ g.normal
        bar = P[:, :3, :3] @ g.bar_axis
        pos = np.zeros((T, 3))
        w = np.zeros(T)
        orient_w = np.zeros(T)
        h0 = rest_palm[g.side]
        for t in range(T):
            if tl.contact[t]:
                pos[t], w[t], orient_w[t] = pt[t], 1.0, 1.0
            elif tl.t_reach <= t < tl.t_grasp:
                tau = (t - tl.t_reach) / max(tl.t_grasp - tl.t_reach, 1)
                m = min_jerk(np.array(tau))
                bulge = 0.08 * np.sin(np.pi * tau) * (1 - tau) ** 0.3
                pos[t] = h0 + (pt[tl.t_grasp] - h0) * m + nrm[tl.t_grasp] * bulge
                w[t] = 0.6
                orient_w[t] = float(m) * 0.8
            elif t > tl.t_release:
                tau = (t - tl.t_release) / max(T - 1 - tl.t_release, 1)
                m = min_jerk(np.array(min(tau * 1.4, 1.0)))
                pos[t] = pt[tl.t_release] + (h0 - pt[tl.t_release]) * m + nrm[tl.t_release] * (
                    0.08 * np.sin(np.pi * min(tau * 1.4, 1.0)))
                w[t] = 0.4
                orient_w[t] = float(1 - m) * 0.8
        out[g.side] = (pos, nrm, bar, w, orient_w)
    return out


class MotionSolver:
    """Whole-clip inverse kinematics by gradient descent through the body model."""

    def __init__(self, body: BodyModel, rig: BodyRig, obj: ProceduralObject, shape: torch.Tensor):
        self.body, self.rig, self.obj, self.shape = body, rig, obj, shape
        self.names = body.joint_names
        self.sdf = TorchSDF(obj.primitives + obj.support)
        # The solver collides with thicker doors than the exact solid (see thicken_back).
        self.collider = Collider([thicken_back(p, 0.06) if p.role in ("door", "front") else p
                                  for p in obj.primitives + obj.support])
        # Hands may wrap the handle (a 14 mm bar cannot be entered by 1 cm): they collide with
        # everything else.
        self.is_handle = [p.role.startswith("handle") and float(np.min(p.size)) < 0.03
                          for p in obj.primitives + obj.support]
        self.w_orient, self.w_bar, self.w_prior = 2.0, 2.0, 0.2
        if not all(g.wraps for g in obj.grasps):
            # A palm pushing flat on a surface: fingers along it, or their tips dig in.
            self.w_orient, self.w_bar = 100.0, 100.0
        self.lr = 0.03
        self.w_hand = 20000.0
        self.w_hand_collision = 5000.0
        self.w_collision, self.margin, self.hand_margin = 20000.0, 0.01, 0.003
        self.w_head = 5.0
        self.repairs, self.repair_iterations, self.repair_threshold = 2, 40, 0.02
        self.polish_iterations = 60
        # Polish rounds added while a vertex is deeper inside the object than depth_target
        # (m; None: never; the generator sets its penetration tolerance).
        self.extra_polish_rounds, self.depth_target = 2, None
        self.free_fraction = 0.5
        # Joint speed limits (m per frame, [J]; None: none): the other terms are weighted far
        # above the smoothness of the parameters, and alone they let a collision or a reach
        # throw the head or a wrist 0.5-1 m in one frame (10-30 m/s).
        self.speed_cap: torch.Tensor | None = None
        self.w_speed = 1e4
        self.debug = {}

    def limit_speed(self, body_m_s: float, hand_m_s: float, fps: float) -> None:
        """Cap every joint's speed: forearms, hands and fingers at ``hand_m_s`` (a reach), the
        rest of the body at ``body_m_s`` (m/s, at ``fps`` frames per second)."""
        hand = hand_joints(self.names)
        self.speed_cap = torch.as_tensor(np.where(hand, hand_m_s, body_m_s) / fps,
                                         dtype=torch.float32)

    def _assemble(self, v: dict[str, torch.Tensor], T: int) -> BodyParams:
        body = self.body
        J = len(self.names)
        pose = torch.zeros(T, J - 1, 3)
        cols = []
        for name in _FULL:
            cols.append((self.names.index(name) - 1, v[name]))
        for name, (axis, lo, hi) in self.rig.hinge.items():
            ang = lo + (hi - lo) * torch.sigmoid(v[name])
            cols.append((self.names.index(name) - 1, ang[:, None] * torch.tensor(axis, dtype=torch.float32)))
        for name, axis in self.rig.twist.items():
            cols.append((self.names.index(name) - 1, v[name][:, None] * torch.tensor(axis, dtype=torch.float32)))
        index = torch.tensor([c[0] for c in cols])
        values = torch.stack([c[1] for c in cols], dim=1)
        pose = pose.index_copy(1, index, values)
        return BodyParams(v["root_rot"], v["root_t"], pose, self.shape)

    def solve(self, tl: Timeline, placement: Placement, iters: int = 220) -> SolveResult:
        T = len(tl.states)
        rig = self.rig
        yaw = placement.yaw
        root_rot0 = torch.tensor([0.0, 0.0, yaw], dtype=torch.float32)
        root_t0 = torch.tensor([placement.position[0], placement.position[1], rig.floor_height],
                               dtype=torch.float32)
        v: dict[str, torch.Tensor] = {
            "root_rot": root_rot0.repeat(T, 1).clone(), "root_t": root_t0.repeat(T, 1).clone()}
        Ryaw = _yaw_matrix(yaw)
        for name in _FULL:
            init = rig.relaxed.get(name, np.zeros(3))
            v[name] = torch.tensor(Ryaw @ init * 0, dtype=torch.float32).repeat(T, 1).clone()
            if name in rig.relaxed:
                v[name] = torch.tensor(init, dtype=torch.float32).repeat(T, 1).clone()
        for name in rig.hinge:
            v[name] = torch.full((T,), -3.0)
        for name in rig.twist:
            v[name] = torch.zeros(T)
        for k in v:
            v[k].requires_grad_(True)

        active_sides = {g.side for g in self.obj.grasps}
        n_sole, n_palm = len(rig.sole_ids), len(rig.palm_ids["left"])

        def vertex_set(collide_ids: np.ndarray) -> dict:
            """Skinned vertices: [collision set, soles, left palm, right palm]. Fingers and
            palms may touch the handle: they get a thinner margin than the rest of the body."""
            ids = torch.tensor(np.concatenate([collide_ids, rig.sole_ids, rig.palm_ids["left"],
                                               rig.palm_ids["right"]]))
            return {"ids": ids, "n_col": len(collide_ids),
                    "hand_t": torch.tensor(np.isin(collide_ids, rig.grip_ids))}

        # Collision vertices: the body sample plus every vertex of the working forearms and hands.
        cur = vertex_set(np.unique(np.concatenate(
            [rig.body_sample_ids] + [rig.arm_ids[s] for s in sorted(active_sides)])))
        ids, n_col = cur["ids"], cur["n_col"]

        # Rest palm positions (relaxed pose, at the placement) and the planted soles.
        with torch.no_grad():
            p0 = self._assemble({k: x[:1] for k, x in v.items()}, 1)
            out0 = self.body.forward(p0, vertex_ids=ids)
            verts0 = out0.vertices[0].numpy()
        sole0 = torch.tensor(verts0[n_col:n_col + n_sole])
        sole0[:, 2] = torch.clamp(sole0[:, 2], min=0.0)
        rest_palm = {"left": verts0[n_col + n_sole:n_col + n_sole + n_palm].mean(0),
                     "right": verts0[n_col + n_sole + n_palm:].mean(0)}
        targets = _hand_targets(self.obj, tl, rest_palm)
        tgt = {s: tuple(torch.tensor(a, dtype=torch.float32) for a in vals)
               for s, vals in targets.items()}
        part_poses = torch.tensor(np.stack([self.obj.part_pose(s) for s in tl.states]),
                                  dtype=torch.float32)
        reg_w = {name: _REG[name] for name in _FULL}
        active_sides = {g.side for g in self.obj.grasps}
        # The free arm hangs relaxed, not optimised; only a polish round for vertices still
        # inside the object frees its shoulder (see below).
        idle = [k for k in v if k.endswith((".L", ".R")) and k[-1] not in
                {s[0].upper() for s in active_sides} and not k.startswith(("upperleg", "foot",
                                                                             "lowerleg"))]
        swing = [k for k in idle if k.startswith(("clavicle", "shoulder01", "upperarm01"))]
        for k in idle:
            v[k] = v[k].detach()
        opt = torch.optim.Adam([x for k, x in v.items() if k not in idle], lr=self.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters, eta_min=self.lr * 0.1)
        state = {"refresh": True, "active": None, "collide": False}
        free = torch.as_tensor(~tl.contact)  # frames where no hand holds the part
        idx = self.names.index
        def closure():
            opt.zero_grad()
            ids, n_col, hand_t = cur["ids"], cur["n_col"], cur["hand_t"]
            params = self._assemble(v, T)
            out = self.body.forward(params, vertex_ids=ids)
            verts = out.vertices
            loss = 0.0
            # Hands: palm point to target; palm normal against the handle; fingers across the bar.
            for side in active_sides:
                pos, nrm, bar, w, ow = tgt[side]
                sl = slice(n_col + n_sole, n_col + n_sole + n_palm) if side == "left" else slice(
                    n_col + n_sole + n_palm, None)
                palm = verts[:, sl].mean(1)
                s = side[0].upper()
                Jt = out.joints
                wr, k3 = Jt[:, idx(f"wrist.{s}")], Jt[:, idx(f"finger3-1.{s}")]
                k2, k5 = Jt[:, idx(f"finger2-1.{s}")], Jt[:, idx(f"finger5-1.{s}")]
                f = torch.nn.functional.normalize(k3 - wr, dim=-1)
                n = torch.nn.functional.normalize(torch.cross(f, k2 - k5, dim=-1), dim=-1)
                n = n * (-1.0 if side == "right" else 1.0)
                loss = loss + self.w_hand * (w * ((palm - pos) ** 2).sum(-1)).sum()
                loss = loss + self.w_orient * (ow * (1 + (n * nrm).sum(-1))).sum()
                # Fingers lie along the surface, across the bar (never poking into the part).
                loss = loss + self.w_bar * (ow * ((f * bar).sum(-1) ** 2
                                                  + (f * nrm).sum(-1) ** 2)).sum()
                self.debug[side] = ((n * nrm).sum(-1).detach(), (f * bar).sum(-1).detach())
            # Head upright (people look at the handle, they do not throw their head back).
            head_dir = torch.nn.functional.normalize(
                out.joints[:, idx("head")] - out.joints[:, idx("neck01")], dim=-1)
            loss = loss + self.w_head * (1 - head_dir[:, 2]).sum()
            # Feet planted, soles on the floor.
            soles = verts[:, n_col:n_col + n_sole]
            loss = loss + 300.0 * ((soles - sole0) ** 2).sum(-1).mean(1).sum()
            # No body vertex inside the object or the floor. Only vertices near the object
            # (the active set, refreshed every few steps) pay for a differentiable SDF.
            cv = verts[:, :n_col]
            if not state["collide"]:
                pass
            elif state["refresh"]:
                state["active"] = (
                    self.collider.near_pairs(cv[:, ~hand_t], part_poses, 0.05),
                    self.collider.near_pairs(cv[:, hand_t], part_poses, 0.05,
                                             skip=self.is_handle),
                    self.collider.near_pairs(cv[free][:, hand_t], part_poses[free], 0.05))
                state["refresh"] = False
            if state["collide"]:
                loss = loss + self.w_collision * (
                    self.collider.penalty(cv[:, ~hand_t], part_poses, state["active"][0],
                                          self.margin)
                    + self.w_hand_collision / self.w_collision * self.collider.penalty(
                        cv[:, hand_t], part_poses, state["active"][1], self.hand_margin)
                    # A hand that holds nothing keeps the body's berth from every surface.
                    + self.collider.penalty(cv[free][:, hand_t], part_poses[free],
                                            state["active"][2], self.margin))
            loss = loss + 3000.0 * (torch.relu(-cv[..., 2]) ** 2).sum()
            # Posture priors.
            for name in _FULL:
                ref = torch.tensor(rig.relaxed.get(name, np.zeros(3)), dtype=torch.float32)
                scale = reg_w[name]
                if name.startswith(("upperarm01", "wrist")) and name[-1] not in {
                        s[0].upper() for s in active_sides}:
                    scale *= 8.0
                loss = loss + self.w_prior * scale * ((v[name] - ref) ** 2).sum()
            for name in rig.twist:
                loss = loss + 0.02 * (v[name] ** 2).sum()
            for name in rig.hinge:
                loss = loss + 0.002 * (torch.sigmoid(v[name]) ** 2).sum()
            dr = roma.rotvec_composition([v["root_rot"], -root_rot0.expand(T, 3)])
            loss = loss + 0.2 * (dr ** 2).sum()
            pelvis_xy = v["root_t"][:, :2]
            feet_xy = sole0[:, :2].mean(0)
            loss = loss + 20.0 * (torch.relu((pelvis_xy - feet_xy).norm(dim=-1) - 0.12) ** 2).sum()
            if self.speed_cap is not None and T > 1:
                step = (out.joints[1:] - out.joints[:-1]).norm(dim=-1)  # [T-1, J] m/frame
                loss = loss + self.w_speed * (torch.relu(step - self.speed_cap) ** 2).sum()
            # Smooth in time: velocity and acceleration of every parameter.
            for x in v.values():
                if T > 2:
                    acc = x[2:] - 2 * x[1:-1] + x[:-2]
                    loss = loss + 30.0 * (acc ** 2).sum()
                loss = loss + 1.0 * ((x[1:] - x[:-1]) ** 2).sum()
            loss.backward()
            return loss

        def palms() -> dict[str, torch.Tensor]:
            ids, n_col = cur["ids"], cur["n_col"]
            with torch.no_grad():
                out = self.body.forward(self._assemble(v, T), vertex_ids=ids)
            return {side: out.vertices[:, slice(n_col + n_sole, n_col + n_sole + n_palm)
                                       if side == "left" else slice(n_col + n_sole + n_palm,
                                                                    None)].mean(1)
                    for side in active_sides}

        def palm_errors() -> np.ndarray:
            err = np.zeros(T)
            for side, palm in palms().items():
                e = (palm - tgt[side][0]).norm(dim=-1).numpy()
                err = np.maximum(err, np.where(tl.contact, e, 0.0))
            return err

        def step_collide(opt, iterations: int) -> None:
            for it in range(iterations):
                state["refresh"] = it % 8 == 0
                state["collide"] = True
                opt.step(closure)

        # Reach first without collisions (contact with surfaces early on traps the hand on the
        # wrong side), then push the body out of the object from that warm start.
        free_iters = int(self.free_fraction * iters)
        for it in range(iters):
            state["collide"] = it >= free_iters
            state["refresh"] = (it - free_iters) % 8 == 0
            opt.step(closure)
            sched.step()
        # Repair and polish go on with the main optimiser's moments: a fresh Adam's first steps
        # are lr-sized on every parameter of every frame whatever its gradient, which kicked
        # well-solved frames off the handle (the drawer's first attempt: palm 1 -> 15-30 cm).
        def later_opt() -> torch.optim.Optimizer:
            for g in opt.param_groups:
                g["lr"] = self.lr * 0.3
            return opt

        # Repair: frames stuck in a poor local minimum (the hand caught on the wrong side of
        # the moving part) restart from their good neighbours' interpolated pose.
        for _ in range(self.repairs):
            bad = palm_errors() > self.repair_threshold
            if not bad.any() or bad.all():
                break
            good = np.nonzero(~bad)[0]
            with torch.no_grad():
                for x in v.values():
                    if not x.requires_grad:
                        continue
                    flat = x.reshape(T, -1)
                    for t in np.nonzero(bad)[0]:
                        lo, hi = good[good < t], good[good > t]
                        a = lo[-1] if len(lo) else hi[0]
                        b = hi[0] if len(hi) else lo[-1]
                        w = 0.0 if a == b else (t - a) / (b - a)
                        flat[t] = (1 - w) * flat[a] + w * flat[b]
            step_collide(later_opt(), self.repair_iterations)
        # The part follows the hands as solved (the arc they could reach); targets and part
        # poses follow, so the polish below sees the motion the video will show.
        def retime(new_tl: Timeline) -> torch.Tensor:
            tgt.update({s: tuple(torch.tensor(a, dtype=torch.float32) for a in vals)
                        for s, vals in _hand_targets(self.obj, new_tl, rest_palm).items()})
            state["refresh"] = True
            return torch.tensor(np.stack([self.obj.part_pose(s) for s in new_tl.states]),
                                dtype=torch.float32)

        tl = follow_hand(self.obj, tl, {k: p.numpy() for k, p in palms().items()})
        part_poses = retime(tl)
        step_collide(later_opt(), self.polish_iterations)
        # The collision set is a sample of the body: a vertex outside it can still end up
        # inside the object. When one is deeper than depth_target, the vertices deeper than
        # half of it join the set and the polish runs again.
        for _ in range(self.extra_polish_rounds if self.depth_target is not None else 0):
            with torch.no_grad():
                allv = self.body.forward(self._assemble(v, T)).vertices
                d = self.sdf(allv, part_poses[:, None]).min(0).values.numpy()
            collide = cur["ids"][:cur["n_col"]].numpy()
            deep = np.setdiff1d(np.nonzero(d < -0.5 * self.depth_target)[0], collide)
            if -d.min() <= self.depth_target or not len(deep):
                break
            cur.update(vertex_set(np.unique(np.concatenate([collide, deep]))))
            if swing:
                # The hanging arm may be what a door opens onto (fridge_0: the free forearm
                # 1.1 cm inside); freed from the start it swung up over the head instead.
                for k in swing:
                    v[k].requires_grad_(True)
                opt.add_param_group({"params": [v[k] for k in swing]})
                swing = []
            step_collide(later_opt(), self.polish_iterations)

        err = palm_errors()
        with torch.no_grad():
            params = self._assemble(v, T)
            out = self.body.forward(params, vertex_ids=cur["ids"])
            dmin = self.sdf(out.vertices[:, :cur["n_col"]],
                            part_poses[:, None]).min(1).values.numpy()
        return SolveResult(params.detach(), err, dmin, tl)
