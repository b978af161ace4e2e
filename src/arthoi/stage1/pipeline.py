"""Stage I end to end (SPEC §3.2): from the observations to the articulation.

:func:`reconstruct_object` is a pure function of the scene's inputs (Gaussians, mesh, camera)
and the :class:`~arthoi.perception.observe.Observations`; it never reads ``gt/``.

1. tracks on the object split into dynamic / static (tau_f); too few dynamic ones: no motion;
2. dense part masks M^d(t) prompted by them;
3. the dynamic tracks lifted to 3D with frame 0's rendered depth; a first, render-free
   per-frame motion from them;
4. per-Gaussian labels voted from the masks over frame 0 and the moved frames (visibility-
   aware), made consistent over the mesh's rigid pieces;
5. the quasi-static binding pairs; the per-frame motion with every loss;
6. the joint chosen from the per-frame motion, then re-optimised in its own parameters;
7. the joint checked against the frames' appearance (``stage1.appearance``): a hinge on an
   edge of the part's box or a slide along one of its axes that explains the video clearly
   better replaces it;
8. each frame's state searched along the joint kept;
9. the mesh's rigid units relabelled moving or static as the frames prefer at the joint's
   states (``stage1.part_search.relabel_pieces``);
10. when the tracks cannot find the moving part (steps 1 and 4 refuse), the frames'
   appearance is searched for it over the mesh's rigid units (``stage1.part_search``);
11. the states kept where the moving part does not pass into the static part
   (``stage1.limits``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from arthoi.config import Config
from arthoi.errors import ArthoiError
from arthoi.runtime import torch_threads
from arthoi.scene.format import Scene
from arthoi.stage1.joint import (ArticulationError, Joint, refine_joint, search_states,
                                 select_joint, track_error_px, track_states)
from arthoi.stage1.labels import (LabelVotes, binding_pairs, group_by_components,
                                  track_hypothesis_votes, vote_labels)
from arthoi.stage1.limits import bound_states
from arthoi.stage1.motion import (FrameMotion, keep_tracks, prepare, solve_frames,
                                  track_residuals)
from arthoi.stage1.segment import (classify_tracks, hide_behind_person, moved_frames,
                                   part_masks, part_prompts, part_regions, whole_object_moves)

log = logging.getLogger(__name__)


@dataclass
class Stage1Result:
    """The recovered articulation (world frame).

    Attributes:
        labels: [N] bool per object Gaussian, True = moving part.
        label_confidence: [N] share of the winning votes (0.5 where propagated).
        joint: the articulation (type, axis, pivot, states [T], poses [T, 4, 4]).
        frame_motion: the per-frame motion before the joint fit (step 5).
        evidence: the joint-type evidence (residuals, rotation, travel, reason).
        stats: counts (tracks, pairs, observed Gaussians) and final loss terms.
        timings: seconds per step.
        human_offsets: [T, 3] world offsets of the initial body, single-stage baseline only.
        first_poses: [T, 4, 4] the first, label-free motion from the tracks (step 3).
    """

    labels: np.ndarray
    label_confidence: np.ndarray
    joint: Joint
    frame_motion: FrameMotion
    evidence: dict
    stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    human_offsets: np.ndarray | None = None
    first_poses: np.ndarray | None = None


def surface_depth(g, camera, px: np.ndarray, min_opacity: float = 0.3, reach: float = 2.0,
                  pose_labels: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Camera depth [M] of the first Gaussian surface along the rays of pixels px [M, 2]
    (inf where none), and the index [M] of the Gaussian hit (-1 where none).

    Each ray is intersected with the plane of every flat Gaussian near it (normal = its
    thinnest axis) and the nearest hit within ``reach`` sigmas of its centre is kept. Unlike
    the rendered expected depth, this does not lean toward the camera where a surface is seen
    at a grazing angle. ``pose_labels`` = (P [4, 4], labels [N] bool) moves the labelled
    Gaussians by P first (the object at a later frame).
    """
    from scipy.spatial.transform import Rotation

    Tcw = camera.T_cw
    means = np.asarray(g.means, np.float64)
    q = g.quats / np.linalg.norm(g.quats, axis=1, keepdims=True)
    R = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1)).as_matrix()
    if pose_labels is not None:
        P, lab = pose_labels
        means = means.copy()
        means[lab] = means[lab] @ P[:3, :3].T + P[:3, 3]
        R = R.copy()
        R[lab] = np.einsum("ij,njk->nik", P[:3, :3], R[lab])
    mc = means @ Tcw[:3, :3].T + Tcw[:3, 3]  # camera frame
    Rc = np.einsum("ij,njk->nik", Tcw[:3, :3], R)  # Gaussian axes in the camera frame
    sc = g.scales
    thin = np.argmin(sc, 1)
    normal = Rc[np.arange(len(sc)), :, thin]
    ok_g = g.opacities >= min_opacity
    rays = np.linalg.solve(camera.K, np.concatenate([px, np.ones((len(px), 1))], 1).T).T
    out = np.full(len(px), np.inf)
    hit_id = np.full(len(px), -1, np.int64)
    big = sc.max(1)
    for i, r in enumerate(rays):
        rn = r / np.linalg.norm(r)
        along = mc @ rn
        perp = np.linalg.norm(mc - along[:, None] * rn, axis=1)
        cand = np.nonzero(ok_g & (perp < reach * big) & (along > 0))[0]
        if len(cand) == 0:
            continue
        n = normal[cand]
        den = n @ r
        good = np.abs(den) > 1e-6
        z = np.where(good, (n * mc[cand]).sum(1) / np.where(good, den, 1.0), np.inf)
        hit = z[:, None] * r - mc[cand]
        local = np.einsum("nij,ni->nj", Rc[cand], hit) / sc[cand]
        inside = good & (z > 0) & ((local ** 2).sum(1) <= reach ** 2)
        if inside.any():
            k = np.argmin(np.where(inside, z, np.inf))
            out[i], hit_id[i] = z[k], cand[k]
    return out, hit_id


def _backproject(camera, px: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points [M, 3] at camera depths z [M] of pixels px [M, 2]."""
    ray = np.linalg.solve(camera.K, np.concatenate([px, np.ones((len(px), 1))], 1).T).T
    Twc = camera.T_wc
    return (ray * z[:, None]) @ Twc[:3, :3].T + Twc[:3, 3]


def later_part_tracks(tracks, g, camera, labels: np.ndarray, poses: np.ndarray,
                      exclude: np.ndarray, config) -> tuple[np.ndarray, np.ndarray]:
    """Tracks seeded after frame 0 that land on the moving part, as frame-0 points.

    A track seeded at frame s is lifted onto the object's surface at s (the part moved by
    P(s)); when the Gaussian it hits is a moving one, its point in the initial state is
    P(s)^-1 X. It is kept when the motion explains it: moved by P(t), it reprojects within
    ``later_track_max_px`` (median) of its tracked pixels. Returns (ids [K], points [K, 3]).
    """
    from arthoi.geometry import invert_se3

    cand = np.nonzero((tracks.query_frame > 0)
                      & (tracks.visible.sum(0) >= config.min_visible_frames))[0]
    cand = np.setdiff1d(cand, exclude)
    ids, pts = [], []
    for s in np.unique(tracks.query_frame[cand]):
        sel = cand[tracks.query_frame[cand] == s]
        sel = sel[tracks.visible[s, sel]]
        if len(sel) == 0:
            continue
        z, hit = surface_depth(g, camera, tracks.xy[s, sel].astype(np.float64),
                               pose_labels=(poses[s], labels))
        on = np.isfinite(z) & (hit >= 0)
        on[on] &= labels[hit[on]]
        if not on.any():
            continue
        X = _backproject(camera, tracks.xy[s, sel[on]].astype(np.float64), z[on])
        Pinv = invert_se3(poses[s])
        x0 = X @ Pinv[:3, :3].T + Pinv[:3, 3]
        moved = np.einsum("tij,nj->tni", poses[:, :3, :3], x0) + poses[:, None, :3, 3]
        uv, _ = camera.project(moved)
        err = np.linalg.norm(uv - tracks.xy[:, sel[on]], axis=-1)
        vis = tracks.visible[:, sel[on]]
        med = np.array([np.median(e[v]) if v.any() else np.inf for e, v in zip(err.T, vis.T)])
        keep = med <= config.later_track_max_px
        ids.append(sel[on][keep])
        pts.append(x0[keep])
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(ids), np.concatenate(pts)


def _share_on_labels(means: np.ndarray, labels: np.ndarray, points: np.ndarray) -> float:
    """Fraction of points [M, 3] whose nearest Gaussian (means [N, 3]) is labelled moving
    (0 without points or labels)."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or not labels.any():
        return 0.0
    _, nn = cKDTree(means).query(points, k=1)
    return float(labels[nn].mean())


def lift_tracks(ids: np.ndarray, tracks, g, camera,
                alpha0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [M, 3] of the frame-0 tracks ``ids`` on the Gaussians' surface, and the
    [M] bool of those with a surface inside the silhouette."""
    px = tracks.xy[0, ids].astype(np.float64)
    H, W = alpha0.shape
    c = np.clip(np.round(px).astype(int), 0, [W - 1, H - 1])
    z, _ = surface_depth(g, camera, px)
    ok = np.isfinite(z) & (alpha0[c[:, 1], c[:, 0]] > 0.9)
    X = _backproject(camera, px, np.where(ok, z, 1.0))
    return X, ok


def _load_mesh(scene: Scene):
    if scene.object_mesh is None:
        return None
    import trimesh

    return trimesh.load(scene.object_mesh, force="mesh")


def _check_appearance(g, labels, mesh, scene: Scene, obs, moved, joint, data, c):
    """docs/stage1.md step 9 (``stage1.appearance``): the joint the frames' appearance
    prefers among the fitted one and the part's box-edge hinges and box-axis slides (a
    replacement with its states chained over the frames). Returns (joint, evidence, the
    check's full-scale view, which step 10 reuses)."""
    from arthoi.stage1.appearance import appearance_data, check_joint, part_box_points
    from arthoi.stage1.labels import piece_ids

    def track_errors(alt):
        if not len(data.track_x):
            return None
        half = np.deg2rad(10.0) if alt.type == "revolute" else 0.05
        return (track_error_px(data, joint), track_error_px(data, track_states(data, alt, half)))

    views = [appearance_data(g, labels, scene.camera, obs.frames, obs.human_masks,
                             obs.object_mask, moved, c, scale) for scale in (0.5, 1.0)]
    box = part_box_points(g.means, labels, piece_ids(g.means, mesh))
    alt, evidence = check_joint(*views, joint, moved, g.means, box, track_errors)
    if alt is None:
        return joint, evidence, views[1]
    evidence["replaced_joint"] = {"type": joint.type, "axis": joint.axis.tolist(),
                                  "pivot": joint.pivot.tolist(),
                                  "states": joint.states.tolist()}
    return alt, evidence, views[1]


def _from_appearance(scene: Scene, obs, g, mesh, c, timings: dict, refusal: str,
                     stats: dict, tracks=None) -> Stage1Result:
    """docs/stage1.md step 11 (``stage1.part_search``): the tracks cannot find the moving
    part (``refusal`` says why); the frames' appearance may, helped by the few ``tracks``
    that moved ((points [M, 3], pixels [T, M, 2], visible [T, M]) or None). Raises
    ArticulationError with ``refusal`` and what the appearance showed when it does not."""
    from arthoi.stage1.part_search import search_part

    if not c.appearance_search:
        raise ArticulationError(refusal)
    t0 = time.perf_counter()
    found = search_part(g, mesh, scene.camera, obs.frames, obs.human_masks, obs.object_alpha,
                        obs.object_depth, c, tracks)
    timings["appearance_search"] = time.perf_counter() - t0
    if found is None:
        raise ArticulationError(f"{refusal}; the frames' appearance gives no part to try "
                                "(no mesh in pieces, or no change from frame 0)")
    labels, joint, moved, ev = found
    if ev["accepted_by"] is None:
        tr = ev.get("tracks")
        raise ArticulationError(
            f"{refusal}; nor does the frames' appearance show a part moving (the best of "
            f"{len(ev['hypotheses'])} mesh parts explains {ev['explained']:.3f} of the change, "
            f"at least {c.appearance_min_explained} needed"
            + ("" if not tr else f"; the few moving tracks fit a joint of a part within "
                                 f"{tr['error_px']:.2f} px, at most {c.search_track_px} "
                                 f"needed") + ")")
    reason = refusal.split(": ", 1)[-1]
    joint, bound = bound_states(joint, mesh, g.means, labels, c)
    evidence = {"type": joint.type, "whole_object_moves": False, "appearance_search": ev,
                "max_rotation_deg": float(np.degrees(np.abs(joint.states).max()))
                if joint.type == "revolute" else 0.0,
                "max_travel_m": float(np.abs(joint.states).max())
                if joint.type == "prismatic" else 0.0,
                "reason": f"the tracks could not find the moving part ({reason}); "
                          + (f"in the frames' appearance a {joint.type} joint of a mesh part "
                             f"explains {ev['explained']:.3f} of the change from frame 0"
                             if ev["accepted_by"] == "appearance" else
                             f"a {joint.type} joint of the mesh part "
                             + ("holding the few moving tracks"
                                if ev["accepted_by"] == "tracks" else
                                f"the frames' appearance ranks first (explaining "
                                f"{ev['explained']:.3f} of the change)")
                             + f" reprojects its moving tracks within "
                             f"{ev['tracks']['error_px']:.2f} px")}
    evidence["state_bound"] = bound
    T = len(obs.frames)
    motion = FrameMotion(np.zeros((T, 6)), joint.poses, [])
    stats = {**stats, "moving_gaussians": int(labels.sum()), "gaussians": len(g),
             "moved_frames": int(moved.sum())}
    log.info("stage I: %s from the appearance (%.1f s)", joint.type,
             timings["appearance_search"])
    return Stage1Result(labels, np.full(len(g), 0.5), joint, motion, evidence, stats, timings)


def reconstruct_object(scene: Scene, obs, config: Config | None = None) -> Stage1Result:
    """Run Stage I on a scene's observations (see the module docstring).

    Raises:
        ArticulationError: the video shows no motion of the object, or no single joint
            explains it (the message gives the evidence).
    """
    cfg = config or Config()
    cfg.stage1.validate()
    with torch_threads(cfg.stage1.num_threads):
        return _reconstruct(scene, obs, cfg)


def _reconstruct(scene: Scene, obs, cfg: Config) -> Stage1Result:
    from arthoi.perception.object_view import render_object
    from arthoi.scene.gaussians import read_gaussians_ply

    c = cfg.stage1
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    g = read_gaussians_ply(scene.object_gaussians)
    cam = scene.camera
    hm = obs.human_masks
    tracks = hide_behind_person(obs.tracks, hm, c.person_margin_px)
    classes = classify_tracks(tracks, obs.object_mask, hm[0], c)
    n_dyn, n_obj = int(classes.dynamic.sum()), len(classes.object_ids)
    if n_dyn < c.min_dynamic_tracks:
        biggest = float(classes.displacement.max()) if n_obj else 0.0
        moving = None
        if n_dyn:
            x, ok = lift_tracks(classes.dynamic_ids, tracks, g, cam, obs.object_alpha)
            ids = classes.dynamic_ids[ok]
            moving = (x[ok], tracks.xy[:, ids], tracks.visible[:, ids])
        return _from_appearance(
            scene, obs, g, _load_mesh(scene), c, timings,
            f"{scene.video}: the video shows no motion of the object: {n_dyn} of {n_obj} "
            f"object tracks moved more than tau_f = {classes.threshold_px:.1f} px (largest "
            f"displacement {biggest:.1f} px; at least {c.min_dynamic_tracks} needed)",
            {"object_tracks": n_obj, "dynamic_tracks": n_dyn}, moving)
    whole = whole_object_moves(tracks, classes, obs.object_mask, c)
    moved = moved_frames(tracks, classes, c)
    lap("classify")

    pm = part_masks(obs.frames, tracks, classes, obs.object_mask, hm, cfg.masks)
    pos, _ = part_prompts(tracks, classes)
    H, W = obs.object_mask.shape
    regions = part_regions(obs.object_mask, pos, max(4, int(round(0.03 * max(H, W)))))
    lap("part_masks")

    obj_x, obj_ok = lift_tracks(classes.object_ids, tracks, g, cam, obs.object_alpha)
    ok = obj_ok[classes.dynamic]
    dyn = classes.dynamic_ids[ok]
    track_x = obj_x[classes.dynamic][ok]
    track_px, track_vis = tracks.xy[:, dyn], tracks.visible[:, dyn]
    mesh = _load_mesh(scene)

    def labels_from(votes: LabelVotes) -> np.ndarray:
        if whole:
            return np.ones(len(g), bool)
        return group_by_components(g.means, votes, mesh, min_share=c.piece_min_share,
                                   min_observed=c.piece_min_observed)

    depth0 = render_object(g, cam, scale_factor=c.depth_scale_factor).depth[0]
    votes = vote_labels(g.means, cam, pm, hm, depth0, config=c)
    labels = labels_from(votes)
    # A first motion from the tracks alone (their own centre), fitted with a joint: it needs
    # no labels, and the labels are then voted with it.
    no_pairs = np.zeros((0, 2), np.int64)
    data = prepare(g, labels, cam, obs.frames, pm, hm, regions, track_x, track_px, track_vis,
                   no_pairs, c, centre=track_x.mean(0) if len(track_x) else None)
    first = solve_frames(data, with_render=False) if c.use_tracking else None
    n_outliers = 0
    if first is not None:
        # A "dynamic" track the part's motion does not explain moved for another reason (the
        # door swung over a static point, the arm dragged its window): refit without them.
        res = track_residuals(data, first.poses)
        keep = ~(res > c.later_track_max_px)
        if not keep.all() and keep.sum() >= 3:
            track_x, track_px, track_vis = track_x[keep], track_px[:, keep], track_vis[:, keep]
            data = keep_tracks(data, keep)
            first = solve_frames(data, with_render=False)
        n_outliers = int((~keep).sum())
    first_poses = None
    if first is not None:
        first_poses = first.poses
        if not whole and len(track_x) >= 3:
            try:
                first_poses = select_joint(data, first.poses, track_x, False, moved, c)[0].poses
            except ArticulationError:
                pass  # judged again on the final per-frame motion
    lap("first_motion")

    if first_poses is not None and moved.any() and not whole:
        ids = np.nonzero(moved)[0]
        frames = ids[np.linspace(0, len(ids) - 1, min(c.vote_frames, len(ids))).round()
                     .astype(int)]
        frames = np.unique(frames)
        oid = classes.object_ids[obj_ok]
        flow = track_hypothesis_votes(g.means, cam, depth0, obj_x[obj_ok], tracks.xy[:, oid],
                                      tracks.visible[:, oid], first_poses,
                                      classes.dynamic[obj_ok], c)
        labels = labels_from(vote_labels(g.means, cam, pm, hm, depth0, config=c, extra=flow))
        # The moved frames' visibility depends on the labels: vote, re-render, vote again.
        for _ in range(c.vote_rounds):
            depths = render_object(g, cam, labels, first_poses[frames],
                                   scale_factor=c.depth_scale_factor).depth
            votes = vote_labels(g.means, cam, pm, hm, depth0, frames, first_poses, depths, c,
                                extra=flow)
            labels = labels_from(votes)
    lap("labels")

    # The tracks that move must be on the part the labels say moves.
    on_part = _share_on_labels(g.means, labels, track_x) if len(track_x) else float(labels.any())
    if not labels.any() or on_part < c.min_tracks_on_part:
        return _from_appearance(
            scene, obs, g, mesh, c, timings,
            f"{scene.video}: {n_dyn} object tracks move, but the Gaussians attributed to the "
            f"moving part ({int(labels.sum())}) hold {on_part:.0%} of them (at least "
            f"{c.min_tracks_on_part:.0%} needed): the tracks' motion and the part masks "
            f"disagree", {"object_tracks": n_obj, "dynamic_tracks": n_dyn},
            (track_x, track_px, track_vis))
    n_later = 0
    if first_poses is not None and c.later_tracks:
        later, later_x = later_part_tracks(tracks, g, cam, labels, first_poses, dyn, c)
        n_later = len(later)
        track_x = np.concatenate([track_x, later_x])
        track_px = np.concatenate([track_px, tracks.xy[:, later]], 1)
        track_vis = np.concatenate([track_vis, tracks.visible[:, later]], 1)

    pairs = no_pairs
    if c.use_binding and not whole:
        disp = classes.displacement[classes.dynamic]
        hinge = tracks.xy[0, classes.dynamic_ids[disp <= np.quantile(
            disp, c.quasi_static_quantile)]]
        pairs = binding_pairs(g.means, labels, cam, depth0, hinge, c.quasi_static_radius_px,
                              first_poses, c)
    prompted = np.array([len(p) >= 3 for p in pos])
    data = prepare(g, labels, cam, obs.frames, pm, hm, regions, track_x, track_px, track_vis,
                   pairs, c, mask_frames=prompted)
    coupling = None
    if c.joint_optimisation:
        from arthoi.stage1.joint_opt import HumanCoupling

        if obs.motion is None:
            raise ArthoiError(f"{scene.video}: stage1.joint_optimisation optimises the object "
                              "and the person together, but the video has no person")
        coupling = HumanCoupling.build(data, obs.motion, pm)
    motion = solve_frames(data, with_render=True, render_frames=moved, coupling=coupling,
                          init=first_poses)
    lap("frame_motion")

    joint, evidence = select_joint(data, motion.poses, g.means[labels], whole, moved, c)
    joint = refine_joint(data, joint, moved, coupling, motion.coupled)
    lap("joint")
    if coupling is None:  # the single-stage baseline keeps its coupled states
        view = None
        if c.appearance_check and joint.type != "free" and moved.any():
            # Before the state search, which then runs once, on the joint kept: the check
            # searches the fitted joint's states on the frames itself.
            joint, evidence["appearance"], view = _check_appearance(
                g, labels, mesh, scene, obs, moved, joint, data, c)
            lap("appearance_check")
        joint = search_states(data, joint, moved)
        lap("state_search")
        if c.relabel_pieces and joint.type != "free" and moved.any():
            from arthoi.stage1.part_search import mesh_parts, relabel_pieces

            pieces = mesh_parts(g.means, mesh, c.search_touch_m, c.search_glue)
            if pieces is not None:
                labels, evidence["pieces"] = relabel_pieces(
                    g, pieces, labels, joint, moved, cam, obs.frames, hm, obs.object_mask, c,
                    view)
                lap("relabel_pieces")
        joint, evidence["state_bound"] = bound_states(joint, mesh, g.means, labels, c)
        lap("state_bound")
    stats = {"object_tracks": n_obj, "dynamic_tracks": n_dyn, "lifted_tracks": int(ok.sum()),
             "unexplained_tracks": n_outliers, "tracks_on_part": on_part,
             "later_tracks": n_later,
             "binding_pairs": int(len(data.pairs)), "moving_gaussians": int(labels.sum()),
             "gaussians": len(g), "observed_gaussians": int(votes.observed.sum()),
             "moved_frames": int(moved.sum()), "tau_f_px": classes.threshold_px,
             "part_mask_agreement": data.mask_iou0,
             "silhouette_frames": int(data.silhouette_frames.sum()),
             "final_terms": motion.terms[-1] if motion.terms else {}}
    log.info("stage I: %s, %s", joint.type, ", ".join(f"{k} {v:.1f} s"
                                                     for k, v in timings.items()))
    offsets = motion.coupled if coupling is not None else None
    return Stage1Result(labels, votes.confidence, joint, motion, evidence, stats, timings,
                        offsets, first_poses)


__all__ = ["ArticulationError", "Stage1Result", "lift_tracks", "reconstruct_object"]
