"""The initial human motion: keypoints, the body fit, the SMPL-X backend and the GVHMR importer.

The fit is checked on synthesised keypoints (a body posed with a known pose, projected through a
known camera); MediaPipe on frames of the generated ``small_scene``; the SMPL-X backend and the
GVHMR parser on synthetic model and results files.
"""

import contextlib
import io

import numpy as np
import pytest
import roma
import torch

from arthoi.body.base import BodyParams
from arthoi.errors import ArthoiError, SceneError
from arthoi.perception.body_fit import InitialMotion, fit_initial_motion, fit_rig
from arthoi.perception.keypoints import LANDMARK_NAMES, Keypoints, landmark_map
from arthoi.scene.format import Camera

# --- synthetic keypoints ---------------------------------------------------------------------


def _look_at_camera(eye, target, f=300.0, size=256) -> Camera:
    """OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the world
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    return Camera(K=K, T_cw=T, width=size, height=size)


def _true_motion(body, T=6):
    """A person of a non-mean shape standing on z = 0 (feet planted), raising the left arm,
    bending the elbows and the right knee and leaning a little."""
    rig = fit_rig(body)
    slot = {n: i for i, n in enumerate(rig.free)}
    shape = body.default_shape().clone()
    shape[body.shape_names.index("height")] = 0.65
    tau = torch.linspace(0, 1, T)[:, None]
    q = rig.relaxed[None].repeat(T, 1, 1)
    for (hinge_slot, axis, _, _), amount in zip(rig.hinges, (1.2, 0.05, 0.3, 0.4)):
        # elbow L, knee L, elbow R, knee R
        q[:, hinge_slot] = q[:, hinge_slot] + amount * tau * axis
    q[:, slot["upperarm01.L"]] += tau * torch.tensor([-0.6, 0.0, 0.0])  # arm forwards
    q[:, slot["spine03"]] += tau * torch.tensor([-0.15, 0.0, 0.0])  # a slight lean
    pose = torch.zeros(T, len(body.joint_names) - 1, 3)
    pose[:, rig.free_index] = q
    go = torch.tensor([0.0, 0.0, 0.5]).repeat(T, 1)  # turned towards the camera
    p = BodyParams(go, torch.tensor([0.1, 0.05, 0.0]).repeat(T, 1), pose, shape)
    lm = landmark_map(body)
    with torch.no_grad():
        soles = body.forward(p, vertex_ids=rig.sole_ids).vertices
    p.transl[:, 2] -= soles[..., 2].min(1).values  # the lowest sole point on the floor
    with torch.no_grad():
        out = body.forward(p, vertex_ids=lm.vertex_ids)
    return p, out.joints.numpy(), lm.from_output(out).double().numpy()


def _synth_keypoints(camera: Camera, X: np.ndarray, noise_px=0.0, seed=0) -> Keypoints:
    uv, _ = camera.project(X)
    uv = uv + np.random.default_rng(seed).normal(0, noise_px, uv.shape) if noise_px else uv
    Xc = X @ camera.T_cw[:3, :3].T + camera.T_cw[:3, 3]
    hips = [LANDMARK_NAMES.index("left_hip"), LANDMARK_NAMES.index("right_hip")]
    world = Xc - Xc[:, hips].mean(1, keepdims=True)  # MediaPipe: hip-centred, camera axes
    T = len(X)
    return Keypoints(uv, np.ones((T, 33)), world, np.ones(T, bool), (camera.width, camera.height))


@pytest.fixture(scope="module")
def scenario(body):
    camera = _look_at_camera([1.0, -3.2, 1.3], [0.0, 0.0, 0.9])
    params, joints, X = _true_motion(body)
    return camera, params, joints, X


def _mpjpe(body, a, b):
    ids = [body.joint_index(n) for n in fit_rig(body).limb_joints]
    return float(np.linalg.norm(a[:, ids] - b[:, ids], axis=-1).mean())


def test_fit_recovers_a_known_pose(body, scenario):
    camera, params, joints, X = scenario
    kp = _synth_keypoints(camera, X, noise_px=0.5)
    motion = fit_initial_motion(kp, camera, body)
    assert motion.joints.shape == joints.shape
    assert _mpjpe(body, motion.joints, joints) < 0.05  # metres, world frame, no alignment
    assert np.nanmean(motion.keypoints2d_error_px) < 2.0
    assert abs(float(motion.params.shape[body.shape_names.index("height")]) - 0.65) < 0.1
    assert not motion.interpolated.any()


def test_missed_frames_are_interpolated_and_flagged(body, scenario):
    camera, params, joints, X = scenario
    kp = _synth_keypoints(camera, X)
    missed = np.array([False, False, True, True, False, False])
    kp.detected[missed] = False
    kp.uv[missed] = np.nan  # what detect_keypoints returns without a detection
    kp.world[missed] = np.nan
    kp.confidence[missed] = 0.0
    motion = fit_initial_motion(kp, camera, body)
    np.testing.assert_array_equal(motion.interpolated, missed)
    err = np.linalg.norm(motion.joints - joints, axis=-1)
    ids = [body.joint_index(n) for n in fit_rig(body).limb_joints]
    assert err[missed][:, ids].mean() < 0.06  # filled from their neighbours
    assert np.isfinite(motion.joints).all()


def test_false_detections_are_rejected(body, scenario):
    """A burst of detections on something else (shifted by a body height) is dropped and
    filled in, not fitted."""
    from arthoi.perception.body_fit import reject_false_detections

    camera, params, joints, X = scenario
    kp = _synth_keypoints(camera, X)
    kp.uv[2:4] += np.array([120.0, 30.0])
    kp.detected[4] = False
    kp.uv[4] = np.nan
    trusted = reject_false_detections(kp)
    np.testing.assert_array_equal(trusted, [True, True, False, False, False, True])
    motion = fit_initial_motion(kp, camera, body)
    np.testing.assert_array_equal(motion.interpolated, ~trusted)
    assert _mpjpe(body, motion.joints, joints) < 0.08


def test_no_detection_is_an_error(body, scenario):
    camera, _, _, X = scenario
    kp = _synth_keypoints(camera, X)
    kp.detected[:] = False
    with pytest.raises(ArthoiError, match="no person detected"):
        fit_initial_motion(kp, camera, body)


def test_landmark_map_conventions(body):
    """Weights sum to one; at rest, "left" landmarks are on the person's left (+x for Anny),
    the nose in front of the head (-y), heels behind the ankles and below them."""
    lm = landmark_map(body)
    total = lm.joint_weights.sum(1) + lm.vertex_weights.sum(1)
    assert torch.allclose(total, torch.ones(33))
    with torch.no_grad():
        X = lm.from_output(body.forward(body.zero_params(1), vertex_ids=lm.vertex_ids))[0]
    L = {n: X[i] for i, n in enumerate(LANDMARK_NAMES)}
    for part in ("shoulder", "elbow", "hip", "knee", "ankle", "eye", "ear", "heel"):
        assert L[f"left_{part}"][0] > 0 > L[f"right_{part}"][0]
    head = body.forward(body.zero_params(1)).joints[0, body.joint_index("head")]
    assert L["nose"][1] < head[1] - 0.05
    for s in ("left", "right"):
        assert L[f"{s}_heel"][1] > L[f"{s}_ankle"][1] and L[f"{s}_heel"][2] < L[f"{s}_ankle"][2]
        assert L[f"{s}_foot_index"][1] < L[f"{s}_ankle"][1] - 0.08
    assert L["left_shoulder"][2] > L["left_elbow"][2] > L["left_hip"][2] > L["left_knee"][2]


def test_initial_motion_round_trip(tmp_path, body, scenario):
    _, params, joints, _ = scenario
    T = len(joints)
    m = InitialMotion(params=params, joints=joints, joint_names=list(body.joint_names),
                      keypoints2d_error_px=np.linspace(1, 2, T),
                      interpolated=np.arange(T) % 2 == 0, model="anny")
    m.save(tmp_path / "motion.npz")
    back = InitialMotion.load(tmp_path / "motion.npz")
    assert back.joint_names == m.joint_names and back.model == "anny"
    np.testing.assert_allclose(back.joints, joints, atol=1e-6)
    np.testing.assert_array_equal(back.interpolated, m.interpolated)
    for k in ("global_orient", "transl", "body_pose", "shape"):
        np.testing.assert_allclose(getattr(back.params, k).numpy(), getattr(params, k).numpy(),
                                   atol=1e-6)
    (tmp_path / "bad.npz").write_bytes(b"not a zip file")
    with pytest.raises(SceneError, match="bad.npz"):
        InitialMotion.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "partial.npz", joints=joints)
    with pytest.raises(SceneError, match="partial.npz.*missing"):
        InitialMotion.load(tmp_path / "partial.npz")


# --- MediaPipe on rendered frames ------------------------------------------------------------


def test_mediapipe_keypoints_match_projected_ground_truth(small_scene, body):
    """Detections on frames of a generated scene land near the ground-truth body's landmarks
    (checks the pixel convention, the left/right naming and the landmark definitions)."""
    from arthoi.bench.body_fit import _gt, gt_landmarks
    from arthoi.perception.body_fit import _BODY
    from arthoi.perception.keypoints import detect_keypoints
    from arthoi.scene.format import load_scene
    from arthoi.scene.video import read_video

    root = small_scene.path if hasattr(small_scene, "path") else small_scene.root
    scene = load_scene(root)
    n = 6  # early frames: the person stands clear of the object
    frames = read_video(scene.video)[:n]
    kp = detect_keypoints(frames)
    assert kp.detected.all()
    _, gt_params = _gt(root)
    uv_gt, _ = scene.camera.project(gt_landmarks(body, gt_params)[:n])
    ok = kp.confidence[:, _BODY] > 0.8
    err = np.linalg.norm(kp.uv[:, _BODY] - uv_gt[:, _BODY], axis=-1)[ok]
    assert ok.sum() >= 20, ok.sum()
    assert np.median(err) < 5.0, np.median(err)
    assert err.mean() < 8.0, err.mean()


# --- SMPL-X backend and the GVHMR importer (synthetic files) --------------------------------

def _smplx_module(path, batch_size):
    smplx = pytest.importorskip("smplx")
    with contextlib.redirect_stdout(io.StringIO()):  # its "only 10 shape coefficients" note
        return smplx.SMPLX(str(path), num_betas=10, use_pca=False, flat_hand_mean=False,
                           batch_size=batch_size)


def _random_smplx_params(body, T=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = body.zero_params(T)
    p.body_pose = 0.3 * torch.randn(p.body_pose.shape, generator=g)
    p.global_orient = torch.randn(T, 3, generator=g)
    p.transl = torch.randn(T, 3, generator=g)
    p.shape = torch.randn(body.num_betas, generator=g)
    return p


def test_smplx_backend_matches_smplx(smplx_body, smplx_file):
    p = _random_smplx_params(smplx_body)
    ours = smplx_body.forward(p)
    with torch.no_grad():
        ref = _smplx_module(smplx_file, 3)(**smplx_body.smplx_inputs(p))
    assert torch.allclose(ours.vertices, ref.vertices, atol=1e-5)
    assert torch.allclose(ours.joints, ref.joints[:, :55], atol=1e-5)
    assert torch.allclose(ours.joints[:, 0], p.transl, atol=1e-6)  # transl = pelvis, world
    ids = torch.arange(0, smplx_body.num_vertices, 13)
    sub = smplx_body.forward(p, vertex_ids=ids).vertices
    assert torch.allclose(sub, ours.vertices[:, ids], atol=1e-5)
    # Joint frames: rotations are proper, translations are the joints.
    R = ours.joint_frames[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.allclose(ours.joint_frames[..., :3, 3], ours.joints)


def test_smplx_rest_pose_is_z_up(smplx_body):
    """SMPL-X is y-up facing +z; in our world the rest body stands along +z and faces -y."""
    out = smplx_body.forward(smplx_body.zero_params(1))
    J = {n: out.joints[0, i] for i, n in enumerate(smplx_body.joint_names)}
    assert J["head"][2] > J["pelvis"][2] + 0.5 > J["left_ankle"][2] + 1.0
    assert J["left_foot"][1] < J["left_ankle"][1] - 0.05  # toes point to -y
    assert J["left_wrist"][0] > 0.5 > -0.5 > J["right_wrist"][0]  # the left side is +x
    from arthoi.body.smplx_model import SmplxBody

    # Only the mean hand pose moves vertices away from the template rotated y-up -> z-up.
    flat = SmplxBody(smplx_body.path, flat_hand_mean=True).forward(smplx_body.zero_params(1))
    rest = smplx_body.v_template - smplx_body.J_template[0]
    R_zup = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert torch.allclose(flat.vertices[0], rest @ R_zup.T, atol=1e-5)


def _gvhmr_file(path, T=4, seed=1, K=None):
    g = torch.Generator().manual_seed(seed)
    incam = {"global_orient": torch.randn(T, 3, generator=g),
             "body_pose": 0.2 * torch.randn(T, 63, generator=g),
             "betas": (0.5 * torch.randn(1, 10, generator=g)).repeat(T, 1),
             "transl": torch.tensor([0.1, 0.2, 3.0]) + 0.05 * torch.randn(T, 3, generator=g)}
    K = torch.tensor([[250.0, 0, 128], [0, 250, 128], [0, 0, 1]]) if K is None else K
    torch.save({"smpl_params_incam": incam, "smpl_params_global": dict(incam),
                "K_fullimg": K.repeat(T, 1, 1), "net_outputs": {"pred_x": torch.zeros(1, T, 8)}},
               path)
    return incam, K


def _camera_at(seed=0):
    R = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.2, 0.5])).double().numpy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.2, -0.1, 0.5]
    K = np.array([[250.0, 0, 128], [0, 250, 128], [0, 0, 1]])
    return Camera(K=K, T_cw=T, width=256, height=256)


def test_gvhmr_incam_results_land_in_the_world(tmp_path, smplx_body, smplx_file):
    from arthoi.perception.gvhmr import load_gvhmr

    incam, _ = _gvhmr_file(tmp_path / "hmr4d_results.pt")
    camera = _camera_at()
    motion = load_gvhmr(tmp_path / "hmr4d_results.pt", smplx_body, camera)
    assert motion.model == "smplx" and motion.source == "gvhmr"
    assert np.isnan(motion.keypoints2d_error_px).all() and not motion.interpolated.any()
    with torch.no_grad():
        ref = _smplx_module(smplx_file, 4)(**incam)
    T_wc = camera.T_wc
    expected = ref.vertices.double().numpy() @ T_wc[:3, :3].T + T_wc[:3, 3]
    ours = smplx_body.forward(motion.params).vertices.double().numpy()
    np.testing.assert_allclose(ours, expected, atol=1e-4)
    np.testing.assert_allclose(motion.joints[:, 0], motion.params.transl.numpy(), atol=1e-5)


def test_gvhmr_other_focal_length_keeps_the_pelvis_pixel(tmp_path, smplx_body):
    from arthoi.perception.gvhmr import load_gvhmr

    K_g = torch.tensor([[500.0, 0, 120], [0, 500, 130], [0, 0, 1]])
    incam, _ = _gvhmr_file(tmp_path / "r.pt", K=K_g)
    camera = _camera_at()
    motion = load_gvhmr(tmp_path / "r.pt", smplx_body, camera)
    J0 = smplx_body.rest_joints(incam["betas"][0])[0]
    pelvis_c = (J0 + incam["transl"]).double().numpy()
    pix_g = pelvis_c @ K_g.double().numpy().T
    uv, z = camera.project(motion.joints[:, 0])
    np.testing.assert_allclose(uv, pix_g[:, :2] / pix_g[:, 2:], atol=1e-3)
    np.testing.assert_allclose(z, pelvis_c[:, 2] * 250.0 / 500.0, rtol=1e-4)


def test_bad_files_name_the_file(tmp_path, smplx_body):
    from arthoi.body.smplx_model import SmplxBody
    from arthoi.perception.gvhmr import load_gvhmr

    camera = _camera_at()
    with pytest.raises(SceneError, match="missing.pt.*does not exist"):
        load_gvhmr(tmp_path / "missing.pt", smplx_body, camera)
    (tmp_path / "garbage.pt").write_bytes(b"\x00garbage")
    with pytest.raises(SceneError, match="garbage.pt.*cannot read"):
        load_gvhmr(tmp_path / "garbage.pt", smplx_body, camera)
    torch.save({"smpl_params_global": {}}, tmp_path / "noincam.pt")
    with pytest.raises(SceneError, match="noincam.pt.*smpl_params_incam"):
        load_gvhmr(tmp_path / "noincam.pt", smplx_body, camera)
    torch.save({"smpl_params_incam": {"global_orient": torch.zeros(2, 3),
                                      "body_pose": torch.zeros(2, 60),
                                      "betas": torch.zeros(2, 10), "transl": torch.zeros(2, 3)}},
               tmp_path / "shape.pt")
    with pytest.raises(SceneError, match="shape.pt.*body_pose"):
        load_gvhmr(tmp_path / "shape.pt", smplx_body, camera)
    # A pickled object that weights_only loading refuses (it would run code otherwise).
    torch.save({"smpl_params_incam": Camera}, tmp_path / "code.pt")
    with pytest.raises(SceneError, match="code.pt"):
        load_gvhmr(tmp_path / "code.pt", smplx_body, camera)
    with pytest.raises(SceneError, match="nothing.npz.*does not exist"):
        SmplxBody(tmp_path / "nothing.npz")
    (tmp_path / "SMPLX_NEUTRAL.pkl").write_bytes(b"x")
    with pytest.raises(SceneError, match="SMPLX_NEUTRAL.pkl.*npz"):
        SmplxBody(tmp_path / "SMPLX_NEUTRAL.pkl")
    np.savez(tmp_path / "half.npz", v_template=np.zeros((10475, 3)))
    with pytest.raises(SceneError, match="half.npz.*missing"):
        SmplxBody(tmp_path / "half.npz")


def test_fit_with_the_smplx_backend(smplx_body):
    """The fit is backend-agnostic: on the synthetic SMPL-X humanoid, synthesised keypoints of
    a posed body (its own rig's relaxed pose, one elbow and one knee bent) are recovered."""
    from arthoi.body.smplx_model import SMPLX_JOINT_NAMES

    rig = fit_rig(smplx_body)
    T = 4
    pose = torch.zeros(T, 54, 3)
    q = rig.relaxed[None].repeat(T, 1, 1)
    tau = torch.linspace(0, 1, T)[:, None]
    for (slot, axis, _, _), amount in zip(rig.hinges, (1.0, 0.0, 0.0, 0.5)):
        q[:, slot] = q[:, slot] + amount * tau * axis
    pose[:, rig.free_index] = q
    p = BodyParams(torch.tensor([0.0, 0.0, 0.6]).repeat(T, 1),
                   torch.tensor([0.1, 0.0, 0.0]).repeat(T, 1), pose, smplx_body.default_shape())
    with torch.no_grad():
        p.transl[:, 2] -= smplx_body.forward(p, vertex_ids=rig.sole_ids).vertices[..., 2].min()
        lm = landmark_map(smplx_body)
        out = smplx_body.forward(p, vertex_ids=lm.vertex_ids)
    camera = _look_at_camera([1.0, -3.2, 1.3], [0.0, 0.0, 0.9])
    kp = _synth_keypoints(camera, lm.from_output(out).double().numpy())
    motion = fit_initial_motion(kp, camera, smplx_body)
    assert motion.model == "smplx" and motion.joint_names == SMPLX_JOINT_NAMES
    assert _mpjpe(smplx_body, motion.joints, out.joints.numpy()) < 0.05
    assert np.nanmean(motion.keypoints2d_error_px) < 2.0


def test_stage2_without_the_object_rests_at_the_fit(body, scenario):
    """Stage II's human-reconstruction term is the fit's own objective: with the object's
    terms off the refined body stays where the fit put it, also where the keypoints are noisy
    low-confidence guesses (a hidden leg), which a re-fit of its own would move."""
    from arthoi.config import BodyFitConfig, Stage2Config
    from arthoi.stage2.contacts import ContactTargets
    from arthoi.stage2.optimise import refine_human

    camera, _, _, X = scenario
    kp = _synth_keypoints(camera, X, noise_px=3.0, seed=1)
    leg = [LANDMARK_NAMES.index(f"right_{n}") for n in ("knee", "ankle", "heel", "foot_index")]
    kp.confidence[:, leg] = 0.4
    motion = fit_initial_motion(kp, camera, body)
    T = motion.num_frames
    nan = np.full((T, 2, 3), np.nan)
    none = ContactTargets(np.zeros(T, bool), np.zeros((T, 2), bool), nan, nan.copy(),
                          np.zeros((T, 2)))
    masks = np.ones((T, camera.height, camera.width), bool)
    cfg = Stage2Config(use_contact=False, use_collision=False, use_foot_sliding=False,
                       grasp=False)
    out = refine_human(body, motion, kp, masks, np.zeros_like(masks), camera,
                       (np.array([0.0, 0.0, 1.0]), 0.0), None, np.tile(np.eye(4), (T, 1, 1)),
                       none, cfg, BodyFitConfig())
    ids = [body.joint_index(n) for n in fit_rig(body).limb_joints]
    drift = np.linalg.norm(out.joints[:, ids] - motion.joints[:, ids], axis=-1)
    # (with a re-fitting loss of Stage II's own: 8.7 cm)
    assert drift.max() < 0.02, drift.max()
    assert drift.mean() < 0.005, drift.mean()
