"""The observation cache, the object's rendered view and Stage I's track split."""

import numpy as np
import pytest

from arthoi.config import Stage1Config
from arthoi.perception.cache import cache_key, cached, read_arrays, write_arrays
from arthoi.perception.tracks import Tracks
from arthoi.stage1.segment import classify_tracks, moved_frames, part_prompts, part_regions


def test_cache_computes_once_and_follows_its_key(tmp_path):
    calls = []

    def compute(v):
        def run():
            calls.append(v)
            return {"x": np.full(3, v)}
        return run

    k1, k2 = cache_key({"a": 1}, np.arange(3)), cache_key({"a": 2}, np.arange(3))
    assert k1 != k2 and k1 == cache_key({"a": 1}, np.arange(3))
    a = cached(tmp_path, "thing", k1, compute(1), write_arrays, read_arrays)
    b = cached(tmp_path, "thing", k1, compute(1), write_arrays, read_arrays)
    assert calls == [1] and (a["x"] == b["x"]).all()
    c = cached(tmp_path, "thing", k2, compute(2), write_arrays, read_arrays)
    assert calls == [1, 2] and (c["x"] == 2).all()
    # The stale entry is gone; no temporary files are left behind.
    assert [p.name for p in (tmp_path / "priors").iterdir()] == [f"thing-{k2}.npz"]
    # A corrupt entry is recomputed, not trusted.
    (tmp_path / "priors" / f"thing-{k2}.npz").write_bytes(b"not an npz")
    cached(tmp_path, "thing", k2, compute(2), write_arrays, read_arrays)
    assert calls == [1, 2, 2]
    cached(tmp_path, "thing", k2, compute(3), write_arrays, read_arrays, enabled=False)
    assert calls == [1, 2, 2, 3]


def _synthetic_tracks(T=10):
    """Four static tracks and four on a part sliding 3 px per frame to the right; one more on
    the person, one outside the object."""
    xy0 = np.array([[10, 10], [12, 10], [10, 12], [12, 12],  # static
                    [30, 10], [32, 10], [30, 12], [32, 12],  # moving
                    [20, 40],  # on the person
                    [60, 60]], np.float32)  # off the object
    xy = np.repeat(xy0[None], T, 0)
    xy[:, 4:8, 0] += 3.0 * np.arange(T)[:, None]
    visible = np.ones((T, len(xy0)), bool)
    visible[5:7, 5] = False  # hidden for a while
    return Tracks(xy, visible, np.zeros(len(xy0), np.int64))


def test_classify_tracks_by_displacement():
    tr = _synthetic_tracks()
    H = W = 64
    obj = np.zeros((H, W), bool)
    obj[5:45, 5:45] = True
    person = np.zeros((H, W), bool)
    person[35:45, 15:25] = True
    cls = classify_tracks(tr, obj, person, Stage1Config(tau_f=0.1))  # 9 px at 64x64
    assert list(cls.object_ids) == list(range(8))
    assert list(cls.dynamic) == [False] * 4 + [True] * 4
    np.testing.assert_allclose(cls.displacement[4:], 27.0)
    assert cls.threshold_px == pytest.approx(0.1 * np.hypot(64, 64))
    moved = moved_frames(tr, cls, Stage1Config(moving_state_frac=0.3))
    assert list(moved) == [False] * 3 + [True] * 7  # 3t >= 0.3 * 27
    pos, neg = part_prompts(tr, cls)
    assert len(pos[5]) == 3 and len(neg[5]) == 4  # track 5 is hidden on frame 5
    np.testing.assert_allclose(np.sort(pos[9][:, 0]), [57, 57, 59, 59])
    reg = part_regions(obj, pos, margin_px=2)
    assert reg[0][10, 10] and reg[9][11, 58] and not reg[9][30, 62]


def test_object_view_matches_the_rendered_video(small_scene):
    """The object's Gaussians rendered with our rasteriser (initial state, and the gt part moved
    by its gt pose) cover the object's gt mask in the video frames."""
    from arthoi.perception.object_view import render_object
    from arthoi.scene.format import load_scene
    from arthoi.scene.gaussians import read_gaussians_ply
    from arthoi.scene.video import read_mask_png

    root = small_scene.root
    scene = load_scene(root)
    g = read_gaussians_ply(scene.object_gaussians)
    poses = np.load(root / "gt" / "part_poses.npy")
    last = len(poses) - 1
    view = render_object(g, scene.camera, np.load(root / "gt" / "part_labels.npy"),
                         poses[[0, last]])
    for k, t in enumerate((0, last)):
        gt = read_mask_png(root / "gt" / "masks" / "object" / f"{t:05d}.png") > 0
        person = read_mask_png(root / "gt" / "masks" / "human" / f"{t:05d}.png") > 0
        mine = view.mask()[k] & ~person
        assert (mine & gt).sum() / (mine | gt).sum() > 0.85
        assert np.isfinite(view.depth[k][mine & gt]).all()


def test_observe_runs_without_ground_truth(small_scene, tmp_path):
    """The observation step reads the scene, never gt/: it runs the same with gt/ deleted, and
    a second call is served from priors/."""
    import shutil

    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene

    copy = tmp_path / "nogt"
    shutil.copytree(small_scene.root, copy, ignore=shutil.ignore_patterns("priors"))
    shutil.rmtree(copy / "gt")
    obs = observe(load_scene(copy))
    T = len(obs.frames)
    assert obs.tracks.num_frames == T and len(obs.tracks) > 50
    assert obs.human_masks.shape[0] == T and obs.human_masks.any()
    assert obs.motion is not None and obs.motion.joints.shape[0] == T
    assert obs.object_mask.sum() > 500
    again = observe(load_scene(copy))
    assert all(v == 0.0 for k, v in again.timings.items() if k != "read_video")
    np.testing.assert_array_equal(again.tracks.xy, obs.tracks.xy)
    assert not (copy / "gt").exists()
