"""``arthoi generate``: a complete scene folder (SPEC §2.1) with exact ground truth."""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from arthoi.config import GenerateConfig
from arthoi.errors import GenerationError
from arthoi.geometry import invert_se3, look_at_T_cw, make_se3
from arthoi.io import atomic_dir, write_json, write_npy, write_npz
from arthoi.priors.procedural import textures as tx
from arthoi.priors.procedural.assets import ProceduralObject, make_object
from arthoi.priors.procedural.choreography import (
    MotionSolver, build_rig, choose_placement, hold_untouched, max_speeds, plan_timeline,
    _hand_targets, _yaw_matrix)
from arthoi.priors.procedural.primitives import Primitive, merge_meshes, primitive_mesh, sdf_numpy
from arthoi.priors.procedural.prompt import parse_prompt
from arthoi.priors.procedural.render import (
    HUMAN, OBJECT_MOVING, OBJECT_STATIC, Light, SceneRenderer)
from arthoi.priors.procedural.sampling import sample_gaussians
from arthoi.runtime import torch_threads
from arthoi.scene.format import SCENE_FORMAT
from arthoi.scene.gaussians import write_gaussians_ply
from arthoi.scene.video import write_depth_png, write_mask_png, write_video


log = logging.getLogger(__name__)

GENERATOR_VERSION = 2
"""Bumped when the same seed would make a different scene (2: joint speed limits); scene.json
records it, and benchmark suites made by another version are generated again."""


@dataclass
class GeneratedScene:
    root: Path
    category: str
    action: str
    timings: dict[str, float] = field(default_factory=dict)
    quality: dict = field(default_factory=dict)


@functools.lru_cache(maxsize=2)
def _body_model(name: str = "anny"):
    from arthoi.body import load_body_model

    return load_body_model(name)


def _random_shape(body, rng: np.random.Generator) -> torch.Tensor:
    ranges = {"gender": (0.0, 1.0), "age": (0.45, 0.85), "muscle": (0.3, 0.7),
              "weight": (0.3, 0.65), "height": (0.4, 0.72), "proportions": (0.35, 0.65)}
    vals = [rng.uniform(*ranges.get(n, (0.45, 0.55))) for n in body.shape_names]
    return torch.tensor(vals, dtype=torch.float32)


def _human_colors(body, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """[V, 3] clothing and skin colours from each vertex's dominant joint."""
    names = body.joint_names
    vj = body.vertex_joint()
    skin = tx.skin_tone(rng)
    shirt = rng.uniform(0.1, 0.85, 3)
    pants = rng.uniform(0.08, 0.5, 3) * rng.uniform(0.6, 1.0)
    shoes = rng.uniform(0.05, 0.3, 3)
    hair = rng.uniform([0.05, 0.03, 0.02], [0.45, 0.3, 0.15])
    long_sleeves = rng.random() < 0.5
    col = np.tile(skin, (len(vj), 1))
    for j, n in enumerate(names):
        sel = vj == j
        if n.startswith(("spine", "clavicle", "shoulder", "upperarm")) or (
                long_sleeves and n.startswith("lowerarm")):
            col[sel] = shirt
        elif n.startswith(("pelvis", "upperleg", "lowerleg", "root")):
            col[sel] = pants
        elif n.startswith(("foot", "toe")):
            col[sel] = shoes
        elif n.startswith("eye"):
            col[sel] = [0.08, 0.06, 0.05]
    head = names.index("head")
    hz, hy = rest_joints[head, 2], rest_joints[head, 1]
    on_head = vj == head
    hair_sel = on_head & ((rest_vertices[:, 2] > hz + 0.09) | (
        (rest_vertices[:, 1] > hy + 0.02) & (rest_vertices[:, 2] > hz - 0.02)))
    col[hair_sel] = hair
    col *= rng.uniform(0.93, 1.07, (len(col), 1))  # fabric/skin variation
    return np.clip(col, 0, 1)


def _room(obj: ProceduralObject, rng: np.random.Generator):
    mats = {"floor": tx.Material("floor", tx.planks(rng) if rng.random() < 0.6 else tx.tiles(rng),
                                 float(rng.uniform(0.8, 1.4))),
            "wall": tx.Material("wall", tx.plaster(rng), float(rng.uniform(1.0, 2.0)))}
    back = min(p.pose[1, 3] - p.size.max() for p in obj.primitives + obj.support) - 0.05
    back = min(back, -0.75)
    side = float(rng.uniform(2.6, 3.4))
    I = np.eye(3)
    room = [Primitive("box", np.array([12.0, 12.0, 0.02]), make_se3(I, [0, 3.0, -0.01]), "floor"),
            Primitive("box", np.array([12.0, 0.05, 5.0]), make_se3(I, [0, back - 0.025, 2.5]),
                      "wall"),
            Primitive("box", np.array([0.05, 12.0, 5.0]), make_se3(I, [-side, 3.0, 2.5]), "wall"),
            Primitive("box", np.array([0.05, 12.0, 5.0]), make_se3(I, [side, 3.0, 2.5]), "wall")]
    return room, mats, side


def _project(K: np.ndarray, T_cw: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points X [..., 3] -> pixels [..., 2] and camera depth [...]."""
    xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = xc[..., 2]
    return (xc @ K.T)[..., :2] / np.maximum(z, 1e-6)[..., None], z


def _surface_samples(mesh, count: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Area-uniform points [count, 3] on a mesh, their outward normals [count, 3] and the
    mesh's surface area (m^2)."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    pts, face = trimesh.sample.sample_surface(tm, count, seed=0)
    n = mesh.normals[mesh.faces[face]].mean(1)
    return pts, n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12), float(tm.area)


def _visible(uv: np.ndarray, z: np.ndarray, occluders: list[tuple[np.ndarray, np.ndarray]],
             size: int, cell: int, tol: float) -> np.ndarray:
    """[M] bool: points (pixels uv [M, 2], depth z [M]) not behind any occluder point
    (splatted to ``cell``-px cells of a coarse depth buffer) by more than ``tol`` m."""
    n = size // cell + 1
    zbuf = np.full((n, n), np.inf)
    for ouv, oz in occluders:
        keep = (oz > 0) & (ouv >= 0).all(-1) & (ouv < size).all(-1)
        ij = (ouv[keep] // cell).astype(int)
        np.minimum.at(zbuf, (ij[:, 1], ij[:, 0]), oz[keep])
    ij = np.clip((uv // cell).astype(int), 0, n - 1)
    inside = (uv >= 0).all(-1) & (uv < size).all(-1) & (z > 0)
    return inside & (z <= zbuf[ij[:, 1], ij[:, 0]] + tol)


def _view_score(K: np.ndarray, T_cw: np.ndarray, part: np.ndarray, normals: np.ndarray,
                area_m2: float, static: np.ndarray, human: np.ndarray, size: int, cell: int = 5,
                cap_px: float = 24.0, tol: float = 0.05) -> float:
    """How well a camera shows the part's motion to a point tracker: the image area (px) of
    the moving part's surface seen in the first sampled frame, each point counted by how far
    it has travelled (up to ``cap_px``, as a share of it) on the later sampled frames where it
    is still seen, averaged over them. A point is seen when it faces the camera and no point
    of the object or the person is in front of it. A small term for the area seen in the
    first frame breaks ties between views of a part that barely moves.

    part [S, M, 3] / normals [S, M, 3]: the part's area-uniform surface samples (world) at S
    sampled frames, area_m2 its surface area; static [N, 3]: the rest of the object; human
    [S, H, 3]: body vertices."""
    R = T_cw[:3, :3]
    eye = -R.T @ T_cw[:3, 3]
    uv, z = _project(K, T_cw, part)
    suv, sz = _project(K, T_cw, static)
    huv, hz = _project(K, T_cw, human)
    seen = []
    for s in range(len(part)):
        facing = ((eye - part[s]) * normals[s]).sum(-1) > 0
        occ = [(suv, sz), (huv[s], hz[s]), (uv[s], z[s])]
        seen.append(facing & _visible(uv[s], z[s], occ, size, cell, tol))
    seen = np.stack(seen)
    travel = np.linalg.norm(uv - uv[:1], axis=-1)
    # Averaged over the sampled frames: a tracker needs the part in view all along, not once.
    gain = (np.minimum(travel, cap_px) / cap_px * (seen & seen[:1])).mean(0)
    # Pixels per sample in the first frame: foreshortening and distance.
    view = eye - part[0]
    dist = np.linalg.norm(view, axis=-1)
    cos = np.abs((view * normals[0]).sum(-1)) / np.maximum(dist, 1e-9)
    area = K[0, 0] * K[1, 1] * cos / np.maximum(z[0], 1e-3) ** 2
    area = area * area_m2 / len(area)
    return float((area * gain).sum() + 0.05 * (area * seen[0]).sum())


def _person_view(K: np.ndarray, T_cw: np.ndarray, human: np.ndarray, part: np.ndarray,
                 static: np.ndarray, facing: np.ndarray, size: int, cell: int = 5,
                 tol: float = 0.05) -> tuple[float, float]:
    """How a pose detector sees the person: the least share, over the sampled frames, of the
    person's vertices (human [S, H, 3]) that no point of the object (part [S, M, 3] at the
    same frames, static [N, 3]) hides, and |cos| of the angle between the person's facing
    direction (facing [2], horizontal, world) and the horizontal ray from the person to the
    camera (1: seen from the front or the back, 0: side-on)."""
    huv, hz = _project(K, T_cw, human)
    puv, pz = _project(K, T_cw, part)
    occ_static = _project(K, T_cw, static)
    shares = [float(_visible(huv[s], hz[s], [occ_static, (puv[s], pz[s])], size, cell,
                             tol).mean()) for s in range(len(human))]
    eye = -T_cw[:3, :3].T @ T_cw[:3, 3]
    ray = eye[:2] - human.reshape(-1, 3)[:, :2].mean(0)
    cos = abs(float(ray @ facing)) / max(float(np.linalg.norm(ray)), 1e-9)
    return min(shares), cos


def _camera(size: int, obj_pts: np.ndarray, human_pts: np.ndarray, part_pts: np.ndarray,
            part_normals: np.ndarray, part_area: float, static_pts: np.ndarray,
            human_frames: np.ndarray, facing: np.ndarray,
            side_wall: float, rng: np.random.Generator, candidates: int = 32,
            person_min_seen: float = 0.7, person_max_side_deg: float = 70.0):
    """Place a static camera like a person filming: eye height, aimed at the interaction,
    as close as lets object and person fit the frame with a margin. Of random viewpoints in
    front of the object (20-75 degrees off its front, either side: straight on, the person
    stands between camera and handle), the one that shows the part's motion best to a
    tracker is kept (``_view_score``), among those that keep the person in view for a pose
    detector (``_person_view``): the object hides at most 30 % of the body on every sampled
    frame and the body is seen within 70 degrees of its front-back axis (side-on, the limbs
    overlap: MediaPipe missed such persons on the first frames). If no view does, the one
    that shows the person best. part_pts / part_normals [S, M, 3] and human_frames
    [S, H, 3]: sampled frames; static_pts [N, 3]: the object's other parts; facing [2]: the
    person's horizontal facing direction."""
    fov = np.deg2rad(rng.uniform(52, 62))
    f = size / 2 / np.tan(fov / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    pts = np.concatenate([obj_pts, human_pts])
    centre = 0.5 * (pts.min(0) + pts.max(0))
    target = np.array([centre[0], centre[1], float(np.clip(centre[2], 0.7, 1.1))])
    margin = 0.05 * size
    min_cos = np.cos(np.deg2rad(person_max_side_deg))
    best = None
    for _ in range(candidates):
        az = np.deg2rad(rng.choice([-1.0, 1.0]) * rng.uniform(20, 75))
        height = rng.uniform(1.25, 1.7)
        dist = rng.uniform(1.5, 1.8)
        for _ in range(40):
            eye = target + np.array([np.sin(az) * dist, np.cos(az) * dist, 0.0])
            eye[2] = height
            eye[0] = np.clip(eye[0], -side_wall + 0.3, side_wall - 0.3)
            T_cw = look_at_T_cw(eye, target)
            uv, z = _project(K, T_cw, pts)
            if (z > 0.3).all() and (uv > margin).all() and (uv < size - margin).all():
                score = _view_score(K, T_cw, part_pts, part_normals, part_area, static_pts,
                                    human_frames, size)
                seen, cos = _person_view(K, T_cw, human_frames, part_pts, static_pts, facing,
                                         size)
                ok = seen >= person_min_seen and cos >= min_cos
                log.debug("camera azimuth %.0f deg, %.1f m: view score %.1f, person seen %.2f, "
                          "facing cos %.2f%s", np.rad2deg(az), dist, score, seen, cos,
                          "" if ok else " (person poorly seen)")
                key = (ok, score if ok else min(seen / person_min_seen, cos / min_cos))
                if best is None or key > best[0]:
                    best = (key, T_cw)
                break
            dist *= 1.05
    if best is None:
        raise GenerationError("could not place a camera that sees the whole interaction")
    return K, best[1]


def _lights(rng: np.random.Generator) -> tuple[list[Light], float]:
    key = Light(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.7, -0.2), -1.0]),
                float(rng.uniform(2.2, 3.2)), tuple(rng.uniform(0.92, 1.0, 3)))
    fill = Light(np.array([rng.uniform(-1, 1), rng.uniform(-1.0, -0.3), -0.4]),
                 float(rng.uniform(0.6, 1.0)))
    return [key, fill], float(rng.uniform(0.3, 0.42))


def _moving_frames(obj, states: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """[T] bool: frames where the part moves (state change from the previous or to the next
    frame above ``eps`` rad or m)."""
    d = np.abs(np.diff(states))
    out = np.zeros(len(states), bool)
    out[1:] |= d > eps
    out[:-1] |= d > eps
    return out


def _max_penetration(obj, states, vertices) -> float:
    """Depth (m, >= 0) of the deepest body vertex inside the object over the clip."""
    worst = 0.0
    for t, s in enumerate(states):
        d = sdf_numpy(obj.primitives, vertices[t].astype(np.float64), obj.part_pose(s))
        worst = max(worst, float(-d.min()))
    return worst


def _hand_handle_distance(obj, states, vertices, hand_ids, contact_sides, contact):
    """Distance [T] (m) from the closest hand vertex to the handle surface on contact frames
    (the worst of the holding hands; NaN elsewhere)."""
    handles = [p for p in obj.primitives if p.role == "handle"]
    out = np.full(len(states), np.nan)
    for t in np.nonzero(contact)[0]:
        P = obj.part_pose(states[t])
        d = [sdf_numpy(handles, vertices[t, hand_ids[s]], P).min() for s in contact_sides]
        out[t] = max(d)
    return out


def generate_scene(prompt: str, out: Path, category: str | None = None, seed: int = 0,
                   config: GenerateConfig | None = None) -> GeneratedScene:
    """Generate a scene folder at ``out`` (replaced atomically when complete).

    Raises:
        PromptError: the prompt names no supported object/action.
        GenerationError: no valid interaction could be made for this seed.
    """
    cfg = config or GenerateConfig()
    cfg.validate()
    with torch_threads(cfg.num_threads):
        return _generate(prompt, Path(out), category, seed, cfg)


def _generate(prompt: str, out: Path, category: str | None, seed: int, cfg: GenerateConfig
              ) -> GeneratedScene:
    category, action = parse_prompt(prompt, category)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, zlib.crc32(category.encode())])
    obj = make_object(category, action, rng)
    body = _body_model("anny")
    timings["body_model"] = time.perf_counter() - t0
    shape = _random_shape(body, rng)
    rig = build_rig(body, shape)
    T = cfg.frames

    t1 = time.perf_counter()
    solver = MotionSolver(body, rig, obj, shape)
    solver.depth_target = cfg.penetration_tolerance_m
    solver.limit_speed(cfg.max_body_speed_m_s, cfg.max_hand_speed_m_s, cfg.fps)
    hand_ids = {s: body.hand_vertex_ids(s) for s in ("left", "right")}
    best = None
    full_range = obj.limits[1] - obj.limits[0]
    for attempt in range(cfg.max_attempts):
        # Where to stand; a joint range the person cannot follow with planted feet is shrunk
        # until the whole handle path is within reach.
        for _ in range(8):
            tl = plan_timeline(obj, action, T, np.random.default_rng([seed, attempt]))
            targets = {side: v[0][tl.contact] for side, v in _hand_targets(
                obj, tl, {s: np.zeros(3) for s in ("left", "right")}).items()}
            placement, far = choose_placement(obj, targets, rig, tl.states, rng,
                                              reach=0.85 * cfg.max_reach_m * rig.stature)
            lo, hi = obj.limits
            if far <= cfg.max_reach_m * rig.stature or (hi - lo) < 0.3 * full_range:
                break
            obj.limits = (lo, lo + 0.88 * (hi - lo))
        ta = time.perf_counter()
        result = solver.solve(tl, placement, iters=cfg.ik_iterations)
        log.info("attempt %d: range %.3f, reach %.2f m, solve %.1f s, palm error max %.3f m, "
                 "deepest collision vertex %.3f m", attempt, obj.limits[1] - obj.limits[0], far,
                 time.perf_counter() - ta, float(result.palm_error.max()),
                 float(-result.min_sdf.min()))
        with torch.no_grad():
            posed = body.forward(result.params)
        vertices = posed.vertices.numpy().astype(np.float32)
        scripted = abs(float(tl.states[-1] - tl.states[0]))
        tl = result.timeline
        # Ground-truth contact is the hand touching the handle, and the part moves only while
        # it is touched: a hand that slips makes the part stop, never move on its own.
        for _ in range(6):
            grasp_d = _hand_handle_distance(obj, tl.states, vertices, hand_ids,
                                            [g.side for g in obj.grasps], tl.contact)
            touching = tl.contact & (np.nan_to_num(grasp_d, nan=np.inf)
                                     <= cfg.contact_tolerance_m)
            held = hold_untouched(tl.states, touching)
            if np.allclose(held, tl.states, atol=1e-6):
                break
            tl = dataclasses.replace(tl, states=held)
        moving = _moving_frames(obj, tl.states)
        driven = grasp_d.copy()
        driven[~moving] = np.nan
        depth = _max_penetration(obj, tl.states, vertices)
        # The hand may slip before the end of the arc; keep most of the scripted motion.
        achieved = abs(float(tl.states[-1] - tl.states[0])) / max(scripted, 1e-9)
        score = max(np.nanmax(np.nan_to_num(driven, nan=0.0)) / cfg.contact_tolerance_m,
                    depth / cfg.penetration_tolerance_m, (1.0 - achieved) / 0.2)
        log.info("attempt %d: hand %.3f m from the handle while it moves, deepest vertex %.3f m "
                 "inside, %.0f %% of the scripted motion", attempt,
                 float(np.nanmax(np.nan_to_num(driven, nan=0.0))), depth, 100 * achieved)
        if best is None or score < best[0]:
            best = (score, tl, result, posed, vertices, driven, depth, obj.limits, touching,
                    achieved, placement)
        if score <= 1.0:
            break
        # Shrink the joint range and try again: the person could not follow the whole arc.
        lo, hi = obj.limits
        obj.limits = (lo, lo + 0.85 * (hi - lo))
    (score, tl, result, posed, vertices, grasp_d, depth, obj.limits, touching, achieved,
     placement) = best
    quality = {"ok": bool(score <= 1.0),
               "achieved_motion_fraction": achieved,
               "max_hand_handle_distance_m": float(np.nanmax(np.nan_to_num(grasp_d, nan=0.0))),
               "max_penetration_m": float(depth),
               "contact_tolerance_m": cfg.contact_tolerance_m,
               "penetration_tolerance_m": cfg.penetration_tolerance_m}
    quality["max_body_speed_m_s"], quality["max_hand_speed_m_s"] = max_speeds(
        posed.joints.numpy(), list(body.joint_names), cfg.fps)
    if not quality["ok"] and cfg.strict:
        raise GenerationError(
            f"{category} seed {seed}: no valid motion after {cfg.max_attempts} attempts "
            f"(hand {np.nanmax(np.nan_to_num(grasp_d, nan=0.0)) * 100:.1f} cm from the handle, "
            f"deepest vertex {depth * 100:.1f} cm inside the object, "
            f"{achieved * 100:.0f}% of the scripted motion)")
    timings["motion"] = time.perf_counter() - t1
    joints = posed.joints.numpy().astype(np.float32)
    rest = body.forward(_rest_params(body, shape))
    colors = _human_colors(body, rest.vertices[0].numpy(), rest.joints[0].numpy(), rng)

    # Room, camera, lights.
    room, room_mats, side_wall = _room(obj, rng)
    materials = {**obj.materials, **room_mats}
    obj_pts = np.concatenate([primitive_mesh(p).vertices for p in obj.primitives + obj.support])
    moving_pts, moving_n, moving_area = _surface_samples(
        merge_meshes([primitive_mesh(p) for p in obj.moving]), 600)
    static = [primitive_mesh(p) for p in obj.primitives + obj.support if not p.moving]
    static_pts = (_surface_samples(merge_meshes(static), 5000)[0] if static
                  else np.zeros((0, 3)))
    sampled = np.unique(np.linspace(0, T - 1, 12).round().astype(int))
    poses = [obj.part_pose(tl.states[t]) for t in sampled]
    part_pts = np.stack([moving_pts @ P[:3, :3].T + P[:3, 3] for P in poses])
    part_n = np.stack([moving_n @ P[:3, :3].T for P in poses])
    obj_pts = np.concatenate([obj_pts, part_pts.reshape(-1, 3)])
    human_pts = vertices[:, :: 7].reshape(-1, 3)
    K, T_cw = _camera(cfg.size, obj_pts, human_pts, part_pts, part_n, moving_area, static_pts,
                      vertices[sampled, :: 3], _yaw_matrix(placement.yaw)[:2, :2] @ [0.0, -1.0],
                      side_wall, rng)
    lights, ambient = _lights(rng)

    # Render.
    t2 = time.perf_counter()
    s0 = tl.states[0]
    P0_inv = invert_se3(obj.part_pose(s0))
    part_poses = np.stack([obj.part_pose(s) @ P0_inv for s in tl.states])
    renderer = SceneRenderer(cfg.size, cfg.size, K, T_cw, room, obj.support, obj.primitives,
                             materials, lights, ambient)
    frames, depths, labels = [], [], []
    try:
        for t in range(T):
            renderer.set_part_pose(obj.part_pose(tl.states[t]))
            renderer.set_human(vertices[t], body.faces, colors)
            rgb, depth, lab = renderer.render()
            frames.append(rgb)
            depths.append(depth)
            labels.append(lab)
    finally:
        renderer.close()
    frames = np.stack(frames)
    timings["render"] = time.perf_counter() - t2

    # Assets in the initial state, with no part labels in the files the reconstruction reads.
    t3 = time.perf_counter()
    gaussians, part_labels = sample_gaussians(obj.primitives, materials, cfg.object_gaussians,
                                              rng, lights, ambient, part_pose=obj.part_pose(s0))
    mesh = merge_meshes([primitive_mesh(p.transformed(obj.part_pose(s0)) if p.moving else p)
                         for p in obj.primitives])
    env_mesh = merge_meshes([primitive_mesh(p) for p in room + obj.support])
    timings["assets"] = time.perf_counter() - t3

    contacts = np.zeros((T, 2), bool)
    for g in obj.grasps:
        contacts[:, 0 if g.side == "left" else 1] |= touching

    t4 = time.perf_counter()
    with atomic_dir(out) as tmp:
        (tmp / "object").mkdir()
        (tmp / "environment").mkdir()
        write_gaussians_ply(tmp / "object" / "gaussians.ply", gaussians)
        _write_glb(tmp / "object" / "mesh.glb", mesh)
        _write_glb(tmp / "environment" / "mesh.glb", env_mesh)
        write_video(tmp / "video.mp4", frames, cfg.fps, crf=cfg.video_crf)
        scene_json = {
            "format": SCENE_FORMAT,
            "prompt": prompt,
            "fps": cfg.fps,
            "image_size": [cfg.size, cfg.size],
            "camera": {"K": K.tolist(), "T_cw": T_cw.tolist()},
            "floor": {"normal": [0.0, 0.0, 1.0], "offset": 0.0},
            "object": {"gaussians": "object/gaussians.ply", "mesh": "object/mesh.glb"},
            "environment": {"mesh": "environment/mesh.glb"},
            "human": {"model": body.name},
            "video": "video.mp4",
            "generator": {"name": "arthoi.procedural", "version": GENERATOR_VERSION,
                          "seed": seed, "category": category, "action": action, "frames": T},
        }
        write_json(tmp / "scene.json", scene_json)
        gt = tmp / "gt"
        for sub in ("part", "object", "human"):
            (gt / "masks" / sub).mkdir(parents=True)
        (gt / "depth").mkdir()
        for t in range(T):
            lab = labels[t]
            write_mask_png(gt / "masks" / "part" / f"{t:05d}.png", lab == OBJECT_MOVING)
            write_mask_png(gt / "masks" / "object" / f"{t:05d}.png",
                           (lab == OBJECT_MOVING) | (lab == OBJECT_STATIC))
            write_mask_png(gt / "masks" / "human" / f"{t:05d}.png", lab == HUMAN)
            write_depth_png(gt / "depth" / f"{t:05d}.png", depths[t])
        write_json(gt / "articulation.json", {
            "type": obj.joint_type, "axis": obj.axis, "pivot": obj.pivot,
            "limits": list(obj.limits), "states": tl.states, "frame": "world",
            "units": "rad" if obj.joint_type == "revolute" else "m",
        })
        write_npy(gt / "part_poses.npy", part_poses.astype(np.float64))
        # The exact solid the asset was sampled from, in the initial state (for gt checks).
        write_json(gt / "object_primitives.json", [
            {"kind": p.kind, "size": p.size, "moving": p.moving, "role": p.role,
             "pose": (obj.part_pose(s0) @ p.pose) if p.moving else p.pose}
            for p in obj.primitives])
        write_npy(gt / "part_labels.npy", part_labels)
        write_npy(gt / "contacts.npy", contacts)
        write_npz(gt / "human.npz", joints=joints, joint_names=np.array(body.joint_names),
                  vertices=vertices, faces=body.faces.astype(np.int32),
                  **result.params.to_numpy(), shape_names=np.array(body.shape_names),
                  model=np.array(body.name))
        write_json(gt / "meta.json", {
            "category": category, "action": action, "seed": seed,
            "timeline": {"reach": tl.t_reach, "grasp": tl.t_grasp, "release": tl.t_release,
                         "lets_go": tl.release},
            "grasps": [{"side": g.side, "point": g.point, "normal": g.normal,
                        "bar_axis": g.bar_axis, "wraps": g.wraps} for g in obj.grasps],
            "handle_distance_m": np.nan_to_num(grasp_d, nan=-1.0),
            "quality": quality,
        })
        _contact_sheet(tmp / "contact_sheet.png", frames, labels)
    timings["write"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    return GeneratedScene(Path(out), category, action, timings, quality)


def _rest_params(body, shape):
    p = body.zero_params(1)
    p.shape = shape
    return p


def _write_glb(path: Path, mesh) -> None:
    import trimesh

    from arthoi.io import atomic_path

    tm = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=True)
    with atomic_path(path) as tmp:
        tm.export(tmp, file_type="glb")


def _contact_sheet(path: Path, frames: np.ndarray, labels: list[np.ndarray], n: int = 4) -> None:
    import imageio.v2 as imageio

    from arthoi.io import atomic_path

    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    row = np.concatenate([frames[i] for i in idx], axis=1)
    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, row, format="PNG")
