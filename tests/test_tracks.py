"""Point tracks: the default tracker on synthetic motion with known answers, the CoTracker
importer, the Tracks file round trip, and the ground-truth tracks of the benchmark."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from arthoi.bench.perception_gt import evaluate_tracks, gt_tracks
from arthoi.config import TrackConfig
from arthoi.errors import ArthoiError, SceneError, ShapeError
from arthoi.perception.tracks import Tracks, load_cotracker, run_tracker, track_points
from arthoi.scene.video import write_depth_png, write_mask_png

H = W = 96


def _texture(seed: int, size: int = H) -> np.ndarray:
    """Smoothed noise with a contrast like real surfaces, float32 grey levels."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 1.5)
    return (img - img.mean()) / img.std() * 45 + 128


def _rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(np.round(grey), 0, 255).astype(np.uint8)[..., None], 3, -1)


def _affine(t: int) -> np.ndarray:
    """[2, 3] motion of frame t: rotation 1.5°/frame about the centre + sub-pixel drift."""
    ang = np.deg2rad(1.5 * t)
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    c = np.array([W / 2, H / 2])
    M = np.zeros((2, 3))
    M[:, :2] = R
    M[:, 2] = c + np.array([0.63, 0.37]) * t - R @ c
    return M


@pytest.fixture(scope="module")
def moving_clip():
    """12 frames of a texture under known rotation + translation, and the motion."""
    tex = _texture(0)
    frames = np.stack([_rgb(cv2.warpAffine(tex, _affine(t), (W, H), flags=cv2.INTER_CUBIC,
                                           borderMode=cv2.BORDER_REFLECT)) for t in range(12)])
    return frames, [_affine(t) for t in range(12)]


def _apply(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ M[:, :2].T + M[:, 2]


def test_subpixel_rotation_and_translation(moving_clip):
    frames, motion = moving_clip
    ys, xs = np.mgrid[28:70:6, 28:70:6]
    q0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    queries = np.concatenate([np.zeros((len(q0), 1)), q0], 1)
    tracks = track_points(frames, queries, config=TrackConfig(reseed_every=0))
    truth = np.stack([_apply(M, q0) for M in motion])
    epe = np.linalg.norm(tracks.xy - truth, axis=-1)
    assert tracks.visible.all()
    assert epe.mean() < 0.3 and epe.max() < 0.6
    assert (tracks.query_frame == 0).all()
    np.testing.assert_allclose(tracks.queries, queries, atol=1e-4)


def test_later_queries_are_tracked_backward(moving_clip):
    frames, motion = moving_clip
    t_q = 7
    pts = np.array([[40.3, 45.6], [55.0, 38.2], [47.7, 58.1]])  # sub-pixel query positions
    seen = _apply(motion[t_q], pts)
    tracks = track_points(frames, np.concatenate([np.full((3, 1), t_q), seen], 1))
    # Back to frame-0 coordinates, then forward with each frame's motion.
    Minv = cv2.invertAffineTransform(motion[t_q])
    truth = np.stack([_apply(M, _apply(Minv, seen)) for M in motion])
    epe = np.linalg.norm(tracks.xy - truth, axis=-1)
    assert tracks.visible.all() and epe.max() < 0.3
    assert (tracks.query_frame == t_q).all()


def _occluded_clip():
    """A texture drifting right by 0.4 px/frame; a flat grey rectangle covers x in [34, 66),
    y in [28, 68) on frames 5-9 only."""
    tex = _texture(1, size=H + 32)  # larger than the frame: new texture drifts into view
    frames, T = [], 16
    for t in range(T):
        img = cv2.warpAffine(tex, np.float32([[1, 0, 0.4 * t - 16], [0, 1, -16]]), (W, H),
                             flags=cv2.INTER_CUBIC)
        if 5 <= t <= 9:
            img[28:68, 34:66] = 90.0
        frames.append(_rgb(img))
    return np.stack(frames)


def test_occlusion_marked_and_recovered():
    frames = _occluded_clip()
    ys, xs = np.mgrid[10:88:4, 10:80:4]
    q0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    tracks = track_points(frames, np.concatenate([np.zeros((len(q0), 1)), q0], 1))
    truth = q0[None] + np.array([0.4, 0.0]) * np.arange(len(frames))[:, None, None]
    epe = np.linalg.norm(tracks.xy - truth, axis=-1)
    x, y = truth[..., 0], truth[..., 1]
    # Points at least 2 px inside the rectangle on frames 5-9.
    covered = (x > 36) & (x < 63.5) & (y > 30) & (y < 65.5)
    covered[:5] = covered[10:] = False
    # Points whose template never comes near it.
    far = ~((x > 25) & (x < 75) & (y > 19) & (y < 77)).any(0)
    assert covered.sum() >= 20 and far.sum() >= 20
    assert not tracks.visible[covered].any()
    assert (tracks.confidence[covered] == 0).all()
    # Re-acquired once the square is gone, at the right place.
    hidden = covered.any(0)
    assert tracks.visible[11:, hidden].mean() > 0.95
    assert np.median(epe[11:, hidden]) < 0.3
    # Points far from the square are never disturbed.
    assert tracks.visible[:, far].all() and epe[:, far].max() < 0.3


def _shadow_clip(T: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A texture drifting down-right by (0.3, 0.2) px/frame under a soft shadow (70 % darker,
    a 3 px wide edge) whose edge sweeps left to right across the frame, as a person's does
    over the object. Returns frames and the truth offset per frame [T, 2]."""
    tex = _texture(2, size=H + 32)
    x = np.arange(W, dtype=np.float32)
    frames, shift = [], np.array([0.3, 0.2]) * np.arange(T)[:, None]
    for t in range(T):
        img = cv2.warpAffine(tex, np.float32([[1, 0, shift[t, 0] - 16], [0, 1, shift[t, 1] - 16]]),
                             (W, H), flags=cv2.INTER_CUBIC)
        edge = 10 + 5 * t
        shade = 1.0 - 0.7 / (1.0 + np.exp(-(edge - x) / 3.0))  # dark left of the edge
        frames.append(_rgb(img * shade[None]))
    return np.stack(frames), shift


def test_a_soft_shadow_sweeping_over_the_surface_keeps_the_tracks():
    frames, shift = _shadow_clip()
    ys, xs = np.mgrid[12:84:6, 12:84:6]
    q0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    queries = np.concatenate([np.zeros((len(q0), 1)), q0], 1)
    truth = q0[None] + shift[:, None]
    kept = {}
    for invariant in (True, False):
        cfg = TrackConfig(reseed_every=0, shading_invariant=invariant)
        tracks = track_points(frames, queries, config=cfg)
        epe = np.linalg.norm(tracks.xy - truth, axis=-1)
        kept[invariant] = tracks.visible.mean()
        if invariant:
            assert tracks.visible.mean() > 0.97
            assert np.median(epe[tracks.visible]) < 0.15 and epe[tracks.visible].max() < 1.0
    # Grey levels with only a gain and bias lose points under the shadow's edge.
    assert kept[False] < kept[True] - 0.05


def test_robust_alignment_ignores_another_surface_in_the_window():
    """A surface shifted by a known sub-pixel step, with another texture (not in the
    template) over the right quarter of each window: the robust refinement finds the shift
    and matches what is left; plain least squares is pulled off it and its NCC sinks."""
    from arthoi.perception.tracks import _align, _Templates

    img0 = _texture(4).astype(np.float32)
    shift = np.array([0.6, -0.4])
    img1 = cv2.warpAffine(img0, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]),
                          (W, H), flags=cv2.INTER_CUBIC)
    img1[:, 48:] = _texture(5).astype(np.float32)[:, 48:]  # windows span x 39.6-49.6
    pts = np.stack([np.full(14, 44.0), np.arange(20, 76, 4.0)], 1)
    tpl = _Templates.empty(5, 1e-2, 0.1, planar=True)
    tpl.extend(tpl.build(img0, pts))
    ids, eye = np.arange(len(pts)), np.tile(np.eye(2), (len(pts), 1, 1))
    truth = pts + shift
    start = truth + np.array([0.8, 0.5])
    results = {}
    for sigmas in (0.0, 3.0):
        c, _, ncc, _, _ = _align(img1, tpl, ids, start, eye, 8, 2, sigmas, 0.5)
        results[sigmas] = (np.linalg.norm(c - truth, axis=1), ncc)
    err, ncc = results[3.0]
    assert np.median(err) < 0.15 and np.median(ncc) > 0.95
    err_plain, ncc_plain = results[0.0]
    assert np.median(err_plain) > 0.2 and np.median(ncc_plain) < 0.9


def test_known_occluder_is_left_out_of_the_alignment():
    """A shifted surface with a foreign texture (an arm) beside and above the point, over more
    than half of each window: the outliers are the majority, so the robust rule alone locks
    onto the arm; with the arm's mask given, the rest of the window finds the shift, and
    ``seen`` reports the share of the window that counted."""
    from arthoi.perception.masks import grow_masks
    from arthoi.perception.tracks import _align, _Templates

    img0 = _texture(4).astype(np.float32)
    shift = np.array([0.6, -0.4])
    img1 = cv2.warpAffine(img0, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]),
                          (W, H), flags=cv2.INTER_CUBIC)
    pts = np.stack([np.full(6, 44.0), np.arange(14, 86, 12.0)], 1)  # windows apart
    arm = np.zeros((H, W), bool)
    arm[:, 47:] = True
    for y in pts[:, 1].astype(int):
        arm[y - 6:y - 1] = True
    img1[arm] = _texture(5).astype(np.float32)[arm]
    occluder = grow_masks(arm, 1).astype(np.float32)
    tpl = _Templates.empty(5, 1e-2, 0.1, planar=True)
    tpl.extend(tpl.build(img0, pts))
    ids, eye = np.arange(len(pts)), np.tile(np.eye(2), (len(pts), 1, 1))
    truth = pts + shift
    start = truth + np.array([0.8, 0.5])
    c, _, ncc, _, seen = _align(img1, tpl, ids, start, eye, 8, 2, 3.0, 0.5, occluder)
    assert np.median(np.linalg.norm(c - truth, axis=1)) < 0.15 and np.median(ncc) > 0.9
    assert np.all((seen > 0.25) & (seen < 0.5))
    c, _, ncc, _, seen = _align(img1, tpl, ids, start, eye, 8, 2, 3.0, 0.5)
    assert np.median(np.linalg.norm(c - truth, axis=1)) > 1.0 and np.allclose(seen, 1.0)


def test_tracks_on_a_known_occluder_are_not_visible(moving_clip):
    """A band of the frame declared occluded on frames 3-5: the tracks under it are not
    visible there, and are followed again afterwards."""
    frames, flow = moving_clip
    T, H_, W_ = frames.shape[:3]
    occ = np.zeros((T, H_, W_), bool)
    occ[3:6, :, :W_ // 2] = True
    q0 = np.array([[20.0, 40.0], [70.0, 40.0]])
    tracks = track_points(frames, np.concatenate([np.zeros((2, 1)), q0], 1),
                          config=TrackConfig(reseed_every=0), occluders=occ)
    assert not tracks.visible[3:6, 0].any() and tracks.visible[:, 1].all()
    assert tracks.visible[6:, 0].all()
    with pytest.raises(ShapeError):
        track_points(frames, np.concatenate([np.zeros((2, 1)), q0], 1), occluders=occ[0])


def test_planar_ncc_map_against_its_definition():
    from arthoi.perception.tracks import _ncc_map

    rng = np.random.default_rng(3)
    region = cv2.GaussianBlur(rng.uniform(0, 255, (25, 25)).astype(np.float32), (0, 0), 1.2)
    templ = region[7:18, 9:20].copy()
    k = templ.shape[0]
    yy, xx = np.mgrid[:k, :k].astype(np.float64)
    B = np.stack([np.ones(k * k), xx.ravel(), yy.ravel()], 1)

    def plane_free(p):
        p = p.ravel().astype(np.float64)
        return p - B @ np.linalg.lstsq(B, p, rcond=None)[0]

    fast = _ncc_map(region, templ, planar=True)
    tp = plane_free(templ)
    slow = np.zeros_like(fast)
    for i in range(fast.shape[0]):
        for j in range(fast.shape[1]):
            rp = plane_free(region[i:i + k, j:j + k])
            slow[i, j] = tp @ rp / np.sqrt((tp @ tp) * (rp @ rp))
    np.testing.assert_allclose(fast, slow, atol=1e-4)
    # A shading ramp over the region leaves the match where it was, with NCC 1.
    ramp = region * (0.5 + 0.02 * np.arange(25, dtype=np.float32))[None]
    shaded = _ncc_map(np.log(ramp + 16), np.log(templ + 16), planar=True)
    i, j = np.unravel_index(np.nanargmax(shaded), shaded.shape)
    assert (i, j) == (7, 9) and shaded[i, j] > 0.99
    # Without the plane it is the mean-removed NCC of OpenCV.
    np.testing.assert_allclose(_ncc_map(region, templ, planar=False),
                               cv2.matchTemplate(region, templ, cv2.TM_CCOEFF_NORMED), atol=1e-6)


def test_grid_seeds_follow_the_mask(moving_clip):
    frames, motion = moving_clip
    mask = np.zeros((H, W), bool)
    mask[30:60, 25:70] = True
    tracks = track_points(frames, grid_step=5, mask=mask, config=TrackConfig(reseed_every=0))
    q = tracks.queries
    assert len(tracks) > 40 and (q[:, 0] == 0).all()
    assert mask[q[:, 2].astype(int), q[:, 1].astype(int)].all()
    truth = np.stack([_apply(M, q[:, 1:]) for M in motion])
    assert np.median(np.linalg.norm(tracks.xy - truth, axis=-1)[tracks.visible]) < 0.1


def test_reseeding_fills_regions_that_lose_their_tracks():
    frames = _occluded_clip()
    # Every 4 frames, grid cells without a visible track get new tracks: around the grey
    # rectangle while it is there (not on its flat middle, where nothing can be tracked), and
    # along the left border, where new texture drifts into view.
    tracks = track_points(frames, grid_step=4, config=TrackConfig(reseed_every=4))
    late = tracks.query_frame > 0
    q = tracks.queries
    assert late.sum() > 10 and (tracks.query_frame[late] % 4 == 0).all()
    assert tracks.visible[tracks.query_frame, np.arange(len(tracks))].all()
    on_square = late & (q[:, 1] >= 44) & (q[:, 1] <= 56) & (q[:, 2] >= 38) & (q[:, 2] <= 58)
    assert not on_square.any()
    # Re-seeds on the border are followed backward to frame 0 at the true drift.
    border = late & (q[:, 1] < 12)
    assert border.sum() >= 5
    t = np.arange(len(frames))[:, None]
    truth_x = q[border, 1] + 0.4 * (t - q[border, 0])
    err = np.hypot(tracks.xy[:, border, 0] - truth_x, tracks.xy[:, border, 1] - q[border, 2])
    vis = tracks.visible[:, border]
    assert np.median(err[vis]) < 0.1
    assert vis[8:].mean() > 0.9  # earlier, their templates reach past the image border


def _square_clip(T: int = 12, step=(0.9, 0.35)):
    """A textured square sliding by ``step`` px a frame over a static textured background."""
    bg, fg = _texture(6), _texture(7)
    frames = []
    for t in range(T):
        M = np.float32([[1, 0, step[0] * t], [0, 1, step[1] * t]])
        moved = cv2.warpAffine(fg, M, (W, H), flags=cv2.INTER_CUBIC,
                               borderMode=cv2.BORDER_REFLECT)
        inside = cv2.warpAffine(np.pad(np.ones((44, 44), np.float32), ((20, 32), (14, 38))),
                                M, (W, H), flags=cv2.INTER_NEAREST) > 0.5
        frames.append(_rgb(np.where(inside, moved, bg)))
    return np.stack(frames), np.asarray(step)


def test_lost_tracks_are_bridged_from_a_fresh_template_backward():
    """Tracks on the sliding square, marked lost from frame 6 on with predictions that are
    right, 2.5 px off, or left behind on the background: the first two are verified again
    from a template taken after the loss and followed to the end (the second by the steady
    offset's second seed), the third is not; a track lost before it had moved
    ``bridge_motion_px`` is not bridged either."""
    from arthoi.perception.tracks import _Images, _Tracker

    frames, step = _square_clip()
    T = len(frames)
    ys, xs = np.mgrid[26:58:5, 20:52:5]
    q0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    truth = q0[None] + step * np.arange(T)[:, None, None]
    cfg = TrackConfig(reseed_every=0)
    tracker = _Tracker(_Images.from_frames(frames, cfg, None), cfg)
    tracker.add(np.concatenate([np.zeros((len(q0), 1)), q0], 1), min_texture=False)
    tracker.run(tracker.new_ids)
    assert tracker.visible.all()
    n = len(q0)
    right, off, behind, early = (np.arange(n) % 5 == k for k in range(4))
    lost = right | off | behind
    tracker.visible[6:, lost] = False
    tracker.visible[2:, early] = False  # had moved 1.9 px
    # The right tracks' predictions drift after the fresh template's frame (5 + bridge_gap):
    # from there on the bridged tracks follow the fresh template, not the prediction.
    drift = np.maximum(np.arange(T) - 5 - cfg.bridge_gap, 0)[:, None, None] * [0.6, 0.0]
    tracker.xy[:, right] = truth[:, right] + drift
    tracker.xy[6:, off] = truth[6:, off] + np.array([2.0, -1.5])
    tracker.xy[6:, behind] = q0[behind]
    tracker.xy[2:, early] = truth[2:, early]
    tracker.bridge()
    out = tracker.result()
    assert out.xy.shape == (T, n, 2)
    err = np.linalg.norm(out.xy[-1] - truth[-1], axis=-1)
    assert out.visible[-1, right].all() and err[right].max() < 0.3
    assert out.visible[-1, off].mean() > 0.8 and np.median(err[off & out.visible[-1]]) < 0.3
    assert not out.visible[-1, behind].any() and not out.visible[-1, early].any()
    assert out.visible[-1, ~(lost | early)].all()


def test_the_warp_is_predicted_with_its_last_steps_change():
    """A track whose warp grew by 10 % on the last step is predicted to grow as much again
    (in either direction of a sweep); not with ``affine_velocity`` off, not where it was
    unseen the step before, not after a step larger than ``max_shape_change``."""
    from arthoi.perception.tracks import _Images, _Tracker

    frames, _ = _square_clip()
    S = np.diag([1.1, 1.0])
    for cfg in (TrackConfig(reseed_every=0), TrackConfig(reseed_every=0, affine_velocity=False)):
        tracker = _Tracker(_Images.from_frames(frames, cfg, None), cfg)
        tracker.add(np.array([[0, 30.0, 30.0], [0, 40.0, 40.0], [0, 35.0, 45.0]]),
                    min_texture=False)
        tracker.visible[:] = True
        tracker.visible[3, 1] = False
        tracker.affine[3], tracker.affine[4], tracker.affine[5] = np.eye(2), S, S @ S
        tracker.affine[4, 2] = np.diag([1.5, 1.0])  # a jump, not a trend
        on = cfg.affine_velocity
        fwd = tracker._predict_affine(np.arange(3), 4, 5)
        np.testing.assert_allclose(fwd[0], S @ S if on else S)
        np.testing.assert_allclose(fwd[1], S)
        np.testing.assert_allclose(fwd[2], np.diag([1.5, 1.0]))
        back = tracker._predict_affine(np.arange(1), 4, 3)  # from frame 5 through 4 to 3
        np.testing.assert_allclose(back[0], S @ np.linalg.inv(S @ S) @ S if on else S)


def test_bridge_settings_are_checked():
    for bad in (dict(bridge_px=0.0), dict(bridge_frames=0), dict(bridge_motion_px=-1.0),
                dict(bridge_gap=0), dict(bridge_rounds=0)):
        with pytest.raises(ArthoiError, match="bridge"):
            TrackConfig(**bad).validate()


def test_import_is_light():
    code = ("import sys, arthoi.perception.tracks, arthoi.bench.perception_gt; "
            "print(sorted(m for m in ('cv2', 'torch', 'scipy', 'imageio') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_track_points_rejects_bad_input(moving_clip):
    frames, _ = moving_clip
    with pytest.raises(ShapeError):
        track_points(frames[..., 0])
    with pytest.raises(ShapeError):
        track_points(frames, np.array([[0.5, 10.0, 10.0]]))  # fractional frame index
    with pytest.raises(ShapeError):
        track_points(frames, np.array([[12, 10.0, 10.0]]))  # past the last frame
    with pytest.raises(ShapeError):
        track_points(frames, mask=np.ones((5, 5), bool))
    with pytest.raises(ArthoiError):
        track_points(frames, config=TrackConfig(lk_window=8))


# --------------------------------------------------------------------------------------------
# Tracks files and the CoTracker importer


def _random_tracks(T=5, N=7, seed=0) -> Tracks:
    rng = np.random.default_rng(seed)
    vis = rng.random((T, N)) > 0.3
    return Tracks(rng.uniform(0, 100, (T, N, 2)), vis, rng.integers(0, T, N),
                  np.where(vis, rng.random((T, N)), 0.0))


def test_tracks_save_load_round_trip(tmp_path):
    tracks = _random_tracks()
    tracks.save(tmp_path / "tracks.npz")
    back = Tracks.load(tmp_path / "tracks.npz")
    for name in ("xy", "visible", "query_frame", "confidence"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tracks, name))
    assert back.source == "opencv" and back.xy.dtype == np.float32
    sub = tracks.subset(np.array([4, 1]))
    np.testing.assert_array_equal(sub.xy, tracks.xy[:, [4, 1]])
    assert len(sub) == 2 and sub.num_frames == 5
    with pytest.raises(ShapeError):
        Tracks(np.zeros((3, 4, 2)), np.zeros((3, 5), bool), np.zeros(4))
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(SceneError, match="other.npz"):
        Tracks.load(tmp_path / "other.npz")


def test_cotracker_npz_npy_pt(tmp_path):
    rng = np.random.default_rng(3)
    T, N = 6, 9
    xy = rng.uniform(0, 200, (T, N, 2)).astype(np.float32)
    vis = rng.random((T, N)) > 0.4
    vis[0] = True
    queries = np.concatenate([np.zeros((N, 1)), xy[0]], 1)

    np.savez(tmp_path / "a.npz", pred_tracks=xy[None], pred_visibility=vis[None],
             queries=queries[None])
    a = load_cotracker(tmp_path / "a.npz", num_frames=T)
    np.testing.assert_allclose(a.xy, xy)
    np.testing.assert_array_equal(a.visible, vis)
    assert a.source == "cotracker" and (a.query_frame == 0).all()

    logits = np.where(vis, 3.0, -3.0) + rng.normal(0, 0.5, (T, N))
    torch.save({"pred_tracks": torch.from_numpy(xy)[None],
                "pred_visibility": torch.from_numpy(logits)[None, ..., None]}, tmp_path / "b.pt")
    b = load_cotracker(tmp_path / "b.pt")
    np.testing.assert_array_equal(b.visible, vis)
    assert np.all((b.confidence > 0.5) == vis)

    torch.save((torch.from_numpy(xy), torch.from_numpy(vis.astype(np.float32) * 0.9)),
               tmp_path / "c.pt")
    np.testing.assert_array_equal(load_cotracker(tmp_path / "c.pt").visible, vis)

    np.save(tmp_path / "d.npy", np.concatenate([xy, vis[..., None]], -1))
    d = load_cotracker(tmp_path / "d.npy")
    np.testing.assert_allclose(d.xy, xy)
    np.testing.assert_array_equal(d.visible, vis)
    # Without queries, a track's query frame is its first visible frame.
    late = np.ones((T, 1), bool)
    late[:2] = False
    np.savez(tmp_path / "e.npz", tracks=xy[:, :1], visibility=late)
    assert load_cotracker(tmp_path / "e.npz").query_frame[0] == 2


def test_cotracker_bad_files_name_the_file(tmp_path):
    xy = np.zeros((4, 3, 2), np.float32)
    vis = np.ones((4, 3), bool)
    bad = {
        "keys.npz": lambda p: np.savez(p, points=xy, visibility=vis),
        "shape.npz": lambda p: np.savez(p, tracks=xy, visibility=vis[:, :2]),
        "nan.npz": lambda p: np.savez(p, tracks=np.full_like(xy, np.nan), visibility=vis),
        "batch.npz": lambda p: np.savez(p, tracks=np.stack([xy, xy]), visibility=vis),
        "dict.npy": lambda p: np.save(p, {"tracks": xy}, allow_pickle=True),
        "obj.pt": lambda p: torch.save({"tracks": torch.zeros(4, 3, 2),
                                        "visibility": torch.ones(4, 3), "fn": _texture}, p),
        "wrong.pt": lambda p: torch.save([torch.zeros(3)], p),
        "plain.txt": lambda p: p.write_text("x"),
    }
    for name, write in bad.items():
        write(tmp_path / name)
        with pytest.raises(SceneError, match=name.replace(".", r"\.")):
            load_cotracker(tmp_path / name)
    np.savez(tmp_path / "ok.npz", tracks=xy, visibility=vis)
    with pytest.raises(SceneError, match="4 frames"):
        load_cotracker(tmp_path / "ok.npz", num_frames=5)
    with pytest.raises(SceneError, match="not found"):
        load_cotracker(tmp_path / "missing.npz")


def test_run_tracker_dispatches_on_backend(tmp_path, moving_clip):
    frames, _ = moving_clip
    xy = np.zeros((len(frames), 2, 2), np.float32)
    np.savez(tmp_path / "ct.npz", tracks=xy, visibility=np.ones((len(frames), 2)))
    cfg = TrackConfig(backend="cotracker", cotracker_path=str(tmp_path / "ct.npz"))
    assert run_tracker(frames, cfg).source == "cotracker"
    with pytest.raises(ArthoiError, match="cotracker_path"):
        run_tracker(frames, TrackConfig(backend="cotracker"))


# --------------------------------------------------------------------------------------------
# Ground-truth tracks (arthoi.bench.perception_gt)


def _plane_scene(root, T=3, size=32, f=40.0, depth=2.0, step_m=0.05):
    """A fronto-parallel wall at z = depth (camera = world frame); its left half is the
    moving part, sliding +x by step_m per frame; a 'person' covers the top-right corner at
    the last frame."""
    K = [[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]]
    (root / "object").mkdir(parents=True)
    (root / "object" / "gaussians.ply").write_bytes(b"")
    (root / "video.mp4").write_bytes(b"")
    (root / "scene.json").write_text(json.dumps({
        "format": "arthoi.scene/1", "prompt": "open it", "fps": 24, "image_size": [size, size],
        "camera": {"K": K, "T_cw": np.eye(4).tolist()},
        "object": {"gaussians": "object/gaussians.ply"}, "video": "video.mp4"}))
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, 0, 3] = step_m * np.arange(T)
    gt = root / "gt"
    gt.mkdir()
    np.save(gt / "part_poses.npy", poses)
    shift = f * step_m / depth  # pixels per frame
    for t in range(T):
        part = np.zeros((size, size), bool)
        part[:, : int(np.floor(size / 2 + shift * t))] = True
        human = np.zeros((size, size), bool)
        if t == T - 1:
            human[:8, 24:] = True
        write_mask_png(gt / "masks" / "part" / f"{t:05d}.png", part)
        write_mask_png(gt / "masks" / "human" / f"{t:05d}.png", human)
        write_mask_png(gt / "masks" / "object" / f"{t:05d}.png", np.ones((size, size), bool))
        write_depth_png(gt / "depth" / f"{t:05d}.png", np.full((size, size), depth))
    return shift


def test_gt_tracks_on_a_sliding_plane(tmp_path):
    shift = _plane_scene(tmp_path)  # 1 px per frame
    queries = np.array([[0, 5.0, 10.0],    # moving part
                        [0, 25.0, 4.0],    # static, covered by the person at t = 2
                        [0, 24.0, 20.0],   # static
                        [2, 9.0, 12.0],    # moving part, seeded on the last frame
                        [2, 28.0, 3.0]])   # on the person: no ground truth
    xy, vis = gt_tracks(tmp_path, queries)
    assert xy.shape == (3, 5, 2) and vis.shape == (3, 5)
    t = np.arange(3)
    np.testing.assert_allclose(xy[:, 0, 0], 5.0 + shift * t, atol=1e-4)
    np.testing.assert_allclose(xy[:, 0, 1], 10.0, atol=1e-4)
    np.testing.assert_allclose(xy[:, 1], [[25.0, 4.0]] * 3, atol=1e-4)
    np.testing.assert_allclose(xy[:, 3, 0], 9.0 - shift * (2 - t), atol=1e-4)
    np.testing.assert_array_equal(vis[:, 1], [True, True, False])
    assert vis[:, [0, 2, 3]].all()
    assert np.isnan(xy[:, 4]).all() and not vis[:, 4].any()


def test_track_metrics_against_known_errors(tmp_path):
    _plane_scene(tmp_path)
    queries = np.array([[0, 5.0, 10.0], [0, 10.0, 20.0],   # moving part
                        [0, 25.0, 4.0], [0, 24.0, 20.0]])  # static; the first hidden at t = 2
    gxy, gvis = gt_tracks(tmp_path, queries)
    xy = gxy.copy()
    xy[1:, 0, 0] += 1.0  # 1 px off after its query frame: survives
    xy[2, 1, 0] += 10.0  # 10 px off on the last frame: does not
    visible = np.ones((3, 4), bool)  # track 2 wrongly visible on the last frame
    m = evaluate_tracks(tmp_path, Tracks(xy, visible, np.zeros(4, int)))
    assert (m.tracks, m.moving_tracks) == (4, 2)
    assert m.moving_survival == pytest.approx(0.5)
    assert m.precision == pytest.approx(10 / 12)
    assert m.visibility_accuracy == pytest.approx(11 / 12)
    assert m.moving_epe_median_px == pytest.approx(0.5)  # errors 0, 1, 1, 0, 0, 10
