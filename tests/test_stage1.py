"""Stage I: metrics on hand-made cases, the joint fit on synthetic motions, exports loaded in
MuJoCo, config files, and the whole stage on the small generated scene (gt/ deleted)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arthoi.config import Config, Stage1Config, load_config
from arthoi.errors import ArthoiError
from arthoi.geometry import axis_angle_matrix, make_se3, prismatic_pose, revolute_pose
from arthoi.metrics.articulation import (articulation_metrics, axis_direction_error_deg,
                                         axis_position_error_m, part_label_iou,
                                         rotation_errors_deg, state_errors)
from arthoi.stage1.joint import ArticulationError, Joint, choose_joint


def test_rotation_error_known_angles():
    g = np.stack([revolute_pose([0, 0, 1], [0, 0, 0], a) for a in (0.0, 0.3, 0.6)])
    p = np.stack([revolute_pose([0, 0, 1], [1, 2, 0], a) for a in (0.0, 0.3 + np.radians(5),
                                                                    0.6 - np.radians(2))])
    np.testing.assert_allclose(rotation_errors_deg(p, g), [0, 5, 2], atol=1e-6)
    # Relative to frame 0: a constant offset of every pose is no error.
    off = make_se3(axis_angle_matrix([1, 0, 0], 0.4), [0.1, 0, 0])
    np.testing.assert_allclose(rotation_errors_deg(g @ off, g), 0, atol=1e-6)


def test_axis_errors_known_values():
    assert axis_direction_error_deg([0, 0, 1], [0, 0, -1]) == pytest.approx(0.0)
    assert axis_direction_error_deg([0, 0, 1], [0, np.sin(0.1), np.cos(0.1)]) == \
        pytest.approx(np.degrees(0.1))
    # Skew lines: x axis through the origin and y axis through (0, 0, 2): 2 m apart.
    assert axis_position_error_m([0, 0, 0], [1, 0, 0], [0, 0, 2], [0, 1, 0]) == pytest.approx(2)
    # Parallel lines 0.3 m apart; the point along the line does not matter.
    assert axis_position_error_m([0, 0, 5], [0, 0, 1], [0.3, 0, -1], [0, 0, -1]) == \
        pytest.approx(0.3)


def test_state_error_and_iou():
    # Flipped axis and states are the same joint; both compared relative to frame 0.
    np.testing.assert_allclose(state_errors([0, -0.5, -1.0], [0, 0, -1], [0.2, 0.7, 1.1],
                                            [0, 0, 1]), [0, 0, 0.1], atol=1e-9)
    assert part_label_iou(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool)) == \
        pytest.approx(1 / 3)
    assert part_label_iou(np.zeros(3, bool), np.zeros(3, bool)) == 1.0


def _revolute_motion(T=20, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    axis = np.array([0.1, -0.2, 1.0])
    axis /= np.linalg.norm(axis)
    pivot = np.array([0.3, 0.1, 0.8])
    th = np.linspace(0, 1.2, T)
    poses = np.stack([revolute_pose(axis, pivot, a) for a in th])
    if noise:
        for P in poses[1:]:
            P[:3, :3] = axis_angle_matrix(rng.normal(size=3), noise) @ P[:3, :3]
    pts = pivot + rng.uniform([-0.02, 0.0, -0.5], [0.02, 0.6, 0.5], (400, 3))
    return axis, pivot, th, poses, pts


def test_joint_fit_recovers_revolute_and_prismatic():
    axis, pivot, th, poses, pts = _revolute_motion(noise=np.radians(0.5))
    j, ev = choose_joint(poses, pts, whole_object=False)
    assert j.type == "revolute" and ev["revolute_residual"] < ev["prismatic_residual"]
    assert axis_direction_error_deg(j.axis, axis) < 1.0
    assert axis_position_error_m(j.pivot, j.axis, pivot, axis) < 0.01
    np.testing.assert_allclose(np.abs(j.states), th, atol=0.02)
    d = np.array([0.0, 1.0, 0.2]) / np.linalg.norm([0.0, 1.0, 0.2])
    sl = np.linspace(0, 0.3, 20)
    j2, _ = choose_joint(np.stack([prismatic_pose(d, s) for s in sl]), pts, False)
    assert j2.type == "prismatic" and axis_direction_error_deg(j2.axis, d) < 1e-6
    np.testing.assert_allclose(np.abs(j2.states), sl, atol=1e-9)
    j3, _ = choose_joint(poses, pts, whole_object=True)
    assert j3.type == "free"


def test_motion_of_two_joints_is_refused():
    axis, pivot, th, poses, pts = _revolute_motion()
    # Rotate about one axis, then about a perpendicular one far away: no single joint.
    second = np.stack([revolute_pose([1, 0, 0], [0, 0, 3.0], a) for a in th])
    with pytest.raises(ArticulationError, match="not explained by one joint"):
        choose_joint(np.concatenate([poses, second @ poses[-1]]), pts, False)


def _door_tracks(kind: str, T: int = 12, seed: int = 0):
    """A 0.5 x 0.7 m door (its Gaussians and 60 surface points) 2.5 m from a 96 px camera,
    hinged on its left edge or sliding out of its front; the points' tracks under the true
    joint with 0.2 px noise, and the true poses [T, 4, 4]."""
    from arthoi.geometry import look_at_T_cw
    from arthoi.scene.format import Camera
    from arthoi.scene.gaussians import Gaussians

    rng = np.random.default_rng(seed)
    cam = Camera(K=np.array([[110.0, 0, 47.5], [0, 110.0, 47.5], [0, 0, 1]]),
                 T_cw=look_at_T_cw(np.array([1.2, 2.2, 1.2]), np.array([0.0, 0.0, 0.6])),
                 width=96, height=96)
    door = np.stack([rng.uniform(-0.25, 0.25, 400), np.zeros(400), rng.uniform(0.25, 0.95, 400)],
                    1)
    body = np.stack([rng.uniform(-0.3, 0.3, 400), rng.uniform(-0.5, -0.02, 400),
                     np.full(400, 0.2)], 1)
    means = np.concatenate([door, body]).astype(np.float32)
    n = len(means)
    g = Gaussians(means, np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32),
                  np.full((n, 3), np.log(0.01), np.float32), np.full(n, 3.0, np.float32),
                  rng.normal(0, 1, (n, 3)).astype(np.float32))
    labels = np.arange(n) < 400
    s = np.linspace(0, 1.0 if kind == "revolute" else 0.3, T) ** 1.5
    poses = np.stack([revolute_pose([0, 0, 1.0], [-0.25, 0, 0], a) if kind == "revolute"
                      else prismatic_pose(np.array([0, 1.0, 0]), a) for a in s])
    x = door[rng.choice(400, 60, replace=False)]
    px = np.stack([cam.project(x @ P[:3, :3].T + P[:3, 3])[0] for P in poses])
    px = px + rng.normal(0, 0.2, px.shape)
    return g, labels, cam, x, px, poses, s


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_joint_type_is_chosen_by_the_tracks(kind):
    """Per-frame poses that one view leaves ambiguous (here: each frame's rotation wrong by
    up to 8 degrees, compensated in translation at the part's centre) still give the right
    joint once each joint is fitted to all frames' tracks."""
    from arthoi.geometry import rotation_angle
    from arthoi.stage1.joint import select_joint, track_error_px
    from arthoi.stage1.motion import prepare

    g, labels, cam, x, px, poses, s = _door_tracks(kind)
    T = len(poses)
    frames = np.zeros((T, 96, 96, 3), np.uint8)
    none = np.zeros((T, 96, 96), bool)
    data = prepare(g, labels, cam, frames, none, none, ~none, x, px, np.ones((T, len(x)), bool),
                   np.zeros((0, 2), np.int64))
    rng = np.random.default_rng(1)
    centre = x.mean(0)
    noisy = poses.copy()
    for t in range(1, T):
        dR = axis_angle_matrix(rng.normal(size=3), np.radians(8.0) * t / T)
        noisy[t, :3, :3] = dR @ poses[t, :3, :3]
        moved = poses[t, :3, :3] @ centre + poses[t, :3, 3]
        noisy[t, :3, 3] = moved - noisy[t, :3, :3] @ centre
    joint, ev = select_joint(data, noisy, g.means[labels], False, np.ones(T, bool))
    assert joint.type == kind, ev
    assert track_error_px(data, joint) < 0.5
    true_axis = [0, 0, 1.0] if kind == "revolute" else [0, 1.0, 0]
    # A slide's component along the viewing ray shows only as perspective scale change: its
    # direction is the less certain from tracks alone.
    limit = 3.0 if kind == "revolute" else 10.0
    assert axis_direction_error_deg(joint.axis, np.array(true_axis)) < limit
    err = rotation_angle(np.einsum("tji,tjk->tik", joint.poses[:, :3, :3], poses[:, :3, :3]))
    assert np.degrees(err).mean() < 2.0 and np.degrees(err).max() < 5.0
    # A motion no joint explains (the tracks jump about) is refused.
    wild = px + rng.normal(0, 15.0, px.shape)
    wild[0] = px[0]
    bad = prepare(g, labels, cam, frames, none, none, ~none, x, wild,
                  np.ones((T, len(x)), bool), np.zeros((0, 2), np.int64))
    with pytest.raises(ArticulationError, match="not explained by one joint"):
        select_joint(bad, noisy, g.means[labels], False, np.ones(T, bool))


def test_fast_door_is_followed_frame_by_frame():
    """A door swinging 80 degrees in 8 frames (up to 18 degrees a frame), seen by 60 tracks:
    the tracks-only per-frame solve follows it on every frame. A zero-velocity smoothness
    prior weighed against the tracks' mean lags behind, frame after frame (the regression this
    guards)."""
    import dataclasses

    from arthoi.geometry import rotation_angle
    from arthoi.stage1.motion import prepare, smooth_anchor, solve_frames

    g, labels, cam, x, px, poses, s = _door_tracks("revolute", T=12)
    s = np.radians(80.0) * np.clip((np.arange(12) - 2) / 8, 0, 1) ** 2 * (
        3 - 2 * np.clip((np.arange(12) - 2) / 8, 0, 1))
    poses = np.stack([revolute_pose([0, 0, 1.0], [-0.25, 0, 0], a) for a in s])
    px = np.stack([cam.project(x @ P[:3, :3].T + P[:3, 3])[0] for P in poses])
    px = px + np.random.default_rng(3).normal(0, 0.2, px.shape)
    T = len(poses)
    frames = np.zeros((T, 96, 96, 3), np.uint8)
    none = np.zeros((T, 96, 96), bool)

    def worst_error_deg(config):
        data = prepare(g, labels, cam, frames, none, none, ~none, x, px,
                       np.ones((T, len(x)), bool), np.zeros((0, 2), np.int64), config)
        fm = solve_frames(data, with_render=False)
        err = rotation_angle(np.einsum("tji,tjk->tik", fm.poses[:, :3, :3], poses[:, :3, :3]))
        return np.degrees(err).max()

    # Per-frame noise alone (no smoothness at all): 1.4 degrees here.
    assert worst_error_deg(Stage1Config()) < 2.5
    # A zero-velocity prior at lambda_s weighed against the tracks' mean, not their sum.
    lagging = dataclasses.replace(Stage1Config(), smooth_order=1, w_smooth=0.1 * len(x))
    assert worst_error_deg(lagging) > 20.0
    import torch
    xi = torch.tensor([[0.0] * 6, [1.0] * 6, [3.0] * 6, [9.0] * 6])
    for order, at3 in ((1, 3.0), (2, 5.0)):  # the previous frame; 3 + (3 - 1)
        data = prepare(g, labels, cam, frames, none, none, ~none, x, px,
                       np.ones((T, len(x)), bool), np.zeros((0, 2), np.int64),
                       dataclasses.replace(Stage1Config(), smooth_order=order))
        assert torch.allclose(smooth_anchor(data, xi, 3), torch.full((6,), at3))
        assert torch.allclose(smooth_anchor(data, xi, 1), torch.zeros(6))  # frame 0 alone


def test_pnp_start_follows_a_door_the_warm_start_loses():
    """PnP of the tracks alone gives the door's true pose (RANSAC ignores three tracks dragged
    10 px off; the door's points are coplanar, where EPnP flips the plane), and starting
    frames from it keeps a door turning 30 degrees a frame on track. (The generated fridge
    of the end-to-end test is where the warm start alone settled on the wrong edge's hinge,
    43 degrees off: test_stage1_on_generated_scene_without_gt.)"""
    import dataclasses

    from arthoi.geometry import rotation_angle
    from arthoi.stage1.motion import pnp_pose, prepare, solve_frames

    g, labels, cam, x, px, poses, s = _door_tracks("revolute", T=8)
    s = np.radians([0, 0, 30, 60, 90, 90, 90, 90])
    poses = np.stack([revolute_pose([0, 0, 1.0], [-0.25, 0, 0], a) for a in s])
    px = np.stack([cam.project(x @ P[:3, :3].T + P[:3, 3])[0] for P in poses])
    px = px + np.random.default_rng(4).normal(0, 0.2, px.shape)
    px[2:, :3] += np.array([10.0, -6.0])  # three tracks dragged off by the arm
    T = len(poses)
    frames = np.zeros((T, 96, 96, 3), np.uint8)
    none = np.zeros((T, 96, 96), bool)

    def data_with(config):
        return prepare(g, labels, cam, frames, none, none, ~none, x, px,
                       np.ones((T, len(x)), bool), np.zeros((0, 2), np.int64), config)

    data = data_with(Stage1Config())
    for t in (2, 4):
        P = pnp_pose(data, t)
        assert np.degrees(rotation_angle(P[:3, :3].T @ poses[t, :3, :3])) < 1.0
        moved = x @ P[:3, :3].T + P[:3, 3]
        truth = x @ poses[t, :3, :3].T + poses[t, :3, 3]
        assert np.abs(moved - truth).max() < 0.03  # 1 px is 2.5 cm at the door

    def worst_error_deg(config):
        fm = solve_frames(data_with(config), with_render=False)
        err = rotation_angle(np.einsum("tji,tjk->tik", fm.poses[:, :3, :3], poses[:, :3, :3]))
        return np.degrees(err).max()

    with_pnp = worst_error_deg(Stage1Config())
    assert with_pnp < 2.0
    assert with_pnp <= worst_error_deg(dataclasses.replace(Stage1Config(), pnp_start=False)) + 0.5


def test_track_residuals_single_out_a_track_the_motion_does_not_explain():
    """Tracks of the door under its true motion reproject within their 0.2 px noise; one that
    followed something else (a static point the door swung over) is off by its detour."""
    from arthoi.stage1.motion import prepare, track_residuals

    g, labels, cam, x, px, poses, _ = _door_tracks("revolute", T=10)
    px = px.copy()
    px[4:, 7] += np.array([6.0, -4.0])  # from frame 4 on, 7.2 px away
    T = len(poses)
    none = np.zeros((T, 96, 96), bool)
    vis = np.ones((T, len(x)), bool)
    vis[:, 9] = False  # never seen: no residual
    data = prepare(g, labels, cam, np.zeros((T, 96, 96, 3), np.uint8), none, none, ~none, x, px,
                   vis, np.zeros((0, 2), np.int64))
    res = track_residuals(data, poses)
    assert np.isnan(res[9])
    others = np.delete(res, [7, 9])
    assert others.max() < 0.6 and abs(res[7] - np.hypot(6.0, 4.0)) < 0.5


def test_share_of_tracks_on_the_labelled_part():
    """The check behind "the tracks' motion and the part masks disagree": the share of the
    moving tracks' points whose nearest Gaussian is labelled moving."""
    from arthoi.stage1.pipeline import _share_on_labels

    means = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], 1)
    labels = means[:, 0] > 0.55  # the Gaussians at x = 0.6 .. 1.0
    points = np.array([[0.61, 0.01, 0], [0.92, 0, 0.02], [0.38, 0, 0], [0.99, 0, 0]])
    assert _share_on_labels(means, labels, points) == 0.75
    assert _share_on_labels(means, np.zeros(11, bool), points) == 0.0
    assert _share_on_labels(means, labels, np.zeros((0, 3))) == 0.0


def test_moved_frames_hold_while_the_part_is_hidden():
    """The part has moved on every frame after it did, including those where the person
    hides all of its tracks; frames before it moved have not."""
    from arthoi.perception.tracks import Tracks
    from arthoi.stage1.segment import TrackClasses, moved_frames

    T, n = 10, 8
    shift = np.array([0, 0, 0, 0.5, 6, 10, 10, 10, 10, 10], np.float32)
    xy = np.zeros((T, n, 2), np.float32)
    xy[..., 0] = 20 + np.arange(n)[None] * 3 + shift[:, None]
    vis = np.ones((T, n), bool)
    vis[5:8] = False  # all hidden on frames 5-7
    cl = TrackClasses(np.arange(n), np.ones(n, bool), np.full(n, 10, np.float32), 5.0)
    moved = moved_frames(Tracks(xy, vis, np.zeros(n, np.int64)), cl, Stage1Config())
    assert moved.tolist() == [False, False, False, False, True, True, True, True, True, True]


def _render_clip(g, labels, cam, poses):
    """Frames [T, H, W, 3] uint8 of the Gaussians with the labelled part at each pose over a
    textured background, and the region [T, H, W] where the object can be."""
    import cv2
    import torch

    from arthoi.stage1.motion import pose_matrices, prepare, render, xi_from_pose

    T, H, W = len(poses), cam.height, cam.width
    zeros = np.zeros((T, H, W), bool)
    blank = prepare(g, labels, cam, np.zeros((T, H, W, 3), np.uint8), zeros, zeros, ~zeros,
                    np.zeros((0, 3)), np.zeros((T, 0, 2)), np.zeros((T, 0), bool),
                    np.zeros((0, 2), np.int64))
    rng = np.random.default_rng(5)
    bg = rng.uniform(0.2, 0.8, (H, W, 3)).astype(np.float32)
    frames, covered = [], []
    for P in poses:
        xi = torch.tensor(xi_from_pose(P, blank.centre.double().numpy()), dtype=torch.float32)
        with torch.no_grad():
            rgb, alpha, _, _ = render(blank, *pose_matrices(xi, blank.centre))
        img = rgb.numpy() + (1 - alpha.numpy()[..., None]) * bg
        frames.append(np.clip(np.round(img * 255), 0, 255).astype(np.uint8))
        covered.append(alpha.numpy() > 0.01)
    region = np.stack([cv2.dilate(c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                       for c in covered])
    return np.stack(frames), region


def _rendered_door_clip(T: int = 6):
    """Frames of the test door rendered at its true poses over a textured background, with
    the region where the object can be; the door swings to 60 degrees."""
    g, labels, cam, x, _, _, _ = _door_tracks("revolute", T=T)
    poses = np.stack([revolute_pose([0, 0, 1.0], [-0.25, 0, 0], a)
                      for a in np.radians(np.linspace(0, 60, T))])
    frames, region = _render_clip(g, labels, cam, poses)
    return g, labels, cam, x, poses, frames, region


def test_render_loss_finds_the_part_where_the_video_shows_it():
    """No track is seen and the part masks were never prompted: composited over the
    background, the colour term alone prefers the true pose of the door to the pose it had a
    frame before, while the rendered object's own pixels alone cannot tell them apart as
    well. A part mask that contradicts the labels on frame 0 is not used."""
    import dataclasses

    import torch

    from arthoi.stage1.motion import mask_agreement, prepare, render_loss, xi_from_pose
    from arthoi.stage1.motion import pose_matrices

    g, labels, cam, x, poses, frames, region = _rendered_door_clip()
    T = len(poses)
    zeros = np.zeros(region.shape, bool)

    def loss_ratio(background):
        cfg = dataclasses.replace(Stage1Config(), render_background=background)
        data = prepare(g, labels, cam, frames, zeros, zeros, region, x,
                       np.zeros((T, len(x), 2)), np.zeros((T, len(x)), bool),
                       np.zeros((0, 2), np.int64), cfg, mask_frames=np.zeros(T, bool))
        c = data.centre.double().numpy()

        def loss(t, P):
            xi = torch.tensor(xi_from_pose(P, c), dtype=torch.float32)
            with torch.no_grad():
                return float(render_loss(data, t, *pose_matrices(xi, data.centre)))
        return [loss(t, poses[t - 1]) / loss(t, poses[t]) for t in range(2, T)], data

    with_bg, data = loss_ratio(True)
    without, _ = loss_ratio(False)
    assert min(with_bg) > 1.5  # the true pose costs well under the previous one
    assert min(with_bg) > max(without)
    # An empty mask on frame 0 disagrees with the labelled door there: no silhouette term.
    assert mask_agreement(data) == 0.0 and not data.silhouette_frames.any()


def test_background_is_the_median_where_nothing_covers_it():
    from arthoi.stage1.motion import _background

    T = 5
    frames = np.zeros((T, 4, 4, 3), np.uint8)
    frames[:] = (np.arange(T) * 10)[:, None, None, None]
    covered = np.zeros((T, 4, 4), bool)
    covered[:, 0, 0] = True  # always covered: never seen
    covered[3:, 1, 1] = True  # seen on frames 0-2 only
    bg, known = _background(frames, covered)
    assert not known[0, 0] and known[1, 1] and known.sum() == 15
    assert bg[1, 1, 0] == 10 and bg[2, 2, 0] == 20  # medians of (0, 10, 20) and 0..40


def test_whole_object_moves_ignores_tracks_on_the_outline():
    from arthoi.perception.tracks import Tracks
    from arthoi.stage1.segment import TrackClasses, whole_object_moves

    mask = np.zeros((64, 64), bool)
    mask[10:50, 10:50] = True
    yx = np.stack(np.meshgrid(np.arange(12, 49, 3), np.arange(12, 49, 3), indexing="ij"),
                  -1).reshape(-1, 2)
    xy = yx[:, ::-1].astype(np.float32)
    T = 4
    tracks = Tracks(np.repeat(xy[None], T, 0), np.ones((T, len(xy)), bool),
                    np.zeros(len(xy), np.int64))
    dist = np.minimum.reduce([yx[:, 0] - 10, 49 - yx[:, 0], yx[:, 1] - 10, 49 - yx[:, 1]])
    outline = dist < 8
    ids = np.arange(len(xy))
    # Everything moves but the tracks by the outline (the background's): the whole object.
    cl = TrackClasses(ids, ~outline, np.zeros(len(xy), np.float32), 5.0)
    assert outline.sum() > 0.3 * len(xy)
    assert whole_object_moves(tracks, cl, mask)
    # A static region inside: a part moves, the rest does not.
    inner_static = ~outline & (yx[:, 1] < 30)
    cl = TrackClasses(ids, ~outline & ~inner_static, np.zeros(len(xy), np.float32), 5.0)
    assert not whole_object_moves(tracks, cl, mask)


def test_tracks_on_the_person_are_hidden():
    """A track is hidden exactly on the frames where it lies within the margin of the
    person's mask; elsewhere, and with a negative margin, it is unchanged."""
    from arthoi.perception.tracks import Tracks
    from arthoi.stage1.segment import hide_behind_person

    T = 3
    xy = np.array([[[10.0, 10.0], [30.0, 30.0]]] * T, np.float32)
    hm = np.zeros((T, 40, 40), bool)
    hm[1, 28:33, 28:33] = True  # the arm over track 1 on frame 1
    hm[2, 14:20, 10] = True  # 4 px from track 0 on frame 2
    tracks = Tracks(xy, np.ones((T, 2), bool), np.zeros(2, np.int64), np.ones((T, 2), np.float32))
    out = hide_behind_person(tracks, hm, 4)
    assert out.visible.tolist() == [[True, True], [True, False], [False, True]]
    assert out.confidence[1, 1] == 0.0 and out.confidence[1, 0] == 1.0
    assert hide_behind_person(tracks, hm, 3).visible[2].tolist() == [True, True]
    assert hide_behind_person(tracks, hm, -1).visible.all()


@pytest.mark.parametrize("kind", ["revolute", "prismatic", "free"])
def test_exports_load_in_mujoco_and_reproduce_poses(tmp_path, kind):
    import trimesh

    from arthoi.export.articulated import write_articulated
    from arthoi.export.check import mujoco_pose_errors
    from arthoi.scene.format import Camera

    axis, pivot, th, poses, _ = _revolute_motion(T=8)
    if kind == "prismatic":
        poses = np.stack([prismatic_pose(axis, s) for s in np.linspace(0, 0.3, 8)])
        th = np.linspace(0, 0.3, 8)
    if kind == "free":
        poses = np.stack([make_se3(axis_angle_matrix([0, 0, 1], 0.1 * k), [0.05 * k, 0, 0])
                          for k in range(8)])
        th = np.zeros(8)
    j = Joint(kind, axis, pivot, th, poses)
    body = trimesh.creation.box([0.6, 0.5, 1.0])
    body.apply_translation([0, -0.3, 0.5])
    door = trimesh.creation.box([0.6, 0.02, 1.0])
    door.apply_translation([0, 0.0, 0.5])
    mesh = trimesh.util.concatenate([body, door])
    means = np.concatenate([body.sample(500), door.sample(500)])
    labels = np.r_[np.zeros(500, bool), np.ones(500, bool)]
    cam = Camera(np.array([[200.0, 0, 64], [0, 200, 64], [0, 0, 1]]), np.eye(4), 128, 128)
    write_articulated(tmp_path, j, labels, means, mesh, cam, {"type": kind})
    for f in ("object.xml", "object.urdf"):
        dt, dr = mujoco_pose_errors(tmp_path / f, th, poses)
        assert dt < 1e-3 and dr < 0.1, (f, dt, dr)
    rec = json.loads((tmp_path / "articulation.json").read_text())
    assert rec["format"] == "arthoi.articulation/1" and rec["type"] == kind
    assert np.load(tmp_path / "part_labels.npy").sum() == 500
    if kind != "free":
        moving = trimesh.load(tmp_path / "meshes" / "moving.obj", force="mesh")
        assert moving.bounds[1, 1] < 0.02  # the door, not the body


def test_config_file_round_trip_and_errors(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"stage1": {"tau_f": 0.03, "use_binding": False}}))
    cfg = load_config(str(p))
    assert cfg.stage1.tau_f == 0.03 and cfg.stage1.use_binding is False
    assert Config.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    for bad, msg in [({"stage9": {}}, "unknown section"), ({"stage1": {"tauf": 1}}, "unknown key"),
                     ({"stage1": {"tau_f": "x"}}, "must be a float"),
                     ({"stage1": {"tau_f": 0.9}}, "tau_f")]:
        p.write_text(json.dumps(bad))
        with pytest.raises(ArthoiError, match=msg):
            load_config(str(p))
    p.write_text("{not json")
    with pytest.raises(ArthoiError, match="not a valid JSON"):
        load_config(str(p))


def test_fridge_runs_identically_without_gt(fridge_run):
    """The run with gt/ present opens no file under it (an audit hook watched), and the run
    with gt/ deleted gives the same result up to float noise: two runs on the same inputs can
    differ in the last digits (kernels whose summation order follows memory alignment), which
    the solvers carry on to ~1e-4 in the axis."""
    assert json.loads((fridge_run.parent / "with_gt" / "gt_reads.json").read_text()) == []
    a = json.loads((fridge_run / "articulation.json").read_text())
    b = json.loads((fridge_run.parent / "with_gt" / "articulation.json").read_text())
    assert a["type"] == b["type"]
    for k in ("axis", "pivot", "states", "part_poses"):
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=2e-3)
    la = np.load(fridge_run / "part_labels.npy")
    lb = np.load(fridge_run.parent / "with_gt" / "part_labels.npy")
    assert (la == lb).mean() > 0.999


def test_stage1_on_generated_scene_without_gt(fridge_run, fridge_scene):
    from arthoi.bench.stage1 import gt_articulation
    from arthoi.export.check import mujoco_pose_errors

    rec = json.loads((fridge_run / "articulation.json").read_text())
    gt, gt_labels = gt_articulation(fridge_scene.root)
    pred = {k: np.asarray(rec[k]) if k != "type" else rec[k]
            for k in ("type", "axis", "pivot", "states", "part_poses")}
    m = articulation_metrics(pred, gt, np.load(fridge_run / "part_labels.npy"), gt_labels)
    assert m["type_correct"]
    assert m["axis_direction_error_deg"] < 10.0
    assert m["rotation_error_deg"] < 15.0
    assert m["part_iou"] > 0.4
    for f in ("object.xml", "object.urdf"):
        dt, dr = mujoco_pose_errors(fridge_run / f, pred["states"], pred["part_poses"])
        assert dt < 1e-3 and dr < 0.1
    cfg = json.loads((fridge_run / "config.json").read_text())
    assert cfg["stage1"]["tau_f"] == Stage1Config().tau_f


def test_static_video_is_refused(small_scene, tmp_path):
    """A video that shows no motion of the object: a clear error, not an articulation."""
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene
    from arthoi.stage1.pipeline import reconstruct_object

    scene = load_scene(small_scene.root)
    obs = observe(scene)
    obs.frames = np.repeat(obs.frames[:1], len(obs.frames), 0)
    obs.tracks.xy[:] = obs.tracks.xy[:1]
    with pytest.raises(ArticulationError, match="no motion of the object"):
        reconstruct_object(scene, obs)


def _plane_gaussians(n=40, z=2.0, spacing=0.01):
    """A square of flat Gaussians facing the camera (normal -z) at depth z."""
    from arthoi.scene.gaussians import Gaussians

    xs = (np.arange(n) - n / 2) * spacing
    X, Y = np.meshgrid(xs, xs)
    means = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    quats = np.tile([1.0, 0, 0, 0], (len(means), 1))
    scales = np.tile([0.6 * spacing, 0.6 * spacing, 5e-4], (len(means), 1))
    return Gaussians.from_colors(means, quats, scales, np.full(len(means), 0.9),
                                 np.full((len(means), 3), 0.5))


def test_surface_depth_hits_the_plane_exactly():
    from arthoi.scene.format import Camera
    from arthoi.stage1.pipeline import surface_depth

    g = _plane_gaussians()
    cam = Camera(np.array([[300.0, 0, 64], [0, 300, 64], [0, 0, 1]]), np.eye(4), 128, 128)
    px = np.array([[64.0, 64.0], [70.3, 58.1], [300.0, 300.0]])
    z, hit = surface_depth(g, cam, px)
    np.testing.assert_allclose(z[:2], 2.0, atol=1e-9)
    assert np.isinf(z[2]) and hit[2] == -1 and (hit[:2] >= 0).all()


def test_track_hypothesis_votes_pick_the_explaining_motion():
    from arthoi.perception.object_view import render_object
    from arthoi.scene.format import Camera
    from arthoi.stage1.labels import track_hypothesis_votes

    g = _plane_gaussians()
    cam = Camera(np.array([[300.0, 0, 64], [0, 300, 64], [0, 0, 1]]), np.eye(4), 128, 128)
    depth0 = render_object(g, cam, scale_factor=0.35).depth[0]
    T = 6
    poses = np.stack([prismatic_pose([1, 0, 0], 0.01 * t) for t in range(T)])  # 1.5 px/frame
    pts = np.array([[-0.1, 0.0, 2.0], [0.1, 0.05, 2.0]])  # one moving, one static track
    moved = np.stack([(pts[0] @ P[:3, :3].T + P[:3, 3]) for P in poses])
    uv_m, _ = cam.project(moved)
    uv_s, _ = cam.project(pts[1])
    pixels = np.stack([uv_m, np.repeat(uv_s[None], T, 0)], 1)
    part, static = track_hypothesis_votes(g.means, cam, depth0, pts, pixels,
                                          np.ones((T, 2), bool), poses)
    uv0, _ = cam.project(g.means)
    near_m = np.linalg.norm(uv0 - cam.project(pts[0])[0], axis=1) < 2
    near_s = np.linalg.norm(uv0 - uv_s, axis=1) < 2
    assert part[near_m].min() > 0 and static[near_m].max() == 0
    assert static[near_s].min() > 0 and part[near_s].max() == 0


def test_components_label_hidden_gaussians_and_propagation():
    import trimesh

    from arthoi.stage1.labels import LabelVotes, group_by_components, propagate_labels

    a = trimesh.creation.box([0.5, 0.02, 1.0])
    b = trimesh.creation.box([0.5, 0.5, 1.0])
    b.apply_translation([0, -0.3, 0])
    mesh = trimesh.util.concatenate([a, b])
    means = np.concatenate([a.sample(300, seed=1), b.sample(300, seed=2)])
    part = np.r_[np.where(np.arange(300) < 100, 1.0, 0.0), np.zeros(300)]
    static = np.r_[np.zeros(300), np.where(np.arange(300) < 100, 1.0, 0.0)]
    votes = LabelVotes(part, static, part > static, (part + static) > 0)
    labels = group_by_components(means, votes, mesh)
    np.testing.assert_array_equal(labels, np.r_[np.ones(300, bool), np.zeros(300, bool)])
    prop = propagate_labels(means, votes.labels, votes.observed, 5)
    assert prop[:100].all() and not prop[300:400].any()
    # A piece seen on few of its Gaussians (a panel edge-on, beside the door's edge) keeps
    # its per-Gaussian labels, whatever those few voted.
    few = np.arange(300) < 30
    part = np.r_[np.where(few, 1.0, 0.0), np.zeros(300)]
    votes = LabelVotes(part, np.zeros(600), part > 0, part > 0)
    labels = group_by_components(means, votes, mesh)
    np.testing.assert_array_equal(labels, votes.labels)
    assert group_by_components(means, votes, mesh, min_observed=0.05)[:300].all()


def test_piece_ids_exact_along_a_door_edge():
    """Gaussians on a door 2 mm from its carcass join the door, however close to the gap."""
    import trimesh

    from arthoi.stage1.labels import piece_ids

    door = trimesh.creation.box([0.6, 0.02, 1.8])
    carcass = trimesh.creation.box([0.6, 0.6, 1.8])
    carcass.apply_translation([0, -0.312, 0])  # a 2 mm gap between the two
    mesh = trimesh.util.concatenate([door, carcass])
    rng = np.random.default_rng(0)
    # Points on the door's back face and the carcass's front face, 1 mm either side of the gap.
    xz = rng.uniform([-0.3, -0.9], [0.3, 0.9], (400, 2))
    on_door = np.c_[xz[:, 0], np.full(400, -0.009), xz[:, 1]]
    on_carcass = np.c_[xz[:, 0], np.full(400, -0.013), xz[:, 1]]
    ids = piece_ids(np.concatenate([on_door, on_carcass]), mesh)
    door_id = ids[0]
    assert (ids[:400] == door_id).all() and (ids[400:] != door_id).all()
    assert piece_ids(on_door, door) is None and piece_ids(on_door, None) is None


def test_binding_keeps_only_quasi_static_pairs():
    from arthoi.perception.object_view import render_object
    from arthoi.scene.format import Camera
    from arthoi.stage1.labels import binding_pairs

    g = _plane_gaussians(n=40)
    cam = Camera(np.array([[300.0, 0, 64], [0, 300, 64], [0, 0, 1]]), np.eye(4), 128, 128)
    depth0 = render_object(g, cam, scale_factor=0.35).depth[0]
    labels = g.means[:, 0] > 0  # right half moves, hinged on the line x = 0
    poses = np.stack([revolute_pose([0, 1, 0], [0, 0, 2.0], a) for a in np.linspace(0, 1, 5)])
    hinge_px, _ = cam.project(np.array([[0.005, y, 2.0] for y in (-0.1, 0, 0.1)]
                                       + [[0.15, 0.0, 2.0]]))
    pairs = binding_pairs(g.means, labels, cam, depth0, hinge_px, 3.0, poses)
    assert len(pairs) and labels[pairs[:, 0]].all() and not labels[pairs[:, 1]].any()
    # The far "hinge" pixel (15 cm from the axis) moves too much to bind.
    assert g.means[pairs[:, 0], 0].max() < 0.02


def test_chain_minimum_matches_brute_force():
    """Viterbi over one candidate per frame finds the same minimum as trying every path."""
    import itertools

    from arthoi.stage1.joint import _chain_minimum

    rng = np.random.default_rng(3)
    T, K, w = 5, 4, 7.0
    cand = np.cumsum(rng.normal(0, 0.3, (T, K)), 0)
    unary = rng.uniform(0, 1, (T, K))

    def cost(path):
        s = cand[np.arange(T), list(path)]
        return unary[np.arange(T), list(path)].sum() + w * (np.diff(s) ** 2).sum()

    best = min(itertools.product(range(K), repeat=T), key=cost)
    got = _chain_minimum(cand, unary, w)
    assert np.isclose(cost(got), cost(best)) and tuple(got) == best


def test_quadratic_polish_finds_the_vertices_between_grid_points():
    """Costs that are parabolas with their minima between the grid points: without smoothness
    the polish returns each vertex exactly; with it, the exact minimiser of the continuous
    objective (brute-force check by scipy); a frame at the grid's edge keeps its state."""
    from scipy.optimize import minimize

    from arthoi.stage1.joint import _quadratic_polish

    rng = np.random.default_rng(0)
    T, h = 6, 0.01
    truth = np.r_[0.0, np.cumsum(rng.uniform(0.05, 0.1, T - 1))]
    grid = np.round(truth / h) * h  # the grid choice, within h/2 of the vertex
    seen = grid[:, None] + h * np.array([-1.0, 1.0])[None, :]
    curv = rng.uniform(1.0, 5.0, T)

    def q(s):
        return curv[:, None] * (s - truth[:, None]) ** 2

    got = _quadratic_polish(grid, q(grid[:, None])[:, 0], seen, q(seen), 0.0)
    assert got[0] == 0.0 and np.allclose(got[1:], truth[1:], atol=1e-9)
    w = 0.3
    got = _quadratic_polish(grid, q(grid[:, None])[:, 0], seen, q(seen), w)

    def f(s):
        s = np.r_[0.0, s]
        return (curv * (s - truth) ** 2)[1:].sum() + w * (np.diff(s) ** 2).sum()

    ref = minimize(f, grid[1:], method="BFGS", options={"gtol": 1e-12}).x
    inside = (ref > seen[1:, 0]) & (ref < seen[1:, 1])
    assert inside.all() and np.allclose(got[1:], ref, atol=1e-6)
    edge = seen.copy()
    edge[3] = grid[3] - h  # nothing evaluated above frame 3's choice
    got = _quadratic_polish(grid, q(grid[:, None])[:, 0], edge, q(edge), 0.0)
    assert got[3] == grid[3] and np.allclose(got[[1, 2, 4, 5]], truth[[1, 2, 4, 5]])


def test_state_search_recovers_states_the_gradient_left_off():
    """The door's states set 6 degrees wrong (alternately either side) on the true hinge: the
    search along the joint, by the rendering loss alone (no track is seen; the clip's 12
    degree steps are far beyond lambda_s's noise scale, so it is weighed low), puts every
    frame back within a degree; off, it leaves the joint as it is."""
    import dataclasses

    from arthoi.stage1.joint import search_states, with_states
    from arthoi.stage1.motion import prepare

    g, labels, cam, x, poses, frames, region = _rendered_door_clip()
    T = len(poses)
    truth = np.radians(np.linspace(0, 60, T))
    zeros = np.zeros(region.shape, bool)
    cfg = dataclasses.replace(Stage1Config(), state_search_steps=9, state_search_deg=8.0,
                              w_smooth=1e-4)
    data = prepare(g, labels, cam, frames, zeros, zeros, region, x,
                   np.zeros((T, len(x), 2)), np.zeros((T, len(x)), bool),
                   np.zeros((0, 2), np.int64), cfg, mask_frames=np.zeros(T, bool))
    wrong = truth + np.radians(6.0) * (-1.0) ** np.arange(T)
    wrong[0] = 0.0
    joint = with_states(Joint("revolute", np.array([0, 0, 1.0]), np.array([-0.25, 0, 0]),
                              wrong, poses, {}, {}), wrong)
    moved = np.arange(T) > 0
    found = search_states(data, joint, moved)
    assert np.degrees(np.abs(found.states - truth)).max() < 1.0
    # Started 0.06 degrees away (float noise carried through the refinement), the grid moves
    # with its start; the polished states move far less.
    shifted = wrong + np.r_[0.0, np.full(T - 1, 1e-3)]
    again = search_states(data, with_states(joint, shifted), moved)
    assert np.abs(again.states - found.states).max() < 3e-4
    assert np.allclose(found.extra["state_search"]["before"], wrong)
    assert np.allclose(found.poses[-1], poses[-1], atol=0.02)
    off = search_states(dataclasses.replace(data, config=dataclasses.replace(
        cfg, state_search_steps=0)), joint, moved)
    assert off is joint


def test_batched_track_and_binding_losses_match_the_per_frame_ones():
    """track_losses / binding_losses over all frames at once equal track_loss / binding_loss
    frame by frame (some tracks hidden, one frame with none seen), gradients included."""
    import torch

    from arthoi.stage1.motion import (binding_loss, binding_losses, prepare, track_loss,
                                      track_losses)

    g, labels, cam, x, px, poses, _ = _door_tracks("revolute", T=6)
    T = len(poses)
    rng = np.random.default_rng(2)
    vis = rng.uniform(size=(T, len(x))) > 0.3
    vis[3] = False
    px = np.where(vis[..., None], px, np.nan)
    none = np.zeros((T, 96, 96), bool)
    pairs = np.stack([np.arange(5), 400 + np.arange(5)], 1)
    data = prepare(g, labels, cam, np.zeros((T, 96, 96, 3), np.uint8), none, none, ~none, x,
                   px, vis, pairs)
    R = torch.tensor(poses[:, :3, :3], dtype=torch.float32, requires_grad=True)
    tr = torch.tensor(poses[:, :3, 3] + 0.01, dtype=torch.float32, requires_grad=True)
    for batched, single in (
            (track_losses(data, R, tr), [track_loss(data, t, R[t], tr[t]) for t in range(T)]),
            (binding_losses(data, R, tr), [binding_loss(data, R[t], tr[t]) for t in range(T)])):
        single = torch.stack(single)
        assert torch.allclose(batched, single, rtol=1e-5, atol=1e-7)
        ga = torch.autograd.grad(batched.sum(), [R, tr])
        gb = torch.autograd.grad(single.sum(), [R, tr])
        assert all(torch.isfinite(a).all() and torch.allclose(a, b, rtol=1e-4, atol=1e-6)
                   for a, b in zip(ga, gb))
    assert float(track_losses(data, R, tr)[3].detach()) == 0.0


def test_local_ncc_matches_a_direct_computation_and_ignores_gain_and_bias():
    import torch

    from arthoi.stage1.appearance import local_ncc

    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, (2, 9, 11, 3)).astype(np.float32)
    b = rng.uniform(0, 1, (9, 11, 3)).astype(np.float32)
    ncc, std = local_ncc(torch.from_numpy(a), torch.from_numpy(b), 5)
    for k, i, j in [(0, 0, 0), (1, 4, 5), (0, 8, 10), (1, 2, 9)]:
        win = np.s_[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3]
        vals = []
        for ch in range(3):
            x, y = a[k][win][..., ch].ravel(), b[win][..., ch].ravel()
            x, y = x - x.mean(), y - y.mean()
            vals.append((x * y).mean() / np.sqrt((x * x).mean() * (y * y).mean() + 1e-6))
        assert abs(float(ncc[k, i, j]) - np.mean(vals)) < 1e-4
        assert abs(float(std[k, i, j]) - np.mean([b[win][..., ch].std() for ch in range(3)])) \
            < 1e-4
    same, _ = local_ncc(torch.from_numpy(0.5 * b[None] + 0.2), torch.from_numpy(b), 5)
    assert float(same.min()) > 0.99
    # Undefined pixels (0 weight) hold anything and do not count.
    weight = np.ones((1, 9, 11), np.float32)
    weight[0, :, 6:] = 0
    junk = 0.5 * b + 0.2
    junk[:, 6:] = rng.uniform(0, 1, (9, 5, 3))
    masked, _ = local_ncc(torch.from_numpy(junk[None]), torch.from_numpy(b), 5,
                          torch.from_numpy(weight))
    assert float(masked[0, :, :6].min()) > 0.99


def _opaque_door_clip(T: int = 6):
    """The door clip of :func:`_rendered_door_clip` with an opaque door: 60 x 84 Gaussians
    of 7 mm on a grid with a smooth two-tone pattern (the sparse test door lets the
    background through, which no appearance comparison can use)."""
    import dataclasses

    g, labels, cam, x, poses, frames, region = _rendered_door_clip(T=T)
    u, v = np.meshgrid(np.linspace(-0.25, 0.25, 60), np.linspace(0.25, 0.95, 84))
    door = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], 1).astype(np.float32)
    col = 0.5 + 0.35 * np.stack([np.sin(25 * u.ravel()), np.cos(19 * v.ravel()),
                                 np.sin(13 * (u + v).ravel())], 1)
    body = ~labels
    n = len(door)
    means = np.concatenate([door, g.means[body]])
    g = dataclasses.replace(
        g, means=means, quats=np.concatenate([np.tile([1.0, 0, 0, 0], (n, 1)), g.quats[body]]
                                             ).astype(np.float32),
        log_scales=np.concatenate([np.full((n, 3), np.log(0.007)), g.log_scales[body]]
                                  ).astype(np.float32),
        opacity_logits=np.concatenate([np.full(n, 3.0), g.opacity_logits[body]]
                                      ).astype(np.float32),
        sh_dc=np.concatenate([(col - 0.5) / 0.28209479177387814, g.sh_dc[body]]
                             ).astype(np.float32))
    labels = np.arange(len(means)) < n
    return (g, labels, cam, poses) + _render_clip(g, labels, cam, poses)


def test_appearance_check_replaces_a_wrong_joint_with_the_hinge_the_frames_show():
    """The door's frames and no track: a slide fitted where the door swings is replaced by
    the hinge on the door's left edge, with states within a few degrees of the swing; the
    true hinge, fitted, stays. Explaining the frames better but not by the margin, the
    hinge replaces the slide only if the tracks fit it about as well. The check's composite
    of the static and moving layers equals the whole object's rendering where they do not
    interleave."""
    import torch

    from arthoi.stage1.appearance import (appearance_data, check_joint, _render_layer,
                                          static_layer)
    from arthoi.stage1.joint import with_states
    from arthoi.stage1.motion import render

    g, labels, cam, poses, frames, region = _opaque_door_clip(T=6)
    T = len(poses)
    truth = np.radians(np.linspace(0, 60, T))
    moved = np.arange(T) > 0
    none = np.zeros(region.shape, bool)
    views = [appearance_data(g, labels, cam, frames, none, region[0], moved, Stage1Config(),
                             scale) for scale in (0.5, 1.0)]
    fine = views[1]
    lay = static_layer(fine)
    P = torch.as_tensor(poses[-1:], dtype=torch.float32)
    mrgb, ma, mz = _render_layer(fine, fine.moving, P)
    whole = render(fine, P[0, :3, :3], P[0, :3, 3])
    front = (mz[0] < lay.z)[..., None]
    comp = torch.where(front, mrgb[0] + (1 - ma[0][..., None]) * lay.rgb,
                       lay.rgb + (1 - lay.alpha[..., None]) * mrgb[0])
    assert float((comp - whole[0]).abs().max()) < 0.05

    slide = with_states(Joint("prismatic", np.array([0, 1.0, 0]), np.zeros(3), truth * 0.3,
                              poses), truth * 0.3)
    alt, ev = check_joint(*views, slide, moved, g.means, g.means[labels])
    assert ev["replaced"] and alt.type == "revolute"
    assert abs(abs(alt.axis[2]) - 1) < 1e-6
    assert np.linalg.norm(alt.pivot[:2] - [-0.25, 0.0]) < 0.02
    signed = alt.states * np.sign(alt.axis[2])
    assert np.degrees(np.abs(signed - truth)).max() < 3.0
    hinge = with_states(Joint("revolute", np.array([0, 0, 1.0]), np.array([-0.25, 0, 0]), truth,
                              poses), truth)
    kept, ev = check_joint(*views, hinge, moved, g.means, g.means[labels])
    assert kept is None and not ev["replaced"]
    # Without the clear margin, the better candidate needs the tracks' consent.
    import dataclasses

    strict = [dataclasses.replace(v, config=dataclasses.replace(
        v.config, appearance_margin=100.0)) for v in views]
    alt, ev = check_joint(*strict, slide, moved, g.means, g.means[labels],
                          track_errors=lambda j: (1.0, 1.2))
    assert ev["replaced"] and "tracks as well" in ev["reason"] and alt.type == "revolute"
    for errs in (lambda j: (0.5, 2.0), None):
        kept, ev = check_joint(*strict, slide, moved, g.means, g.means[labels],
                               track_errors=errs)
        assert kept is None and not ev["replaced"]
    # The chain through every frame reuses the ranking's coarse costs on the checked frames:
    # the same states as computing them again.
    from arthoi.stage1.appearance import Scorer, candidate_joints, chain_states, check_frames

    sc = Scorer(*views, check_frames(moved, 6))
    win = sc.rank(candidate_joints(g.means, g.means[labels], T))[1][0][1]
    assert set(sc._grid_costs[id(win)][1]) == set(sc.frames.tolist())
    assert len(sc.coarse.moving["means"]) < len(views[0].moving["means"])  # merged
    fresh = chain_states(sc.coarse, fine, sc.layers[id(sc.coarse)], sc.layers[id(fine)], win,
                         moved, sc.span(win), fine.config)
    np.testing.assert_array_equal(sc.chained(win, moved).states, fresh)


def test_candidate_joints_lie_on_the_part_box_edges_in_the_object_frame():
    """A body turned 30 degrees about z: the candidates' axes are its footprint's sides and
    the vertical, the hinges on the 12 edges of the part's box; the box is that of the
    largest piece mostly labelled moving, not stretched by a mislabelled piece."""
    from arthoi.stage1.appearance import candidate_joints, part_box_points

    rng = np.random.default_rng(0)
    a = np.radians(30)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    body = rng.uniform([-0.4, -0.3, 0], [0.4, 0.3, 1.0], (2000, 3)) @ Rz.T
    door = rng.uniform([-0.3, 0.3, 0.1], [0.3, 0.32, 0.9], (500, 3)) @ Rz.T
    stray = rng.uniform([0.35, -0.3, 0.0], [0.4, 0.3, 1.0], (50, 3)) @ Rz.T
    means = np.concatenate([body, door, stray])
    labels = np.r_[np.zeros(2000, bool), np.ones(550, bool)]
    pieces = np.r_[np.zeros(2000, int), np.ones(500, int), np.full(50, 2)]
    box = part_box_points(means, labels, pieces)
    assert len(box) == 500
    assert len(part_box_points(means, labels, None)) == 550
    cands = candidate_joints(means, box, T=4)
    assert [j.type for j in cands].count("revolute") == 12 and len(cands) == 15
    sides = np.stack([Rz[:, 0], Rz[:, 1], [0, 0, 1.0]])
    local = door @ Rz  # the door in the body's own frame
    lo, hi = local.min(0), local.max(0)
    for j in cands:
        assert np.isclose(np.abs(sides @ j.axis).max(), 1.0, atol=1e-4)
        assert np.all(j.states == 0) and j.poses.shape == (4, 4, 4)
    # The hinge along the vertical at the door's (x min, y max) edge is among them.
    want = Rz @ np.array([lo[0], hi[1], 0.0])
    d = [np.linalg.norm((j.pivot - want)[:2]) for j in cands
         if j.type == "revolute" and abs(j.axis[2]) > 0.99]
    assert min(d) < 0.01


def test_belonging_takes_the_handle_and_the_hidden_box_not_the_body():
    """A drawer front with a handle, a box behind it (hidden) and a carcass: the handle and
    the box belong to the front; the carcass panels and the other front do not."""
    from arthoi.stage1.part_search import Pieces, belonging

    # pieces: 0 carcass side, 1 carcass top, 2 front, 3 handle, 4 box (hidden), 5 other front
    gaps = np.full((6, 6), 0.3)
    np.fill_diagonal(gaps, 0.0)
    for a, b, d in [(0, 1, 0.0), (2, 0, 0.0), (2, 1, 0.0), (3, 2, 0.0), (4, 2, 0.0),
                    (4, 0, 0.005), (5, 0, 0.0), (5, 2, 0.006)]:
        gaps[a, b] = gaps[b, a] = d
    sizes = np.array([4000, 2600, 1200, 60, 4300, 1200])
    pieces = Pieces(np.zeros(1, int), gaps, sizes)
    shown = np.array([True, True, True, True, False, True])
    np.testing.assert_array_equal(belonging(pieces, 2, shown, 5e-4),
                                  [False, False, True, True, True, False])
    # The box touching the carcass too is the carcass's (a shelf), not the front's.
    gaps[4, 0] = gaps[0, 4] = 0.0
    assert not belonging(pieces, 2, shown, 5e-4)[4]
    # Another front is no hypothesis's handle: shown and as large as the front.
    assert not belonging(pieces, 5, shown, 5e-4)[2]


def test_frame_change_reads_motion_not_the_person():
    """1 - local NCC against frame 0: zero on an unchanged frame, large where a textured
    patch moved, undefined under the person and on flat frame-0 pixels."""
    from arthoi.stage1.part_search import frame_change

    rng = np.random.default_rng(0)
    f0 = np.clip(rng.normal(128, 40, (40, 60, 3)), 0, 255).astype(np.uint8)
    f0[:, 50:] = 100  # flat
    f1 = f0.copy()
    f1[5:20, 5:20] = np.roll(f0[5:20, 5:20], 4, axis=1)
    frames = np.stack([f0, f0, f1])
    person = np.zeros((3, 40, 60), bool)
    person[2, 30:, :20] = True
    px = np.array([[10.0, 12.0], [35.0, 30.0], [10.0, 35.0], [55.0, 10.0]])
    ch = frame_change(frames, person, px, person_margin_px=1)
    np.testing.assert_allclose(ch[1, :3], 0.0, atol=1e-3)
    assert ch[2, 0] > 0.5 and abs(ch[2, 1]) < 1e-3
    assert np.isnan(ch[2, 2]) and np.isnan(ch[:, 3]).all()


def test_part_search_finds_the_door_and_its_hinge_from_the_frames():
    """No track: among the mesh's pieces (the door, a static panel beside it, a carcass) the
    frames show the door turning on its left edge; a static clip shows no part moving."""
    import dataclasses

    import trimesh

    from arthoi.perception.object_view import render_object
    from arthoi.stage1.part_search import search_part

    g, labels, cam, poses, _, _ = _opaque_door_clip(T=6)
    n = int(labels.sum())
    # A static panel beside the door, with its own texture.
    panel = g.means[:n] + np.array([0.55, 0.0, 0.0], np.float32)
    g = dataclasses.replace(
        g, means=np.concatenate([g.means, panel]),
        quats=np.concatenate([g.quats, g.quats[:n]]),
        log_scales=np.concatenate([g.log_scales, g.log_scales[:n]]),
        opacity_logits=np.concatenate([g.opacity_logits, g.opacity_logits[:n]]),
        sh_dc=np.concatenate([g.sh_dc, g.sh_dc[:n][::-1]]))
    labels = np.r_[labels, np.zeros(n, bool)]
    frames, _ = _render_clip(g, labels, cam, poses)
    door = trimesh.creation.box([0.5, 0.01, 0.7])
    door.apply_translation([0.0, 0.0, 0.6])
    side = door.copy()
    side.apply_translation([0.55, 0.0, 0.0])
    body = trimesh.creation.box([0.6, 0.48, 0.2])
    body.apply_translation([0.0, -0.26, 0.1])
    mesh = trimesh.util.concatenate([door, side, body])
    view = render_object(g, cam)
    c = Stage1Config(appearance_frames=3)
    none = np.zeros(frames.shape[:3], bool)
    found = search_part(g, mesh, cam, frames, none, view.alpha[0], view.depth[0], c)
    assert found is not None
    got, joint, moved, ev = found
    np.testing.assert_array_equal(got, labels)
    assert ev["explained"] >= c.appearance_min_explained
    assert ev["runner_up_explained"] < 0.5 * ev["explained"]
    assert joint.type == "revolute" and abs(joint.axis[2]) > 0.999
    assert np.linalg.norm(joint.pivot[:2] - [-0.25, 0.0]) < 0.01
    truth = np.radians(np.linspace(0, 60, len(poses)))
    sign = np.sign(joint.axis[2])
    assert np.abs(np.degrees(sign * joint.states - truth)).max() < 4.0
    assert moved[1:].all()
    still = np.repeat(frames[:1], len(frames), 0)
    c = dataclasses.replace(c, search_parts=1)
    found = search_part(g, mesh, cam, still, none, view.alpha[0], view.depth[0], c)
    assert found is None or found[3]["explained"] < c.appearance_min_explained


def test_mesh_parts_glue_a_screen_to_its_lid_not_the_lid_to_its_base():
    """A screen lying on its lid is one rigid unit with it; the lid meets the base along an
    edge only and stays a unit of its own. Gaussians go to their nearest piece's unit."""
    import trimesh

    from arthoi.stage1.part_search import mesh_parts

    base = trimesh.creation.box([0.34, 0.22, 0.02])
    base.apply_translation([0, 0, 0.01])
    lid = trimesh.creation.box([0.34, 0.01, 0.21])
    lid.apply_translation([0, 0.115, 0.125])  # stands on the base's back edge
    screen = trimesh.creation.box([0.30, 0.002, 0.17])
    screen.apply_translation([0, 0.109, 0.125])  # on the lid's front face
    mesh = trimesh.util.concatenate([base, lid, screen])
    means = np.array([[0, 0, 0.02], [0, 0.12, 0.15], [0, 0.108, 0.12]])
    parts = mesh_parts(means, mesh, 5e-4, 0.15)
    assert len(parts.sizes) == 2
    assert parts.of[1] == parts.of[2] != parts.of[0]
    assert parts.gaps[0, 1] < 1e-3


def test_track_fit_recovers_a_slide_from_a_few_tracks():
    """Four points of a drawer sliding 0.2 m: the slide along its axis reprojects their
    tracks to noise and recovers the travel per frame; a hinge does not; frames where no
    track moved have no state."""
    from arthoi.stage1.part_search import track_fit

    g, labels, cam, x, px, poses, s = _door_tracks("prismatic", T=8)
    x, px = x[:4], px[:, :4]
    vis = np.ones(px.shape[:2], bool)
    vis[3] = False
    slide = Joint("prismatic", np.array([0, 1.0, 0]), np.zeros(3), np.zeros(8),
                  np.repeat(np.eye(4)[None], 8, 0))
    hinge = Joint("revolute", np.array([0, 0, 1.0]), np.array([-0.25, 0, 0]), np.zeros(8),
                  np.repeat(np.eye(4)[None], 8, 0))
    f = track_fit(slide, cam, x, px, vis, 0.5)
    assert f.error_px < 0.5 and f.static_px > 2.0
    ok = np.isfinite(f.states)
    assert not ok[0] and not ok[3] and ok[-3:].all()
    np.testing.assert_allclose(f.states[ok], s[ok], atol=0.01)
    assert track_fit(hinge, cam, x, px, vis, np.radians(120)).error_px > 2 * f.error_px


def test_split_tracks_answer_only_where_the_frames_agree():
    """Eight tracks on a hinged door and eight on a static panel that jumped at once (a
    tracker slip under the arm), which a slide of the panel fits better than the hinge fits
    the door: split, the tracks alone say nothing; they answer with the door's hinge when
    the appearance ranks that unit and hinge first, and not when it ranks another hinge of
    the door or another joint of the panel first. Most tracks on one unit answer alone."""
    from arthoi.stage1.part_search import track_answer, track_fit

    g, labels, cam, x, px, poses, s = _door_tracks("revolute", T=12)
    door_x, door_px = x[:8], px[:, :8]
    panel_x = np.stack([np.full(8, 0.28), np.linspace(-0.4, -0.1, 8), np.full(8, 0.2)], 1)
    panel_px = np.repeat(cam.project(panel_x)[0][None], 12, 0)
    panel_px[5:] = cam.project(panel_x + np.array([0.1, 0, 0]))[0]
    vis = np.ones((12, 8), bool)
    true = Joint("revolute", np.array([0, 0, 1.0]), np.array([-0.25, 0, 0]), np.zeros(12),
                 np.repeat(np.eye(4)[None], 12, 0))
    other = Joint("revolute", np.array([0, 0, 1.0]), np.array([0.25, 0, 0]), np.zeros(12),
                  np.repeat(np.eye(4)[None], 12, 0))
    slide = Joint("prismatic", np.array([1.0, 0, 0]), np.zeros(3), np.zeros(12),
                  np.repeat(np.eye(4)[None], 12, 0))
    fits = []
    for j in (true, other):
        f = track_fit(j, cam, door_x, door_px, vis, np.radians(120))
        fits.append((f.error_px, f, j, 1))
    f = track_fit(slide, cam, panel_x, panel_px, vis, 0.5)
    fits.append((f.error_px, f, slide, 2))
    assert fits[2][0] < fits[0][0] < 1.0 < fits[1][0]
    c = Stage1Config()
    held = np.array([10, 8, 8])  # the body holds ten more
    assert track_answer(fits, held, 26, 2, other, c)[1] is None  # the panel, but no slide
    assert track_answer(fits, held, 26, 2, slide, c)[1] == "tracks and appearance"
    best, by = track_answer(fits, held, 26, 1, true, c)
    assert by == "tracks and appearance" and best[2] is true
    ok = np.isfinite(best[1].states)
    np.testing.assert_allclose(best[1].states[ok], s[ok], atol=np.radians(2))
    assert track_answer(fits, held, 26, 1, other, c)[1] is None
    best, by = track_answer(fits[:2], np.array([0, 8, 1]), 9, 2, slide, c)
    assert by == "tracks" and best[2] is true


# ---------------------------------------------------------------------------------------------
# Step 12: the states kept where the moving part does not pass into the static part.


def _box_mesh(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo,
                                transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _surface(mesh, n=3000):
    import trimesh

    return trimesh.sample.sample_surface(mesh, n, seed=0)[0]


def test_free_range_stops_a_lid_where_it_lies_on_its_base():
    """A lid upright on a hinge along x at the origin closes by +90 deg onto a base whose top
    is 2 mm below the hinge: beyond 90 deg its far end passes into the base (3 mm deeper
    within a degree and a half), so the bound is just past 90 deg; opening the other way is
    free."""
    from arthoi.config import Stage1Config
    from arthoi.stage1.joint import Joint
    from arthoi.stage1.limits import free_range

    base = _box_mesh([-0.15, -0.25, -0.022], [0.15, 0.0, -0.002])
    lid = _box_mesh([-0.15, 0.0, 0.0], [0.15, 0.01, 0.2])
    pts = _surface(lid)
    pts = pts[np.hypot(pts[:, 1], pts[:, 2]) > 0.1]  # the outer half, as bound_states keeps
    c = Stage1Config()
    states = np.deg2rad(np.array([0.0, 30.0, 80.0, 100.0, 120.0]))
    j = Joint("revolute", np.array([1.0, 0.0, 0.0]), np.zeros(3), states, None)
    (lo, hi), ev = free_range(base, pts, j, c)
    assert np.isinf(lo) and ev["rest_buried_share"] == 0.0
    assert 90.0 <= np.rad2deg(hi) <= 93.0
    # The other way (opening beyond upright) the lid never meets the base.
    j2 = Joint("revolute", np.array([-1.0, 0.0, 0.0]), np.zeros(3), states, None)
    assert free_range(base, pts, j2, c)[0] == (-np.inf, np.inf)


def test_bound_states_clamps_a_slide_at_the_wall_and_needs_a_mesh():
    """A block 1 cm in front of a wall slides back 3 cm and forward 5 cm: the states past the
    wall (plus the 3 mm margin) are set to the bound, the others kept; without a mesh, or
    with ``state_bound`` off, nothing changes."""
    import trimesh

    from arthoi.config import Stage1Config
    from arthoi.stage1.joint import Joint, with_states
    from arthoi.stage1.limits import bound_states

    wall = _box_mesh([-0.2, -0.05, 0.0], [0.2, -0.01, 0.3])
    block = _box_mesh([-0.1, 0.0, 0.05], [0.1, 0.1, 0.25])
    mesh = trimesh.util.concatenate([wall, block])
    means = np.concatenate([_surface(wall), _surface(block)])
    labels = np.arange(len(means)) >= 3000
    s = np.array([0.0, -0.005, -0.012, -0.02, -0.03, 0.02, 0.05])
    j = with_states(Joint("prismatic", np.array([0.0, 1.0, 0.0]), np.zeros(3), s,
                          np.repeat(np.eye(4)[None], len(s), 0)), s)
    c = Stage1Config()
    out, ev = bound_states(j, mesh, means, labels, c)
    lo = ev["range"][0]
    assert -0.0135 <= lo <= -0.0125 and ev["range"][1] is None
    np.testing.assert_allclose(out.states, np.maximum(s, lo))
    assert ev["frames_changed"] == 2
    np.testing.assert_allclose(out.poses[3][:3, 3], [0.0, lo, 0.0], atol=1e-12)
    assert bound_states(j, None, means, labels, c)[0] is j
    c.state_bound = False
    assert bound_states(j, mesh, means, labels, c)[1] == {"applied": False}
