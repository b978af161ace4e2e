"""Stage II: human metrics on hand-made cases, the object's signed distance against the exact
one, contact-frame logic, the body refinement on known targets, the grasp, the animated glTF,
and the whole run on a generated fridge scene (gt/ deleted)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from arthoi.metrics import human as hm


def _plane_sdf(t, X):  # the half-space z < 0 is inside
    return np.asarray(X)[:, 2]


def test_contact_and_penetration_known_values():
    T = 4
    pts = np.zeros((T, 3, 3))
    pts[:, :, 2] = [[0.5, 0.3, 0.01], [0.5, 0.3, 0.03], [0.5, -0.015, 0.2], [0.5, 0.3, 0.2]]
    frames = np.array([True, True, True, False])
    # Frame 0: 1 cm away; frame 1: 3 cm; frame 2: 1.5 cm inside (|d| = 1.5 cm).
    assert hm.contact_percent(pts, _plane_sdf, frames, 0.02) == pytest.approx(200 / 3)
    assert hm.contact_percent(pts, _plane_sdf, frames, 0.05) == pytest.approx(100.0)
    assert np.isnan(hm.contact_percent(pts, _plane_sdf, np.zeros(T, bool)))
    v = np.zeros((2, 4, 3))
    v[0, :, 2] = [-0.001, 0.1, 0.1, 0.1]  # 25 % inside, shallow
    v[1, :, 2] = [-0.03, -0.01, 0.1, 0.1]  # 50 % inside, one vertex deeper than 2 cm
    share, deep = hm.penetration(v, _plane_sdf)
    assert share == pytest.approx(37.5)
    assert deep == pytest.approx(50.0)


def test_foot_sliding_jerk_and_mpjpe_known_values():
    T = 11
    feet = np.zeros((T, 2, 3))
    feet[:, 0, 0] = 0.01 * np.arange(T)  # a planted-height ankle sliding 1 cm per frame
    feet[:, 1, 2] = 0.5  # a lifted toe: ignored
    # Ankle: 10 steps of 1 cm at h = 0 (weight 2 - 2^0 = 1) over T frames; toe: 0.
    expected = 100 * (10 * 0.01 / T + 0.0) / 2
    assert hm.foot_sliding_cm(feet, np.array([0.08, 0.04])) == pytest.approx(expected)
    feet[:, 0, 2] = 0.04  # half the ankle's limit: weight 2 - sqrt(2)
    assert hm.foot_sliding_cm(feet, np.array([0.08, 0.04])) == pytest.approx(
        expected * (2 - np.sqrt(2)))
    fps, a = 30.0, 0.7
    t = np.arange(20) / fps
    X = np.zeros((20, 1, 3))
    X[:, 0, 0] = a * t ** 3  # constant jerk 6a
    assert hm.jerk(X, fps) == pytest.approx(6 * a, rel=1e-6)
    assert hm.mpjpe_cm(X + np.array([0.03, 0.04, 0.0]), X) == pytest.approx(5.0)


def test_grid_sdf_matches_the_exact_distance():
    import trimesh

    from arthoi.stage2.sdf import GridSDF, ObjectSDF, mesh_signed_distance

    door = trimesh.creation.box((0.5, 0.02, 0.7))  # a thin panel: the hard case
    g = GridSDF.from_mesh(door.vertices, door.faces, spacing=0.01)
    rng = np.random.default_rng(0)
    pts = door.sample(1500, seed=1) + rng.normal(0, 0.03, (1500, 3))
    exact = mesh_signed_distance(door.vertices, door.faces, pts)
    grid = g(torch.as_tensor(pts)).numpy()
    assert np.abs(grid - exact).mean() < 5e-4
    assert np.abs(grid - exact).max() < 5e-3
    assert np.sign(grid[np.abs(exact) > 0.004]).tolist() == np.sign(
        exact[np.abs(exact) > 0.004]).tolist()
    far = np.array([[3.0, 0.0, 0.0]])
    assert float(g(torch.as_tensor(far))) == pytest.approx(3.0 - 0.25, abs=1e-3)
    # The moving part follows its pose: a point at P x sits where x sat.
    base = trimesh.creation.box((0.6, 0.4, 0.1))
    base.apply_translation([0, 0, -0.5])
    sdf = ObjectSDF.from_meshes(base, door)
    from arthoi.geometry import revolute_pose

    P = revolute_pose(np.array([0.0, 0.0, 1.0]), np.array([0.25, 0.0, 0.0]), 1.0)
    x = pts[:200]
    moved = x @ P[:3, :3].T + P[:3, 3]
    d = sdf(torch.as_tensor(moved, dtype=torch.float32)[None],
            torch.as_tensor(P, dtype=torch.float32)[None])[0].numpy()
    ref = np.minimum(mesh_signed_distance(door.vertices, door.faces, x),
                     mesh_signed_distance(base.vertices, base.faces, moved))
    assert np.abs(d - ref).max() < 5e-3


def test_grasp_runs_and_moving_frames():
    from arthoi.stage2.contacts import grasp_runs, moving_frames, progress

    x = np.array([0, 1, 1, 0, 0, 1, 1, 0, 0, 0, 0, 1, 0], bool)
    # Runs two still frames apart are one grasp; four apart are two.
    assert grasp_runs(x, 2) == [(1, 7), (11, 12)]
    assert grasp_runs(x, 4) == [(1, 12)]
    s = np.array([0.0, 0.0, 0.0, 0.1, 0.3, 0.5, 0.5, 0.5])
    assert moving_frames(s, 0.01).tolist() == [0, 0, 1, 1, 1, 1, 0, 0]
    # A door opened over frames 6-16, then a solved state jittering 3 % about it (each step
    # 6 % of the range): with medians over +-3 frames only the opening moves; a later push
    # of 10 % (frame 25) moves too.
    s = np.concatenate([np.zeros(6), np.linspace(0, 1, 11), 1 + 0.03 * (-1) ** np.arange(15)])
    assert (np.abs(np.diff(s[17:])) > 0.06).all()
    assert np.nonzero(moving_frames(s, 0.01, 3))[0].tolist() == list(range(5, 18))
    s[25:] -= 0.1
    assert np.nonzero(moving_frames(s, 0.01, 3))[0].tolist() == \
        list(range(5, 18)) + list(range(23, 27))
    # One outlying frame at either end of the clip is no motion: the windows there keep
    # their length (a median of one or two frames would follow it).
    s = np.concatenate([[0.3], np.zeros(10), np.linspace(0, 1, 11), np.ones(10), [1.3]])
    assert np.nonzero(moving_frames(s, 0.01, 3))[0].tolist() == list(range(11, 22))
    P = np.tile(np.eye(4), (3, 1, 1))
    P[1, 0, 3], P[2, 0, 3] = 0.1, 0.25
    assert progress(P, np.zeros((5, 3))).tolist() == pytest.approx([0.0, 0.1, 0.25])


def _door_and_hands(T=16, seed=0):
    """A door turning 60 deg about a vertical hinge in front of the camera (frames 4-11), a
    hand at its handle (keypoint noise 1.5 px) and a hand hanging still in front of the door
    near where the handle starts."""
    from arthoi.geometry import revolute_pose
    from arthoi.scene.format import Camera

    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    T_cw = np.eye(4)
    T_cw[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking along +y
    T_cw[:3, 3] = -T_cw[:3, :3] @ np.array([0.0, -2.5, 1.0])
    camera = Camera(K=K, T_cw=T_cw, width=256, height=256)
    angle = np.clip((np.arange(T) - 4) / 7, 0, 1) * np.deg2rad(60)
    poses = np.stack([revolute_pose(np.array([0, 0, 1.0]), np.array([-0.4, 0, 0]), a)
                      for a in angle])
    handle = np.array([0.3, -0.05, 1.0])  # in the part's frame
    X = np.einsum("tij,j->ti", poses[:, :3, :3], handle) + poses[:, :3, 3]
    rng = np.random.default_rng(seed)
    holder = camera.project(X)[0] + rng.normal(0, 1.5, (T, 2))
    idle = np.tile(camera.project(X[0] + np.array([0.05, -0.3, -0.05]))[0], (T, 1))
    return camera, poses, handle, holder, idle + rng.normal(0, 1.5, (T, 2))


def test_hold_evidence_tells_the_holding_hand_from_one_in_front():
    from arthoi.config import Stage2Config
    from arthoi.stage2.contacts import hold_evidence

    cfg = Stage2Config()
    camera, poses, handle, holder, idle = _door_and_hands()
    held = hold_evidence(camera, poses, handle, holder, 4, 12, cfg.hold_noise_px)
    still = hold_evidence(camera, poses, handle, idle, 4, 12, cfg.hold_noise_px)
    assert held["travel"] == pytest.approx(still["travel"]) and held["travel"] > 20
    assert held["error"] < 0.2 < cfg.hold_error
    # It went along with most of the handle's image motion about its median.
    uv = camera.project(np.einsum("tij,j->ti", poses[4:12, :3, :3], handle)
                        + poses[4:12, :3, 3])[0]
    spread = np.linalg.norm(uv - np.median(uv, axis=0), axis=1).mean()
    assert 0.6 * spread < held["followed"] < spread
    # A hand that stays still follows none of the motion, wherever it is; one that moves
    # against it follows less than that (the part's motion is not its doing: no hold).
    assert 0.8 < still["error"] <= cfg.hold_max_error and still["followed"] < 0.1 * held["followed"]
    against = hold_evidence(camera, poses, handle, 2 * holder[4] - holder, 4, 12,
                            cfg.hold_noise_px)
    assert against["error"] > 1.5 * cfg.hold_max_error and against["followed"] < 0
    offset = hold_evidence(camera, poses, handle, idle + 40.0, 4, 12, cfg.hold_noise_px)
    assert offset["error"] == pytest.approx(still["error"])
    # Its offset from the handle's path is the keypoints' noise (1.5 px); a hand that goes
    # half way along does not hold, however its following error comes out.
    assert held["offset_px"] < cfg.hold_noise_px
    uv_all = camera.project(np.einsum("tij,j->ti", poses[:, :3, :3], handle) + poses[:, :3, 3])[0]
    half = hold_evidence(camera, poses, handle, 0.5 * (uv_all + uv_all[4]), 4, 12,
                         cfg.hold_noise_px)
    assert half["offset_px"] > 1.5 * cfg.hold_noise_px
    # A hand whose keypoints are missing for most of the grasp gives no evidence.
    hidden = holder.copy()
    hidden[5:11] = np.nan
    assert hold_evidence(camera, poses, handle, hidden, 4, 12, 2.0)["error"] == np.inf


def test_holds_extend_while_the_hand_stays_at_the_held_point():
    from arthoi.stage2.contacts import hold_span

    r = np.array([30, 20, 7, 3, 2, 2, 3, 2, 2, 3, 4, 30, 40, 50], float)
    # The grasp (3-8) grows to 2 (7 px: within 6 of the 2 px at its start) and to 10.
    assert hold_span(r, 3, 9, 6.0, 8) == (2, 11)
    assert hold_span(r, 3, 9, 6.0, 1) == (2, 10)
    r[9] = np.nan  # the hand unseen right after: the grasp ends with the motion
    assert hold_span(r, 3, 9, 6.0, 8) == (2, 9)
    # A reconstructed motion that goes on after the hand left (11-13): trimmed back to 10;
    # not where the hand is hidden (its keypoints guessed).
    r[9] = 3
    assert hold_span(r, 3, 14, 6.0, 8) == (2, 11)
    clear = np.ones(len(r), bool)
    clear[11:] = False
    assert hold_span(r, 3, 14, 6.0, 8, clear) == (2, 14)
    # A hand still far from the point in 3D (on its line of sight, coming toward the camera)
    # has not arrived, whatever its image says.
    close = np.ones(len(r), bool)
    close[2] = False
    assert hold_span(r, 3, 9, 6.0, 8, close=close) == (3, 11)
    close[10] = False
    assert hold_span(r, 3, 9, 6.0, 8, close=close) == (3, 10)
    # A hidden hand that went away from a part still moving in the reconstruction (11-13):
    # its image is no evidence either way, its distance is.
    close = np.ones(len(r), bool)
    close[11:] = False
    assert hold_span(r, 3, 14, 6.0, 8, clear, close) == (2, 11)
    # A residual creeping up as the hand leaves a part whose motion goes on (box_0's left
    # hand on Stage I's box): the trimming ends the hold at 11 (7.8 px is beyond 6 of the
    # grasp's 1); the extension, measured from the frames before, does not walk back over it.
    r = np.array([30, 20, 7, 1, 1, 1, 1, 1, 1, 1, 2.8, 5.5, 7.8, 10.9, 16.2])
    assert hold_span(r, 3, 15, 6.0, 8) == (2, 12)


class _Keypoints:
    """Keypoints that agree with a known body: its own landmarks, projected."""

    def __init__(self, uv):
        T = len(uv)
        self.uv = uv
        self.confidence = np.ones(uv.shape[:2])
        self.world = np.zeros((*uv.shape[:2], 3))
        self.detected = np.ones(T, bool)

    @property
    def num_frames(self):
        return len(self.uv)


def _standing_motion(body, T):
    """A relaxed standing body facing -y, feet on the floor, as an ``InitialMotion``."""
    from arthoi.perception.body_fit import InitialMotion, fit_rig

    rig = fit_rig(body)
    p = body.zero_params(T)
    p.body_pose[:, rig.free_index] = rig.relaxed
    with torch.no_grad():
        out = body.forward(p)
    p.transl[:, 2] -= float(out.vertices[0, :, 2].min())
    with torch.no_grad():
        out = body.forward(p)
    return InitialMotion(params=p, joints=out.joints.numpy(), joint_names=body.joint_names,
                         keypoints2d_error_px=np.zeros(T), interpolated=np.zeros(T, bool),
                         model=body.name)


@pytest.fixture(params=["anny", "smplx"])
def body(request, body):
    """Stage II with each body backend: Anny, and SMPL-X from a synthetic model file."""
    return body if request.param == "anny" else request.getfixturevalue("smplx_body")


def test_refinement_reaches_contact_targets_and_stays_out_of_the_object(body):
    import trimesh

    from arthoi.config import BodyFitConfig, Stage2Config
    from arthoi.perception.body_fit import project_landmarks
    from arthoi.scene.format import Camera
    from arthoi.stage2.contacts import ContactTargets
    from arthoi.stage2.optimise import refine_human
    from arthoi.stage2.sdf import ObjectSDF
    from arthoi.geometry import look_at_T_cw

    T = 4
    motion = _standing_motion(body, T)
    K = np.array([[300.0, 0, 127.5], [0, 300.0, 127.5], [0, 0, 1]])
    cam = Camera(K=K, T_cw=look_at_T_cw(np.array([0.5, -3.0, 1.2]), np.array([0.0, 0.0, 0.9])),
                 width=256, height=256)
    kp = _Keypoints(project_landmarks(motion, body, cam))
    hand = body.hand_vertex_ids("right")
    with torch.no_grad():
        v0 = body.forward(motion.params).vertices.numpy()
    # A target ~20 cm in front of the right hand (the person faces -y); a wall of a box
    # behind the target that the hand must not enter.
    palm = v0[:, hand].mean(1)
    target = palm + np.array([0.0, -0.18, 0.08])
    wall = trimesh.creation.box((0.6, 0.2, 1.2))
    wall.apply_translation([target[0, 0], target[0, 1] - 0.1 - 0.005, 1.0])
    sdf = ObjectSDF.from_meshes(wall, None)
    active = np.zeros((T, 2), bool)
    active[:, 1] = True
    targets = np.full((T, 2, 3), np.nan)
    targets[:, 1] = target
    contacts = ContactTargets(np.ones(T, bool), active, targets, targets.copy(), np.ones((T, 2)))
    masks = np.ones((T, 256, 256), bool)
    cfg = Stage2Config(iterations=120, grasp=False)
    out = refine_human(body, motion, kp, masks, np.zeros_like(masks), cam,
                       (np.array([0, 0, 1.0]), 0.0), sdf, np.tile(np.eye(4), (T, 1, 1)),
                       contacts, cfg, BodyFitConfig())
    V = out.vertices
    before = np.linalg.norm(v0[:, hand] - target[:, None], axis=-1).min(1)
    after = np.linalg.norm(V[:, hand] - target[:, None], axis=-1).min(1)
    assert before.min() > 0.06
    assert after.max() < 0.02
    d = sdf(torch.as_tensor(V), torch.as_tensor(np.tile(np.eye(4), (T, 1, 1)))).numpy()
    if body.name == "anny":  # the synthetic SMPL-X hand is a 3 cm cloud of points, not a hand
        assert d.min() > -0.005
    # Without the contact loss the hand stays where it was.
    cfg.use_contact = False
    out = refine_human(body, motion, kp, masks, np.zeros_like(masks), cam,
                       (np.array([0, 0, 1.0]), 0.0), sdf, np.tile(np.eye(4), (T, 1, 1)),
                       contacts, cfg, BodyFitConfig())
    still = np.linalg.norm(out.vertices[:, hand] - target[:, None], axis=-1).min(1)
    assert still.min() > 0.8 * before.min()


def test_grasp_closes_fingers_until_they_touch(body):
    import trimesh

    from arthoi.config import Stage2Config
    from arthoi.stage2.optimise import close_fingers, finger_chains
    from arthoi.stage2.sdf import ObjectSDF

    T = 3
    motion = _standing_motion(body, T)
    fingers = np.concatenate([body._vertices_of_joints(c) for c in finger_chains(body, "right")])
    with torch.no_grad():
        v0 = body.forward(motion.params).vertices.numpy()
    cfg = Stage2Config()
    far = trimesh.creation.box((0.1, 0.1, 0.1))
    far.apply_translation([5.0, 5.0, 5.0])
    active = np.zeros((T, 2), bool)
    active[:, 1] = True
    eye = np.tile(np.eye(4), (T, 1, 1))
    # Nothing to touch: the fingers close all the way.
    p, curl = close_fingers(body, motion.params, ObjectSDF.from_meshes(far, None), eye, active,
                            cfg)
    assert curl[:, 1] == pytest.approx(np.deg2rad(cfg.grasp_max_deg))
    assert (curl[:, 0] == 0).all()
    with torch.no_grad():
        out0, out1 = body.forward(motion.params), body.forward(p)
    v1 = out1.vertices.numpy()
    assert np.linalg.norm(v1[:, fingers] - v0[:, fingers], axis=-1).max() > 0.03
    # Only the right hand's finger joints move.
    chain = {n for c in finger_chains(body, "right") for n in c}
    moved = [body.joint_index(n) for n in body.joint_names if n in chain]
    still = np.setdiff1d(np.arange(len(body.joint_names)), moved)
    joints0, joints1 = out0.joints.numpy(), out1.joints.numpy()
    np.testing.assert_allclose(joints1[:, still], joints0[:, still], atol=1e-6)
    if body.name == "anny":  # SMPL-X's pose blend shapes spread a finger's pose body-wide
        others = np.setdiff1d(np.arange(body.num_vertices), body.hand_vertex_ids("right"))
        np.testing.assert_allclose(v1[:, others], v0[:, others], atol=1e-6)
    # A small block where the middle fingertip passes at half the curl stops it part-way,
    # outside the block.
    half = Stage2Config(grasp_max_deg=cfg.grasp_max_deg / 2)
    ph, _ = close_fingers(body, motion.params, ObjectSDF.from_meshes(far, None), eye, active,
                          half)
    with torch.no_grad():
        middle_tip = finger_chains(body, "right")[2][-1]
        tip = body.forward(ph).joints[0, body.joint_index(middle_tip)].numpy()
    block = trimesh.creation.box((0.04, 0.04, 0.04))
    block.apply_translation(tip)
    sdf = ObjectSDF.from_meshes(block, None)
    p, curl = close_fingers(body, motion.params, sdf, eye, active, cfg)
    assert 0 < curl[0, 1] < np.deg2rad(cfg.grasp_max_deg / 2)
    if body.name == "anny":  # the synthetic SMPL-X fingers are point clouds, some start inside
        with torch.no_grad():
            v2 = body.forward(p).vertices[:, fingers]
        assert float(sdf(v2, torch.as_tensor(eye, dtype=torch.float32)).min()) >= (
            -cfg.collision_margin_m)


def test_grasp_keeps_the_hand_on_the_object(body):
    """A wall just beyond the open hand's fingertips: curling would pull them off it (nothing
    blocks them), so the curl stops with the hand still within the tolerance of the wall;
    with no tolerance to keep, the same hand closes all the way."""
    import dataclasses

    import trimesh

    from arthoi.config import Stage2Config
    from arthoi.stage2.optimise import close_fingers, finger_chains
    from arthoi.stage2.sdf import ObjectSDF

    T = 2
    motion = _standing_motion(body, T)
    cfg = Stage2Config()
    active = np.zeros((T, 2), bool)
    active[:, 1] = True
    eye = np.tile(np.eye(4), (T, 1, 1))
    hand = body.hand_vertex_ids("right")
    with torch.no_grad():
        out = body.forward(motion.params)
    wrist = out.joints[0, body.joint_index(body.hand_joint_names("right")[0])].numpy()
    tip = out.joints[0, body.joint_index(finger_chains(body, "right")[2][-1])].numpy()
    along = (tip - wrist) / np.linalg.norm(tip - wrist)
    v = out.vertices[0, hand].numpy()
    reach = float(((v - wrist) @ along).max())
    wall = trimesh.creation.box((0.3, 0.3, 0.3))
    wall.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], along))
    wall.apply_translation(wrist + along * (reach + 0.002 + 0.15))
    sdf = ObjectSDF.from_meshes(wall, None, spacing=0.005)
    P = torch.as_tensor(eye, dtype=torch.float32)

    def gap(p):
        with torch.no_grad():
            return sdf(body.forward(p, vertex_ids=torch.as_tensor(hand)).vertices, P
                       ).min(1).values.numpy()

    p, curl = close_fingers(body, motion.params, sdf, eye, active, cfg)
    assert (curl[:, 1] < np.deg2rad(cfg.grasp_max_deg) / 2).all()
    assert (gap(p) <= gap(motion.params) + cfg.grasp_keep_contact_m + 1e-4).all()
    loose = dataclasses.replace(cfg, grasp_keep_contact_m=1.0)
    p_free, curl_free = close_fingers(body, motion.params, sdf, eye, active, loose)
    assert curl_free[:, 1] == pytest.approx(np.deg2rad(cfg.grasp_max_deg))
    assert (gap(p_free) > gap(motion.params) + 0.01).all()


def test_scene_glb_reimports_with_frames_and_nodes(tmp_path):
    import pygltflib
    import trimesh

    from arthoi.export.gltf import write_scene_glb
    from arthoi.geometry import revolute_pose

    T = 5
    static = trimesh.creation.box((1, 1, 1))
    door = trimesh.creation.box((0.5, 0.02, 0.8))
    P = np.stack([revolute_pose(np.array([0, 0, 1.0]), np.zeros(3), a)
                  for a in np.linspace(0, 1, T)])
    human = trimesh.creation.icosphere(2)
    verts = np.stack([human.vertices + [0, -1.0 - 0.1 * t, 0] for t in range(T)])
    path = write_scene_glb(tmp_path / "scene.glb", 24.0, P, static, door, verts, human.faces)
    g = pygltflib.GLTF2().load(str(path))
    names = [n.name for n in g.nodes]
    assert names[:3] == ["world", "object_static", "object_moving"]
    assert sum(n.startswith("human_") for n in names) == T
    assert len(g.animations) == 1
    times = g.accessors[g.animations[0].samplers[0].input]
    assert times.count == T and times.max[0] == pytest.approx((T - 1) / 24.0)
    # The moving part's keyed rotation is the joint's: frame T-1 turns 1 rad about z.
    ch = [c for c in g.animations[0].channels
          if c.target.node == names.index("object_moving") and c.target.path == "rotation"][0]
    acc = g.accessors[g.animations[0].samplers[ch.sampler].output]
    view = g.bufferViews[acc.bufferView]
    q = np.frombuffer(g.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength],
                      np.float32).reshape(T, 4)
    assert 2 * np.degrees(np.arccos(abs(q[-1, 3]))) == pytest.approx(np.degrees(1.0), abs=1e-3)
    loaded = trimesh.load(path)
    assert len(loaded.geometry) == 2 + T


@pytest.mark.slow
def test_contacts_on_a_generated_scene_pick_the_holding_hand(fridge_run, fridge_scene):
    """On the true articulation of a generated fridge scene (observations from the run's
    cached copy), the contacts name the hand that opens the door and its frames. (This scene's
    opening hand is behind the body, its initial depth 0.5 m off: judged by its travel across
    the line of sight, it is not refused.)"""
    from arthoi.bench.stage2 import gt_object
    from arthoi.config import Config
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene
    from arthoi.scene.gaussians import read_gaussians_ply
    from arthoi.stage2.contacts import find_contacts

    scene = load_scene(fridge_run.parent / "scene")
    cfg = Config()
    obs = observe(scene, cfg)
    from arthoi.stage1.joint_opt import hand_centres

    s1 = gt_object(fridge_scene.root)
    g = read_gaussians_ply(scene.object_gaussians)
    hands = hand_centres(obs.motion.joints, list(obs.motion.joint_names))
    c = find_contacts(obs, scene.camera, g, s1.labels, s1.joint.poses, hands, cfg.stage2)
    gt = np.load(fridge_scene.root / "gt" / "contacts.npy")
    assert c.active.any(0).tolist() == gt.any(0).tolist(), c.grasps
    assert (c.active & gt).sum() >= 0.8 * gt.sum()
    # Frames beyond the truth only where the hand approaches or leaves the handle.
    for t, k in zip(*np.nonzero(c.active & ~gt)):
        near = np.nonzero(gt[:, k])[0]
        assert np.abs(near - t).min() <= cfg.stage2.max_hold_frames, (t, k)
    held = c.active.any(1)
    assert np.isfinite(c.targets[c.active]).all() and np.isnan(c.targets[~c.active]).all()
    assert c.interaction[held].all()
    # A clearly seen initial hand that never moves cannot have carried the door's handle: it
    # is far from the handle over the grasp, and (were it near) refused on its travel.
    # (Hidden, as the keypoints' confidence says here, its depth is a guess and only its
    # travel across the line of sight counts; the door swings toward the camera.)
    import dataclasses

    seen = dataclasses.replace(obs, keypoints=dataclasses.replace(
        obs.keypoints, confidence=np.ones_like(obs.keypoints.confidence)))
    frozen = np.repeat(hands[:1], len(hands), 0)
    still = find_contacts(seen, scene.camera, g, s1.labels, s1.joint.poses, frozen,
                          cfg.stage2)
    assert not still.active.any()
    for gr, ref in zip(still.grasps, c.grasps):
        assert all(gr["evidence"][h]["gap_m"] > cfg.stage2.hold_gap_m for h in ref["holders"])
    anywhere = dataclasses.replace(cfg.stage2, hold_gap_m=10.0)
    still = find_contacts(seen, scene.camera, g, s1.labels, s1.joint.poses, frozen, anywhere)
    assert not still.active.any()
    assert [set(gr["refused"]) for gr in still.grasps] == [
        set(gr["holders"]) for gr in c.grasps]


@pytest.mark.slow
def test_run_writes_stage2_outputs_without_gt(fridge_run, fridge_scene):
    from arthoi.bench.stage2 import GroundTruth, human_metrics
    from arthoi.body import load_body_model

    for f in ("human.npz", "scene.glb", "overlay.mp4", "orbit.mp4"):
        assert (fridge_run / f).stat().st_size > 0, f
    with np.load(fridge_run / "human.npz") as h:
        with np.load(fridge_run.parent / "with_gt" / "human.npz") as h2:
            # The same motion up to the float noise the with/without-gt Stage I runs differ by
            # (see test_fridge_runs_identically_without_gt), which the contact decisions carry on.
            d = np.linalg.norm(h["joints"] - h2["joints"], axis=-1)
            assert np.median(d) < 0.01, np.median(d)
        T = len(h["joints"])
        assert h["vertices"].shape[0] == T and h["contacts"].shape == (T, 2)
        verts, joints, contacts = h["vertices"], h["joints"], h["contacts"]
    run = json.loads((fridge_run / "run.json").read_text())
    assert "stage2" in run["timings_s"]
    body = load_body_model("anny")
    gt = GroundTruth(fridge_scene.root)
    m = human_metrics(gt, body, verts, joints, 24.0)
    assert contacts.any(), "no contact frame found on a fridge being opened"
    assert m["contact_pct"] >= 50.0
    assert m["penetration_pct"] < 1.0


@pytest.mark.slow
def test_stage2_keeps_the_body_near_the_truth(fridge_run, fridge_scene):
    from arthoi.bench.stage2 import GroundTruth, human_metrics
    from arthoi.body import load_body_model
    from arthoi.perception.body_fit import fit_rig

    with np.load(fridge_run / "human.npz") as h:
        verts, joints, init = h["vertices"], h["joints"], h["initial_joints"]
    body = load_body_model("anny")
    gt = GroundTruth(fridge_scene.root)
    m = human_metrics(gt, body, verts, joints, 24.0)
    limbs = [body.joint_names.index(n) for n in fit_rig(body).limb_joints]
    gt_idx = [gt.joint_names.index(body.joint_names[i]) for i in limbs]
    init_mpjpe = hm.mpjpe_cm(init[:, limbs], gt.joints[:, gt_idx])
    # Measured: 9.8 cm against the initial motion's 10.9 (Stage I's object, 32 frames).
    assert m["mpjpe_cm"] < init_mpjpe


def test_orbit_keeps_the_scene_in_view_from_every_side():
    """The orbit circles the centre at the input camera's elevation; its distance is raised
    so that a sphere of the scene's radius fits in the view, and kept where it already does."""
    from arthoi.export.video import orbit_cameras
    from arthoi.geometry import look_at_T_cw

    centre = np.array([0.5, -0.2, 0.8])
    T_cw = look_at_T_cw(np.array([2.0, 1.0, 1.6]), centre)
    eye0 = np.linalg.inv(T_cw)[:3, 3]
    d0 = np.linalg.norm(eye0 - centre)
    elevation = np.arcsin((eye0 - centre)[2] / d0)
    for want in (0.0, 3.0 * d0):
        cams = orbit_cameras(centre, T_cw, 12, min_distance=want)
        eyes = np.stack([np.linalg.inv(P)[:3, 3] for P in cams])
        dist = np.linalg.norm(eyes - centre, axis=1)
        np.testing.assert_allclose(dist, max(d0, want), rtol=1e-9)
        np.testing.assert_allclose(np.arcsin((eyes - centre)[:, 2] / dist), elevation, atol=1e-9)
        # Every camera looks at the centre (it projects onto the optical axis).
        for P in cams:
            c = P[:3, :3] @ centre + P[:3, 3]
            assert c[2] > 0 and np.hypot(c[0], c[1]) < 1e-9 * c[2]
    np.testing.assert_allclose(np.linalg.inv(orbit_cameras(centre, T_cw, 4)[0])[:3, 3], eye0,
                               atol=1e-9)


def test_travel_across_the_line_of_sight():
    """A hidden hand's initial depth is a guess: its travel is judged across the line of
    sight only (a point moving straight away from the camera has travelled nothing there)."""
    from arthoi.stage2.contacts import _travel

    eye = np.zeros(3)
    X = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.5], [0.3, 0.0, 2.0]])
    assert np.isclose(_travel(X), 0.5)
    assert np.isclose(_travel(X, eye), 0.3)
    assert np.isclose(_travel(X[:2], eye), 0.0)


def test_first_touch_finds_the_grip_behind_a_hand_seen_at_a_grazing_angle():
    """A hand 3 cm above a table seen from a low eye hides the table ~14 cm beyond the grip;
    the held point is the table under the hand. Seen face on, it is the surface seen."""
    from scipy.spatial import cKDTree

    from arthoi.stage2.contacts import first_touch

    g = np.linspace(-0.5, 0.5, 201)
    table = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    tree = cKDTree(np.concatenate([table, np.zeros((len(table), 1))], 1))  # z = 0, 5 mm grid
    eye = np.array([-2.0, 0.0, 0.4])
    hands = np.array([[0.0, 0.0, 0.03], [0.1, 0.2, 0.03]])
    s = 0.4 / (0.4 - 0.03)
    behind = eye + s * (hands - eye)  # where the lines of sight meet the table
    assert np.allclose(behind[:, 2], 0) and (np.linalg.norm(behind - hands, axis=1) > 0.14).all()
    held, out = first_touch(eye, behind, tree, 0.03)
    foot = hands * [1, 1, 0]
    assert np.abs(held - foot).max() < 0.006
    assert (out[:, 2] > 0.9 * np.linalg.norm(out, axis=1)).all()  # the hand is above
    # Face on (looking down): the surface seen, the hand toward the eye.
    eye = np.array([0.0, 0.0, 2.0])
    X = np.array([[0.1, 0.1, 0.0]])
    held, out = first_touch(eye, X, tree, 0.03)
    assert np.abs(held - X).max() < 0.004
    assert out[0] / np.linalg.norm(out[0]) == pytest.approx([0, 0, 1], abs=0.05)


def test_a_hand_region_is_centred_where_asked_else_on_its_keypoints():
    """The contact region is a disk of the keypoints' spread; centred on a given centre (a
    clear hand's fitted body) where one is given, else on the keypoints' centre."""
    from arthoi.stage2.contacts import _HAND_LANDMARKS, hand_regions

    T, H, W = 2, 64, 80
    uv = np.full((T, 33, 2), np.nan)
    for side, c in (("left", (20.0, 30.0)), ("right", (60.0, 30.0))):
        ids = list(_HAND_LANDMARKS[side])
        uv[:, ids] = np.array(c) + np.array([[0, 0], [3, 0], [0, 3], [-3, 0]])
    kp = _Keypoints(uv)
    masks = np.ones((T, H, W), bool)
    centres = np.full((T, 2, 2), np.nan)
    centres[1, 0] = (26.0, 36.0)
    out = hand_regions(kp, masks, 2.0, 4.0, centres)
    plain = hand_regions(kp, masks, 2.0, 4.0)
    yy, xx = np.mgrid[0:H, 0:W]

    def centre(m):
        return np.array([xx[m].mean(), yy[m].mean()])

    keypoint_centre = uv[0, list(_HAND_LANDMARKS["left"])].mean(0)
    assert np.allclose(centre(out[0, 0]), keypoint_centre, atol=0.3)
    assert np.allclose(centre(out[1, 0]), (26.0, 36.0), atol=0.3)
    assert out[1, 0].sum() == pytest.approx(plain[1, 0].sum(), rel=0.05)  # same radius
    assert (out[:, 1] == plain[:, 1]).all() and (out[0] == plain[0]).all()


def test_gap_across_the_line_of_sight():
    """A hand's distance from its held point, whole or (depth a guess) across the line of
    sight only."""
    from arthoi.stage2.contacts import _gap

    X = np.array([[0.0, 0.0, 2.0]] * 3)
    H = np.array([[0.0, 0.0, 2.4], [0.1, 0.0, 2.0], [0.0, 0.3, 1.0]])
    assert np.isclose(_gap(X, H), 0.4)
    assert np.isclose(_gap(X, H, np.zeros(3)), 0.1)


def _hand_in_a_block(body, poses):
    """A standing body whose hanging right hand's fingers are in a block (its top face 3 cm
    below the wrist) moved by poses [T, 4, 4] as a moving part. Returns the motion, the
    block's ``ObjectSDF``, the wrist's joint index and ``inside(params)`` [T]: the hand's
    summed depth (collision term's measure) on each frame."""
    import trimesh

    from arthoi.config import Stage2Config
    from arthoi.stage2.sdf import ObjectSDF

    motion = _standing_motion(body, len(poses))
    hand = torch.as_tensor(body.hand_vertex_ids("right"))
    wrist = body.joint_index(body.hand_joint_names("right")[0])
    with torch.no_grad():
        w = body.forward(motion.params).joints[0, wrist].numpy()
    block = trimesh.creation.box((0.4, 0.4, 0.3))
    block.apply_translation([w[0], w[1], w[2] - 0.03 - 0.15])
    sdf = ObjectSDF.from_meshes(None, block, spacing=0.005)
    P = torch.as_tensor(poses, dtype=torch.float32)
    margin = Stage2Config().collision_margin_m

    def inside(params):
        with torch.no_grad():
            V = body.forward(params, vertex_ids=hand).vertices
        return torch.relu(margin - sdf(V, P)).sum(1).numpy()

    return motion, sdf, wrist, inside


def test_hands_deep_in_the_object_are_turned_out_at_the_wrist():
    """A block just below the hanging right hand's wrist holds its fingers: the turn-out
    leaves far less of the hand inside by turning the wrist alone; a frame where the block is
    away is left as it was."""
    from arthoi.body import load_body_model
    from arthoi.config import Stage2Config
    from arthoi.stage2.optimise import turn_hands_out

    body = load_body_model("anny")
    T = 2
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[1, :3, 3] = [5.0, 0.0, 0.0]  # the block elsewhere on frame 1
    motion, sdf, wrist, inside = _hand_in_a_block(body, poses)
    P = torch.as_tensor(poses, dtype=torch.float32)
    cfg = Stage2Config()
    with torch.no_grad():
        out0 = body.forward(motion.params)

    before = inside(motion.params)
    assert before[0] > 1.0 and before[1] == 0.0  # > 1 m of summed depth: the fingers are in
    p = turn_hands_out(body, motion.params, sdf, P, cfg)
    after = inside(p)
    assert after[0] < 0.2 * before[0]
    with torch.no_grad():
        out1 = body.forward(p)
    # Only the right wrist's rotation changed: every joint up to the wrist stays, frame 1 too.
    changed = np.flatnonzero((p.body_pose != motion.params.body_pose).any(-1).any(0).numpy())
    assert changed.tolist() == [wrist - 1]
    assert torch.equal(p.body_pose[1], motion.params.body_pose[1])
    fingers = set(body.hand_joint_names("right")[1:])
    keep = [i for i, n in enumerate(body.joint_names) if n not in fingers]
    np.testing.assert_allclose(out1.joints[:, keep].numpy(), out0.joints[:, keep].numpy(),
                               atol=1e-5)
    # Turned no further than allowed about each axis.
    from scipy.spatial.transform import Rotation

    turn = (Rotation.from_rotvec(motion.params.body_pose[0, wrist - 1].double().numpy()).inv()
            * Rotation.from_rotvec(p.body_pose[0, wrist - 1].double().numpy())).as_rotvec()
    assert np.abs(turn).max() <= np.radians(cfg.turn_hands_max_deg) + 1e-6
    assert np.linalg.norm(turn) > np.radians(10)


def test_a_run_of_deep_frames_gets_one_turn():
    """The block holding the hanging right hand's fingers shifts a little from frame to
    frame: each frame's turn stays within the fine grid around one turn for the run (turns
    chosen frame by frame jump between rotations of equal depth, and the landmark smoothness
    then moves the arm), and still leaves far less of the hand inside."""
    from scipy.spatial.transform import Rotation

    from arthoi.body import load_body_model
    from arthoi.config import Stage2Config
    from arthoi.stage2.optimise import turn_hands_out

    body = load_body_model("anny")
    T = 6
    poses = np.tile(np.eye(4), (T, 1, 1))
    rng = np.random.default_rng(3)
    poses[:5, :3, 3] = rng.uniform(-0.04, 0.04, (5, 3))  # the block jitters on frames 0-4
    poses[5, :3, 3] = [5.0, 0.0, 0.0]  # and is away on frame 5
    motion, sdf, wrist, inside = _hand_in_a_block(body, poses)
    P = torch.as_tensor(poses, dtype=torch.float32)
    cfg = Stage2Config()

    before = inside(motion.params)
    assert (before[:5] > 0.5).all() and before[5] == 0.0
    p = turn_hands_out(body, motion.params, sdf, P, cfg)
    assert inside(p)[:5].sum() < 0.2 * before[:5].sum()
    assert torch.equal(p.body_pose[5], motion.params.body_pose[5])
    own = Rotation.from_rotvec(motion.params.body_pose[:5, wrist - 1].double().numpy())
    turn = (own.inv() * Rotation.from_rotvec(p.body_pose[:5, wrist - 1].double().numpy())
            ).as_rotvec()
    fine = 2 * cfg.turn_hands_max_deg / 6 / 4  # degrees
    spread = np.degrees(turn.max(0) - turn.min(0))
    assert (spread <= 4 * fine + 1e-6).all(), spread


def test_mpjpe_better_counts_scenes_below_their_initial_motion():
    from arthoi.bench.stage2 import mpjpe_better

    rows = [("a", {"mpjpe_cm": 5.0, "initial_mpjpe_cm": 6.0}),
            ("b", {"mpjpe_cm": 6.0, "initial_mpjpe_cm": 6.0}),  # a tie is not better
            ("c", {"mpjpe_cm": 7.0, "initial_mpjpe_cm": 6.5}),
            ("d", {"error": "stage I: no motion"})]  # refused: counts in neither
    assert mpjpe_better(rows) == {"better": 1, "scenes": 3, "worse": ["b", "c"]}


def test_choose_holders_needs_a_point_that_moves_more_than_the_noise():
    """A grasp whose held point barely moves in the image (a closed drawer's 1 cm jitter,
    0.7 px) is held by no hand: the following error, whose denominator is then the
    keypoints' noise alone, is as low for a still hand as for one that holds."""
    from arthoi.config import Stage2Config
    from arthoi.stage2.contacts import choose_holders

    cfg = Stage2Config()
    G = 6
    path = np.zeros((G, 3))
    path[:, 0] = np.linspace(0, 0.2, G)  # the held point slides 20 cm
    hands = np.zeros((G, 2, 3))
    hands[:, 0, 0] = np.linspace(0, 0.2, G)  # the left hand goes with it

    def evidence(travel, error=0.5, followed=1.0, gap=0.1):
        return {"travel": travel, "error": error, "followed": followed, "offset_px": 1.0,
                "gap": gap, "path": path, "eye": None}

    holders, refused = choose_holders([evidence(10.0), None], hands, cfg)
    assert holders == [0] and not refused
    holders, refused = choose_holders([evidence(0.7, followed=-1.0), None], hands, cfg)
    assert holders == [] and "0.7 px" in refused["left"]
    # Followed no better than a still hand (error 1 or more): no hold either.
    holders, refused = choose_holders([evidence(10.0, error=1.2), None], hands, cfg)
    assert holders == [] and "error 1.20" in refused["left"]
    # A far hand is not considered; one whose point travels far more than it moved is refused.
    assert choose_holders([evidence(10.0, gap=0.4), None], hands, cfg) == ([], {})
    holders, refused = choose_holders([None, evidence(10.0)], hands, cfg)
    assert holders == [] and "travels 0.20 m" in refused["right"]
