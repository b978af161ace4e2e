"""Dense masks from point prompts, mask-folder import and human masks (issue 4, part 2)."""

import subprocess
import sys

import numpy as np
import pytest

from arthoi.config import MaskConfig
from arthoi.errors import ArthoiError, SceneError, ShapeError
from arthoi.perception.masks import (
    SamSegmenter, farthest_points, load_mask_folder, prompt_density_prior, segment_from_points,
    segment_tracks, segment_video, unchanged_points)
from arthoi.scene.video import write_mask_png


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def textured(rng, shape, mean, spread=25.0):
    """Colour noise blurred a little: a texture with a colour distribution of its own."""
    import cv2

    img = rng.normal(mean, spread, shape + (3,)).astype(np.float32)
    return cv2.GaussianBlur(img, (5, 5), 1.0)


def compose(rng, fg_mask, fg_mean=(200, 140, 60), bg_mean=(90, 120, 160)):
    H, W = fg_mask.shape
    img = np.where(fg_mask[..., None], textured(rng, (H, W), fg_mean),
                   textured(rng, (H, W), bg_mean))
    return np.clip(img, 0, 255).astype(np.uint8)


def ellipse(H, W, ci, cj, ri, rj):
    ii, jj = np.mgrid[:H, :W]
    return ((ii - ci) / ri) ** 2 + ((jj - cj) / rj) ** 2 < 1


def grid_prompts(mask, step, offset=(0.0, 0.0)):
    """Grid points (x, y), split by whether ``mask`` holds them."""
    H, W = mask.shape
    ii, jj = np.mgrid[step // 2:H:step, step // 2:W:step]
    pts = np.stack([jj.ravel() + offset[0], ii.ravel() + offset[1]], 1).astype(float)
    ok = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
    pts = pts[ok]
    inside = mask[np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)]
    return pts[inside], pts[~inside]


# --------------------------------------------------------------------------- single image


def test_grabcut_recovers_textured_shape():
    rng = np.random.default_rng(0)
    shape = ellipse(96, 128, 50, 60, 30, 40)
    img = compose(rng, shape)
    pos, neg = grid_prompts(shape, 10)
    mask = segment_from_points(img, pos, neg)
    assert mask.dtype == bool and mask.shape == shape.shape
    assert iou(mask, shape) > 0.95


def test_grabcut_boundary_comes_from_the_image_not_the_prompts():
    """Sparse prompts (one every 16 px): the density prior alone is off by up to ~8 px; the
    colour models and edges put the boundary back on the shape."""
    rng = np.random.default_rng(1)
    shape = ellipse(128, 128, 64, 64, 40, 28)
    img = compose(rng, shape)
    pos, neg = grid_prompts(shape, 16)
    prior_only = prompt_density_prior(shape.shape, pos, neg) >= 0.5
    mask = segment_from_points(img, pos, neg)
    assert iou(mask, shape) > 0.93
    assert iou(mask, shape) > iou(prior_only, shape) + 0.03


def test_grabcut_outvotes_stray_prompts_and_respects_region():
    rng = np.random.default_rng(2)
    shape = ellipse(96, 128, 48, 64, 30, 40)
    img = compose(rng, shape)
    pos, neg = grid_prompts(shape, 8)
    # Three wrong labels (a tracker's mistakes): a positive in the background, negatives
    # inside the shape.
    pos = np.concatenate([pos, [[5.0, 5.0]]])
    neg = np.concatenate([neg, [[64.0, 48.0], [50.0, 40.0], [80.0, 55.0]]])
    assert iou(segment_from_points(img, pos, neg), shape) > 0.93

    # The region removes a band (an occluder): nothing may be labelled there.
    region = np.ones_like(shape)
    region[:, 60:70] = False
    mask = segment_from_points(img, pos, neg, region=region)
    assert not mask[:, 60:70].any()
    assert iou(mask, shape & region) > 0.9


def test_occluder_mask_that_swallows_part_of_the_shape():
    """A person mask that also covers the held part (MediaPipe does this): passed as an
    occluder, the covered part pixels come back by colour, the true occluder stays out."""
    import cv2

    rng = np.random.default_rng(11)
    H, W = 96, 128
    shape = ellipse(H, W, 48, 64, 30, 40)
    hand = ellipse(H, W, 40, 30, 10, 12)                      # a green blob over the edge
    img = compose(rng, shape)
    img[hand] = np.clip(textured(rng, (H, W), (60, 200, 80)), 0, 255).astype(np.uint8)[hand]
    bloated = cv2.dilate(hand.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
    truth = shape & ~hand
    pos, neg = grid_prompts(shape, 6)
    visible = lambda p: p[~hand[p[:, 1].astype(int), p[:, 0].astype(int)]]  # noqa: E731
    pos, neg = visible(pos), visible(neg)

    subtracted = segment_from_points(img, pos, neg, region=~bloated)
    occluded = segment_from_points(img, pos, neg, occluder=bloated)
    assert (occluded & hand).sum() < 0.02 * hand.sum()
    assert iou(occluded, truth) > 0.93
    assert iou(occluded, truth) > iou(subtracted, truth) + 0.05


def test_no_positive_in_region_gives_empty_mask():
    img = compose(np.random.default_rng(3), ellipse(64, 64, 32, 32, 20, 20))
    region = np.zeros((64, 64), bool)
    region[:10] = True
    out = segment_from_points(img, [[32.0, 32.0]], [[2.0, 2.0]], region=region)
    assert out.shape == (64, 64) and not out.any()
    assert not segment_from_points(img, np.zeros((0, 2)), [[2.0, 2.0]]).any()


def test_prior_fills_in_where_prompts_are_missing():
    """Prompts only on the left half of the shape; a soft prior (e.g. the previous frame's
    mask) covers the whole shape, so the right half is recovered too."""
    rng = np.random.default_rng(4)
    shape = ellipse(96, 128, 48, 64, 30, 44)
    img = compose(rng, shape)
    pos, neg = grid_prompts(shape, 8)
    pos = pos[pos[:, 0] < 64]
    prior = shape.astype(np.float32) * 0.9
    with_prior = segment_from_points(img, pos, neg, prior=prior)
    assert iou(with_prior, shape) > 0.93


def test_density_prior_known_values():
    """p = Σ_pos g / (Σ_pos g + Σ_neg g + g(kde_reach·σ)), g a Gaussian of width σ."""
    pos, neg = np.array([[24.0, 30.0]]), np.array([[36.0, 30.0]])
    sigma = 4.0
    cfg = MaskConfig(kde_sigma_min_px=sigma, kde_sigma_max=sigma / np.hypot(60, 60))
    p = prompt_density_prior((60, 60), pos, neg, config=cfg)

    def g(x, y, pts):
        return np.exp(-((pts - [x, y]) ** 2).sum(1) / (2 * sigma**2)).sum()

    background = np.exp(-0.5 * cfg.kde_reach**2)
    for x, y in [(24, 30), (36, 30), (30, 30), (27, 33), (24, 21), (24, 19), (45, 50)]:
        expected = g(x, y, pos) / (g(x, y, pos) + g(x, y, neg) + background)
        assert abs(p[y, x] - expected) < 0.01, (x, y)
    assert p[30, 24] > 0.9 and p[30, 36] < 0.1
    # Straight up from the positive, background wins beyond kde_reach · σ = 10 px.
    assert p[30 - 8, 24] > 0.5 > p[30 - 12, 24]
    assert prompt_density_prior((60, 60), np.zeros((0, 2)), neg).max() == 0


def test_input_validation():
    img = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ShapeError, match="positive"):
        segment_from_points(img, np.zeros((3, 3)), np.zeros((0, 2)))
    with pytest.raises(ShapeError, match="region"):
        segment_from_points(img, [[5.0, 5.0]], [], region=np.ones((16, 16), bool))
    with pytest.raises(ArthoiError, match="uint8"):
        segment_from_points(img.astype(np.float32), [[5.0, 5.0]], [])
    with pytest.raises(ArthoiError, match="folder"):
        segment_from_points(img, [[5.0, 5.0]], [], config=MaskConfig(backend="folder"))


def test_config_validation():
    MaskConfig().validate()
    for bad in (dict(backend="magic"), dict(backend="sam"), dict(backend="folder"),
                dict(human_backend="folder"), dict(human_threshold=1.5),
                dict(prior_weight=2.0), dict(grabcut_iterations=0)):
        with pytest.raises(ArthoiError):
            MaskConfig(**bad).validate()


# --------------------------------------------------------------------------- video


def test_segment_video_tracks_a_moving_shape():
    rng = np.random.default_rng(5)
    T, H, W = 6, 80, 112
    bg = np.clip(textured(rng, (H, W), (90, 120, 160)), 0, 255)
    fg = np.clip(textured(rng, (H, W + 40), (200, 140, 60)), 0, 255)
    frames, shapes, pos, neg = [], [], [], []
    for t in range(T):
        shape = ellipse(H, W, 40, 35 + 6 * t, 22, 18)
        # The texture moves with the shape (columns shifted by 6 px per frame).
        img = np.where(shape[..., None], fg[:, 40 - 6 * t:40 - 6 * t + W], bg)
        frames.append(img.astype(np.uint8))
        shapes.append(shape)
        p, n = grid_prompts(shape, 7, offset=(t % 3, 0))
        pos.append(p)
        neg.append(n)
    masks = segment_video(np.stack(frames), pos, neg)
    assert masks.shape == (T, H, W) and masks.dtype == bool
    assert min(iou(m, s) for m, s in zip(masks, shapes)) > 0.9

    with pytest.raises(ArthoiError, match="one prompt array per frame"):
        segment_video(np.stack(frames), pos[:-1], neg)


def hinged_flap(t, H=96, W=128, pivot=(30.0, 30.0), length=60.0, half_width=12.0,
                step=np.deg2rad(5.0)):
    """A textured bar turning in the image plane about its left end (a 2D 'door'). Returns
    the bar's mask at frame t and, per frame-t pixel, the frame-0 pixel (x, y) it shows."""
    a = step * t
    c, s = np.cos(a), np.sin(a)
    jj, ii = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    dx, dy = jj - pivot[0], ii - pivot[1]
    x0, y0 = c * dx + s * dy, -s * dx + c * dy          # rotate back to frame 0
    mask = (x0 >= 0) & (x0 <= length) & (np.abs(y0) <= half_width)
    return mask, x0 + pivot[0], y0 + pivot[1]


def _flap_clip(seed: int, T: int = 6, step: float = np.deg2rad(5.0)):
    """A textured bar turning about (30, 30) by ``step`` per frame over a textured background.

    Returns frames [T, H, W, 3] uint8, true masks [T] of [H, W], the bar's grid points at each
    frame [T] of [P, 2], the background grid points [Q, 2] and the bar's frame-0 points [P, 2].
    """
    import cv2

    rng = np.random.default_rng(seed)
    pivot = np.array([30.0, 30.0])
    bg = np.clip(textured(rng, (96, 128), (90, 120, 160)), 0, 255).astype(np.float32)
    bar_tex = np.clip(textured(rng, (96, 128), (200, 140, 60)), 0, 255).astype(np.float32)
    bar_pts, bg_pts = grid_prompts(hinged_flap(0)[0], 4)
    frames, truths, bars = [], [], []
    for t in range(T):
        mask, mx, my = hinged_flap(t)
        bar = cv2.remap(bar_tex, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR)
        frames.append(np.where(mask[..., None], bar, bg).astype(np.uint8))
        truths.append(mask)
        c, s = np.cos(step * t), np.sin(step * t)
        bars.append((bar_pts - pivot) @ np.array([[c, -s], [s, c]]).T + pivot)
    return np.stack(frames), truths, bars, bg_pts, bar_pts


def test_segment_video_recovers_the_hinge_side_from_static_looking_prompts():
    """Stage I's negatives include the part's points near the hinge (they move less than the
    dynamic threshold). Where the image changed since frame 0 they are dropped, so the mask
    covers the whole part, hinge side included."""
    T, pivot, step = 6, np.array([30.0, 30.0]), np.deg2rad(5.0)
    frames, truths, bars, bg_pts, bar_pts = _flap_clip(6, T, step)
    # Over the clip (25°), points within 16 px of the pivot move < 7 px: they are "static".
    dynamic = np.linalg.norm(bar_pts - pivot, axis=1) * step * (T - 1) > 7.0
    assert (~dynamic).sum() >= 10

    pos, neg = [], []
    for mask, bar_t in zip(truths, bars):
        visible_bg = bg_pts[~mask[bg_pts[:, 1].astype(int), bg_pts[:, 0].astype(int)]]
        pos.append(bar_t[dynamic])
        neg.append(np.concatenate([bar_t[~dynamic], visible_bg]))

    masks = segment_video(frames, pos, neg)
    naive = segment_video(frames, pos, neg, config=MaskConfig(negative_change_threshold=0))
    assert iou(masks[-1], truths[-1]) > 0.9
    assert iou(masks[-1], truths[-1]) > iou(naive[-1], truths[-1]) + 0.05


def test_segment_tracks_leaves_slow_tracks_unprompted():
    """With whole tracks, the hinge-side tracks (slower than τ_f but moving) are no negatives
    on any frame, so the hinge side is part of the mask on every frame, frame 0 included
    (per-frame prompts recover it only once the bar has turned: IoU 0.75 at frame 0)."""
    frames, truths, bars, bg_pts, bar_pts = _flap_clip(12)
    xy, vis = [], []
    for mask, bar_t in zip(truths, bars):
        xy.append(np.concatenate([bar_t, bg_pts]))
        vis.append(np.concatenate([np.ones(len(bar_pts), bool),
                                   ~mask[bg_pts[:, 1].astype(int), bg_pts[:, 0].astype(int)]]))
    xy, vis = np.stack(xy), np.stack(vis)
    dynamic = np.linalg.norm(xy[-1] - xy[0], axis=1) > 7.0
    assert (~dynamic[:len(bar_pts)]).sum() >= 10

    masks = segment_tracks(frames, xy, vis, dynamic)
    assert min(iou(m, g) for m, g in zip(masks, truths)) > 0.9
    with pytest.raises(ShapeError, match="dynamic"):
        segment_tracks(frames, xy, vis, dynamic[:-1])


def test_unchanged_points():
    rng = np.random.default_rng(7)
    ref = np.clip(textured(rng, (40, 40), (120, 120, 120)), 0, 255).astype(np.uint8)
    img = ref.copy()
    img[:, 20:] = np.roll(ref[:, 20:], 3, axis=1)         # the right half moved by 3 px
    static = np.stack(np.meshgrid([4.0, 10.0, 15.0], [5.0, 15.0, 25.0, 35.0]), -1).reshape(-1, 2)
    pts = np.concatenate([static, [[30.0, 20.0], [35.0, 5.0], [80.0, 5.0]]])
    expected = [True] * len(static) + [False, False, False]   # the last one is off the image
    assert unchanged_points(img, ref, pts).tolist() == expected
    # Noisy video: the threshold follows the static points' median difference.
    noisy = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    assert unchanged_points(noisy, ref, pts).tolist() == expected


# --------------------------------------------------------------------------- SAM backend


def test_farthest_points_spread_and_determinism():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [11.0, 0.0], [0.0, 12.0], [5.0, 5.0]])
    out = farthest_points(pts, 3)
    assert out.shape == (3, 2)
    assert [tuple(p) for p in out] == [(5.0, 5.0), (0.0, 12.0), (11.0, 0.0)]
    np.testing.assert_array_equal(farthest_points(pts, 3), out)
    assert len(farthest_points(pts, 10)) == 5


def test_sam_missing_checkpoint_is_one_line_error(tmp_path):
    with pytest.raises(ArthoiError, match="checkpoint not found.*nope.pth"):
        SamSegmenter(tmp_path / "nope.pth")


def test_sam_missing_package_is_one_line_error(tmp_path):
    pytest.importorskip("torch")
    try:
        import segment_anything  # noqa: F401
        pytest.skip("segment_anything is installed")
    except ImportError:
        pass
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"not really")
    with pytest.raises(ArthoiError, match="segment_anything"):
        SamSegmenter(ckpt, model_type="vit_b")


def test_sam_backend_runs_on_a_checkpoint_saved_from_config(tmp_path):
    """With segment_anything installed: a randomly initialised ViT-B saved as a state dict
    loads through weights_only and answers the point-prompt call (plumbing, not quality)."""
    sa = pytest.importorskip("segment_anything")
    import torch

    model = sa.sam_model_registry["vit_b"](checkpoint=None)
    ckpt = tmp_path / "vit_b.pth"
    torch.save(model.state_dict(), ckpt)
    seg = SamSegmenter(ckpt, model_type="vit_b", device="cpu")
    img = compose(np.random.default_rng(8), ellipse(64, 64, 32, 32, 16, 16))
    region = np.ones((64, 64), bool)
    region[:, :8] = False
    out = seg.segment_from_points(img, [[32.0, 32.0]], [[2.0, 2.0]], region=region)
    assert out.shape == (64, 64) and out.dtype == bool and not out[:, :8].any()


# --------------------------------------------------------------------------- mask folders


def _write_masks(folder, masks, names=None):
    folder.mkdir(parents=True, exist_ok=True)
    for t, m in enumerate(masks):
        write_mask_png(folder / (names[t] if names else f"{t:05d}.png"), m)


def test_load_mask_folder_numbered_and_sorted(tmp_path):
    rng = np.random.default_rng(9)
    masks = rng.random((12, 20, 24)) > 0.5
    _write_masks(tmp_path / "a", masks)
    (tmp_path / "a" / "preview.png").write_bytes(b"ignored: not a numbered frame")
    out = load_mask_folder(tmp_path / "a", num_frames=12, size=(20, 24))
    np.testing.assert_array_equal(out, masks)

    # Numbers without padding are read in numeric order (2 before 10), not by name.
    names = [f"{t}.png" for t in range(12)]
    _write_masks(tmp_path / "b", masks, names)
    np.testing.assert_array_equal(load_mask_folder(tmp_path / "b"), masks)

    # No numbered files: every PNG in name order; any nonzero (label 1, RGB colour) is True.
    import imageio.v2 as imageio

    (tmp_path / "c").mkdir()
    imageio.imwrite(tmp_path / "c" / "frame_a.png", masks[0].astype(np.uint8))      # 0/1
    rgb = np.zeros((20, 24, 3), np.uint8)
    rgb[..., 2] = masks[1] * 7                                                     # blue only
    imageio.imwrite(tmp_path / "c" / "frame_b.png", rgb)
    np.testing.assert_array_equal(load_mask_folder(tmp_path / "c"), masks[:2])


def test_load_mask_folder_errors_name_the_problem(tmp_path):
    with pytest.raises(SceneError, match="missing.*not found"):
        load_mask_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError, match="empty.*no PNG"):
        load_mask_folder(tmp_path / "empty")

    masks = np.zeros((3, 10, 12), bool)
    _write_masks(tmp_path / "m", masks)
    with pytest.raises(SceneError, match=r"m: mask folder holds 3 PNG files, expected 4"):
        load_mask_folder(tmp_path / "m", num_frames=4)
    with pytest.raises(SceneError, match=r"00000.png: mask is 10x12 \(HxW\), expected 12x10"):
        load_mask_folder(tmp_path / "m", size=(12, 10))

    write_mask_png(tmp_path / "m" / "00003.png", np.zeros((11, 12), bool))
    with pytest.raises(SceneError, match="00003.png: mask is 11x12"):
        load_mask_folder(tmp_path / "m")
    (tmp_path / "m" / "00003.png").write_bytes(b"garbage")
    with pytest.raises(SceneError, match="00003.png: cannot read mask PNG"):
        load_mask_folder(tmp_path / "m")


def test_folder_backends(tmp_path):
    from arthoi.perception.human_mask import human_masks

    masks = np.random.default_rng(10).random((4, 16, 16)) > 0.5
    _write_masks(tmp_path / "h", masks)
    frames = np.zeros((4, 16, 16, 3), np.uint8)
    cfg = MaskConfig(human_backend="folder", human_mask_folder=str(tmp_path / "h"),
                     backend="folder", part_mask_folder=str(tmp_path / "h"))
    np.testing.assert_array_equal(human_masks(frames, cfg), masks)
    region = np.zeros((4, 16, 16), bool)
    region[:, :8] = True
    empty = [np.zeros((0, 2))] * 4
    np.testing.assert_array_equal(segment_video(frames, empty, empty, region, cfg),
                                  masks & region)
    with pytest.raises(SceneError, match="expected 5"):
        human_masks(np.zeros((5, 16, 16, 3), np.uint8), cfg)


# --------------------------------------------------------------------------- human masks


def test_human_masks_match_ground_truth(small_scene):
    from arthoi.perception.human_mask import human_masks
    from arthoi.scene.video import read_video

    frames = read_video(small_scene.root / "video.mp4")
    gt = load_mask_folder(small_scene.root / "gt" / "masks" / "human", num_frames=len(frames))
    masks = human_masks(frames)
    assert masks.shape == gt.shape
    ious = [iou(m, g) for m, g in zip(masks, gt)]
    # Mean over the clip, and nearly every frame good (a frame where the door hides much of
    # the person may score lower).
    assert np.mean(ious) >= 0.8 and np.mean(np.asarray(ious) >= 0.7) >= 0.9
    # A frame without a person gives an empty mask.
    assert not human_masks(np.full((1, 64, 64, 3), 128, np.uint8)).any()


def test_import_loads_no_heavy_backends():
    code = ("import sys, arthoi.perception.masks, arthoi.perception.human_mask; "
            "bad = [m for m in ('cv2', 'mediapipe', 'segment_anything', 'sam2', 'torch') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_grow_masks_matches_a_disk_of_the_radius():
    """One pixel grown by r covers exactly the pixels within r of it (OpenCV's ellipse
    kernel); radius 0 is a copy; leading axes are kept."""
    from arthoi.perception.masks import grow_masks

    m = np.zeros((2, 21, 21), bool)
    m[1, 10, 10] = True
    g = grow_masks(m, 3)
    assert g.shape == m.shape and not g[0].any()
    assert g[1, 10, 13] and g[1, 13, 10] and not g[1, 10, 14] and not g[1, 13, 13]
    assert (grow_masks(m, 0) == m).all()
