"""The procedural prior on one small scene: files, formats and ground-truth self-consistency."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from arthoi.errors import SceneError
from arthoi.scene.format import load_scene
from arthoi.scene.gaussians import read_gaussians_ply
from arthoi.scene.video import read_mask_png, read_video
from arthoi.validate import contact_and_penetration, part_mask_consistency


def test_scene_folder_is_valid(small_scene):
    root = small_scene.root
    scene = load_scene(root)
    assert scene.image_size == (256, 256) and scene.has_human
    frames = read_video(scene.video)
    assert frames.shape == (32, 256, 256, 3)
    g = read_gaussians_ply(scene.object_gaussians)
    labels = np.load(root / "gt" / "part_labels.npy")
    assert labels.shape == (len(g),) and 0 < labels.sum() < len(g)
    art = json.loads((root / "gt" / "articulation.json").read_text())
    assert art["type"] == "revolute" and len(art["states"]) == 32
    assert np.isclose(np.linalg.norm(art["axis"]), 1.0)
    poses = np.load(root / "gt" / "part_poses.npy")
    assert poses.shape == (32, 4, 4) and np.allclose(poses[0], np.eye(4))
    human = np.load(root / "gt" / "human.npz")
    assert human["vertices"].shape[:2] == (32, 13718)
    assert human["joints"].shape[0] == 32 and len(human["joint_names"]) == human["joints"].shape[1]
    assert np.load(root / "gt" / "contacts.npy").shape == (32, 2)


def test_asset_carries_no_part_labels(small_scene):
    from plyfile import PlyData

    names = PlyData.read(str(small_scene.root / "object" / "gaussians.ply"))["vertex"].data.dtype.names
    assert not any("label" in n or "part" in n for n in names)


def test_texture_is_not_flat(small_scene):
    """Flow needs texture: the object region has strong local gradients."""
    frames = read_video(small_scene.root / "video.mp4")
    mask = read_mask_png(small_scene.root / "gt" / "masks" / "object" / "00000.png")
    gray = frames[0].astype(np.float32).mean(-1)
    gx = np.abs(np.diff(gray, axis=1))[mask[:, 1:] & mask[:, :-1]]
    assert np.percentile(gx, 75) > 2.0


def test_moving_gaussians_land_in_part_mask(small_scene):
    assert part_mask_consistency(small_scene.root) >= 0.95


def test_hand_drives_the_part(small_scene):
    contact, _, undriven = contact_and_penetration(small_scene.root)
    assert contact <= 0.02, f"hand {contact * 100:.1f} cm from the handle on a contact frame"
    assert undriven == 0, f"the part moves in {undriven} frames with no hand on it"
    assert np.load(small_scene.root / "gt" / "contacts.npy").any()


def test_no_body_vertex_inside_the_object(small_scene):
    """Every body vertex, not only the solver's collision sample (this scene had one 1.04 cm
    inside before vertices found deep join the collision set for another polish)."""
    _, depth, _ = contact_and_penetration(small_scene.root)
    assert depth <= 0.01, f"body vertex {depth * 100:.1f} cm inside the object"


def test_body_moves_at_human_speeds(small_scene):
    """No joint of the true motion jumps: the speed limits hold up to their soft penalty (the
    generator before them threw a head or a wrist 10-30 m/s between two frames), measured
    here from the written gt joints, and gt/meta.json records the same figures."""
    from arthoi.config import GenerateConfig
    from arthoi.validate import joint_speeds

    body, hand = joint_speeds(small_scene.root)
    cfg = GenerateConfig()
    assert body <= 1.3 * cfg.max_body_speed_m_s and hand <= 1.3 * cfg.max_hand_speed_m_s, \
        (body, hand)
    q = json.loads((small_scene.root / "gt" / "meta.json").read_text())["quality"]
    assert np.isclose(q["max_body_speed_m_s"], body, rtol=1e-3)
    assert np.isclose(q["max_hand_speed_m_s"], hand, rtol=1e-3)


def test_max_speeds_on_a_known_motion():
    from arthoi.priors.procedural.choreography import max_speeds

    names = ["root", "head", "wrist.L", "finger1-1.L"]
    J = np.zeros((5, 4, 3))
    J[:, 1, 0] = 0.05 * np.arange(5)  # head 5 cm a frame
    J[3:, 2, 1] = 0.2  # wrist 20 cm in one step
    J[:, 3, 2] = 0.01 * np.arange(5)
    body, hand = max_speeds(J, names, 24.0)
    assert np.isclose(body, 1.2) and np.isclose(hand, 4.8)
    assert max_speeds(J[:1], names, 24.0) == (0.0, 0.0)


def test_mediapipe_detects_the_person(small_scene):
    from arthoi.perception.pose import pose_detection_rate

    rate, _ = pose_detection_rate(read_video(small_scene.root / "video.mp4"))
    assert rate >= 0.9


def test_scene_loads_without_gt(small_scene, tmp_path):
    copy = tmp_path / "nogt"
    shutil.copytree(small_scene.root, copy)
    shutil.rmtree(copy / "gt")
    assert load_scene(copy).prompt == "Open the cabinet."


def test_bad_scene_errors_name_the_file(small_scene, tmp_path):
    copy = tmp_path / "bad"
    shutil.copytree(small_scene.root, copy, ignore=shutil.ignore_patterns("gt"))
    raw = json.loads((copy / "scene.json").read_text())
    raw["camera"]["K"] = [[1, 0], [0, 1]]
    (copy / "scene.json").write_text(json.dumps(raw))
    with pytest.raises(SceneError, match=r"scene.json: camera.K must be 3x3"):
        load_scene(copy)
    (copy / "scene.json").write_text("{not json")
    with pytest.raises(SceneError, match="invalid JSON"):
        load_scene(copy)
    raw["camera"]["K"] = [[200, 0, 128], [0, 200, 128], [0, 0, 1]]
    raw["image_size"] = [320, 256]
    (copy / "scene.json").write_text(json.dumps(raw))
    with pytest.raises(SceneError, match="video.mp4: video is 256x256 but scene.json"):
        load_scene(copy)


def test_cli_unknown_prompt_is_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "arthoi", "generate", "--prompt", "Open the piano",
                        "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "names no supported object" in r.stderr
    assert not (tmp_path / "x").exists()


def test_import_is_light():
    code = ("import sys, arthoi, arthoi.scene, arthoi.cli; "
            "heavy = [m for m in ('anny', 'mediapipe', 'pyrender', 'gsplat', 'warp') "
            "if m in sys.modules]; print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_cli_generate_end_to_end(tmp_path):
    out = tmp_path / "scene"
    r = subprocess.run([sys.executable, "-m", "arthoi", "generate", "--prompt",
                        "Pull open the drawer", "--frames", "8", "--size", "128", "--seed", "2",
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "scene written to" in r.stdout
    scene = load_scene(out)
    assert scene.image_size == (128, 128)
    assert json.loads((out / "scene.json").read_text())["generator"]["category"] == "drawer"


def test_view_score_counts_the_moving_surface_a_tracker_sees():
    """A 0.4 m plate 2 m in front of an f = 200 px camera covers f^2 A / z^2 = 1600 px; moved
    sideways 0.3 m (30 px, beyond the 24 px cap) on the second of two sampled frames it scores
    1600 * mean(0, 1) + 0.05 * 1600 = 880. Hidden behind a wall, or turned away, it scores 0."""
    from arthoi.geometry import look_at_T_cw
    from arthoi.priors.procedural.generator import _view_score

    K = np.array([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]])
    T_cw = look_at_T_cw(np.array([0.0, -2.0, 0.0]), np.zeros(3))
    g = np.linspace(-0.2, 0.2, 41)
    plate = np.stack(np.meshgrid(g, [0.0], g, indexing="ij"), -1).reshape(-1, 3)
    part = np.stack([plate, plate + [0.3, 0.0, 0.0]])
    towards = np.broadcast_to([0.0, -1.0, 0.0], part.shape)
    nobody = np.full((2, 1, 3), 50.0)
    none = np.zeros((0, 3))
    score = _view_score(K, T_cw, part, towards, 0.16, none, nobody, 256)
    assert score == pytest.approx(880.0, rel=0.05)
    assert _view_score(K, T_cw, part, -towards, 0.16, none, nobody, 256) == 0.0
    g2 = np.linspace(-0.6, 0.9, 80)
    wall = np.stack(np.meshgrid(g2, [-0.5], g2, indexing="ij"), -1).reshape(-1, 3)
    assert _view_score(K, T_cw, part, towards, 0.16, wall, nobody, 256) == 0.0


def test_person_view_counts_the_body_the_object_hides_and_side_on_views():
    """A column of body points 3 m in front of the camera: all seen with nothing in front, half
    seen behind a plate covering its lower half; seen from the back |cos| = 1, side-on 0."""
    from arthoi.geometry import look_at_T_cw
    from arthoi.priors.procedural.generator import _person_view

    K = np.array([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]])
    T_cw = look_at_T_cw(np.array([0.0, -3.0, 0.9]), np.array([0.0, 0.0, 0.9]))
    z = np.linspace(0.05, 1.75, 35)
    body = np.stack(np.meshgrid([-0.1, 0.0, 0.1], [0.0], z, indexing="ij"), -1).reshape(1, -1, 3)
    nothing = np.full((1, 1, 3), 50.0)
    away = np.array([0.0, 1.0])  # facing away from the camera
    seen, cos = _person_view(K, T_cw, body, nothing, np.zeros((0, 3)), away, 256)
    assert seen == 1.0 and cos == pytest.approx(1.0)
    g = np.linspace(-0.4, 0.4, 60)
    plate = np.stack(np.meshgrid(g, [-0.5], np.linspace(0.0, 0.9, 60), indexing="ij"),
                     -1).reshape(1, -1, 3)
    seen, _ = _person_view(K, T_cw, body, plate, np.zeros((0, 3)), away, 256)
    assert seen == pytest.approx(0.5, abs=0.06)
    _, cos = _person_view(K, T_cw, body, nothing, np.zeros((0, 3)), np.array([1.0, 0.0]), 256)
    assert cos == pytest.approx(0.0, abs=1e-6)


def test_part_follows_only_a_hand_on_its_path():
    """follow_hand: palms on the handle's path re-time the part to where they are; a palm
    that missed the handle (10 cm beside it) does not move it, although a point of the path
    is nearest to it."""
    from arthoi.priors.procedural.assets import make_object
    from arthoi.priors.procedural.choreography import Timeline, follow_hand

    obj = make_object("drawer", "open", np.random.default_rng(0))
    g = obj.grasps[0]
    lo, hi = obj.limits
    T = 12
    scripted = lo + (hi - lo) * np.clip((np.arange(T) - 3) / 6, 0, 1)
    contact = np.arange(T) >= 2
    tl = Timeline(scripted, contact, 0, 2, T - 1, False)
    # The hands lag the script by one frame: the part follows them, not the script.
    lag = np.concatenate([[lo], scripted[:-1]])
    palms = np.stack([obj.part_pose(s)[:3, :3] @ g.point + obj.part_pose(s)[:3, 3] for s in lag])
    out = follow_hand(obj, tl, {g.side: palms})
    assert np.allclose(out.states, lag, atol=(hi - lo) / 1000)
    # Frame 5's palm is 10 cm beside the handle, along the bar: it holds nothing, so the part
    # keeps frame 4's state there.
    off = palms.copy()
    off[5] += 0.10 * g.bar_axis
    out = follow_hand(obj, tl, {g.side: off})
    assert abs(out.states[5] - lag[4]) < (hi - lo) / 1000
    assert np.allclose(out.states[6:], lag[6:], atol=(hi - lo) / 1000)


def test_suite_scenes_of_another_generator_version_are_made_again(tmp_path):
    from arthoi.bench.suites import Suite, _matches
    from arthoi.priors.procedural.generator import GENERATOR_VERSION

    suite = Suite("t", (("fridge", 0),), 48, 256)
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "meta.json").write_text(json.dumps({"category": "fridge", "seed": 0}))
    for version, expected in ((GENERATOR_VERSION, True), (GENERATOR_VERSION - 1, False),
                              (None, False)):
        gen = {"frames": 48} | ({} if version is None else {"version": version})
        (tmp_path / "scene.json").write_text(json.dumps({"generator": gen,
                                                         "image_size": [256, 256]}))
        assert _matches(tmp_path, suite, "fridge", 0) is expected
