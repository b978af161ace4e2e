"""Stage I, steps 10 and 11 (docs/stage1.md): the mesh's rigid units relabelled by the
frames' appearance, and the moving part and its joint found from the appearance alone when
the tracks cannot say which part moves.

Few tracks reach a part that is small in the image, seen edge-on or hidden by the person
(the generated laptop_0 has 29 object tracks, microwave_1 44), and a part that moves a few
pixels stays under tau_f; the frames still show it. The object's mesh says what can move
together: its pieces. Each piece frame 0 shows well (``search_min_seen`` Gaussians on its
visible surface) is a hypothesis for the moving part, with the pieces that belong to it: a
piece frame 0 hardly shows, or much smaller than the hypothesis (a handle; a drawer's box
behind its front), that touches it (within ``search_touch_m``) and touches nothing else
(the body, the other pieces frame 0 shows well). Pieces are first glued into rigid units
where one lies on the other (a screen on its lid, a washing machine's glass in its ring),
and the unit the object stands on is never the part. Each hypothesis gets the hinges on its
box's edges and the slides along its box's axes (step 9's candidates); the hypothesis and
joint whose best states explain the frames most (step 9's masked local NCC) win, and the
units are relabelled by the frames (:func:`relabel_pieces`). The answer stands when it
explains enough, or when the few tracks that did move pick the unit and the joint.

Without tracks the moved frames come from the video too: the first frame whose object pixels
(off the person) differ from frame 0's by ``search_onset`` of the clip's largest difference
starts the motion; the frames before it give the background.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthoi.config import Stage1Config
from arthoi.stage1.appearance import (Scorer, appearance_data, candidate_evidence,
                                      candidate_joints, check_frames, frame_costs_at,
                                      relabelled, static_layer)
from arthoi.stage1.joint import Joint, _signed, with_states
from arthoi.stage1.labels import _depth_test, mesh_pieces, piece_ids


@dataclass
class Pieces:
    """The mesh's rigid units (:func:`mesh_parts`): ``of`` [N] each Gaussian's unit;
    ``gaps`` [P, P] metres between units' surfaces (0 on the diagonal); ``sizes`` [P]
    Gaussians per unit."""

    of: np.ndarray
    gaps: np.ndarray
    sizes: np.ndarray


def piece_contacts(mesh, face_piece: np.ndarray, touch_m: float, samples: int = 2000
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Between each two pieces: ``gaps`` [P, P] metres, the smallest distance between their
    surfaces, and ``contact`` [P, P], the larger of the two shares of a piece's surface
    within ``touch_m`` of the other's (exact distances to the triangles from ``samples``
    surface points and the vertices)."""
    import igl

    P = int(face_piece.max()) + 1
    subs = [mesh.submesh([np.nonzero(face_piece == k)[0]], append=True) for k in range(P)]
    pts = [m.sample(samples, seed=k) for k, m in enumerate(subs)]
    gaps, share = np.zeros((P, P)), np.zeros((P, P))
    for i in range(P):
        x = np.ascontiguousarray(np.concatenate([pts[i], subs[i].vertices]), np.float64)
        for j in range(P):
            if i != j:
                d, _, _ = igl.point_mesh_squared_distance(
                    x, np.ascontiguousarray(subs[j].vertices, np.float64),
                    np.ascontiguousarray(subs[j].faces, np.int64))
                d = np.sqrt(np.maximum(d, 0.0))
                gaps[i, j] = d.min()
                share[i, j] = float((d[:samples] <= touch_m).mean())
    return np.minimum(gaps, gaps.T), np.maximum(share, share.T)


def mesh_parts(means: np.ndarray, mesh, touch_m: float, glue: float) -> Pieces | None:
    """The rigid units of ``mesh``: its pieces, glued where one lies on the other over at
    least ``glue`` of its surface (a screen on its lid, a knob on its front; a door meets
    its carcass along an edge, a few percent), and each Gaussian of ``means`` [N, 3] (world,
    initial state) in its nearest piece's unit. None when the mesh is missing or in one
    piece."""
    from scipy.sparse.csgraph import connected_components

    face_piece = mesh_pieces(mesh)
    if face_piece is None:
        return None
    gaps, contact = piece_contacts(mesh, face_piece, touch_m)
    n, unit = connected_components(contact >= glue, directed=False)
    ugaps = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            if a != b:
                ugaps[a, b] = gaps[np.ix_(unit == a, unit == b)].min()
    of = unit[piece_ids(means, mesh)]
    return Pieces(of, ugaps, np.bincount(of, minlength=n))


def supporting_unit(means: np.ndarray, pieces: Pieces, band_m: float = 0.01) -> int:
    """The unit the object stands on: most Gaussians within ``band_m`` of the object's
    lowest point (world z up). It stays: a laptop's lid closing on its base is also the base
    turning under a lid held still, and only the table says which."""
    z = means[:, 2]
    low = z <= z.min() + band_m
    return int(np.argmax(np.bincount(pieces.of[low], minlength=len(pieces.sizes))))


def grow(gaps: np.ndarray, moving: np.ndarray, loose: np.ndarray, anchored: np.ndarray,
         touch_m: float) -> np.ndarray:
    """[P] bool: ``moving`` grown by the ``loose`` units that touch it (``gaps`` [P, P]
    within ``touch_m``, through others that join) and touch no ``anchored`` one."""
    moving = moving.copy()
    grew = True
    while grew:
        grew = False
        for p in np.nonzero(loose & ~moving)[0]:
            near_part = moving.any() and gaps[p, moving].min() <= touch_m
            near_body = anchored.any() and gaps[p, anchored].min() <= touch_m
            if near_part and not near_body:
                moving[p] = grew = True
    return moving


def belonging(pieces: Pieces, seed: int, shown: np.ndarray, touch_m: float,
              small: float = 0.25) -> np.ndarray:
    """[P] bool: the seed unit and the units that belong to it — each hardly shown
    (``shown`` [P] False) or under ``small`` of the seed's size, touching the set (within
    ``touch_m``, through others that belong) and touching no unit outside it that is shown
    and not small (the body)."""
    loose = (~shown) | (pieces.sizes <= small * pieces.sizes[seed])
    loose[seed] = False
    anchored = ~loose
    anchored[seed] = False
    moving = np.zeros(len(pieces.sizes), bool)
    moving[seed] = True
    return grow(pieces.gaps, moving, loose, anchored, touch_m)


def frame_change(frames: np.ndarray, human_masks: np.ndarray, pixels: np.ndarray,
                 window: int = 7, min_std: float = 3.0, person_margin_px: int = 3
                 ) -> np.ndarray:
    """[T, M] how much frame t differs from frame 0 at each pixel of ``pixels`` [M, 2]
    (x, y): 1 - local NCC of the grey images over window x window neighbourhoods; NaN where
    the person (grown by ``person_margin_px``) covers it in either frame or frame 0 has no
    texture there (local std under ``min_std`` grey levels)."""
    import cv2

    T, H, W = frames.shape[:3]
    k = np.ones((2 * person_margin_px + 1,) * 2, np.uint8)
    c = np.clip(np.round(pixels).astype(int), 0, [W - 1, H - 1])
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float32) for f in frames]
    box = lambda v: cv2.blur(v, (window, window))  # noqa: E731
    m0 = box(grey[0])
    v0 = np.maximum(box(grey[0] ** 2) - m0 ** 2, 0)
    person0 = cv2.dilate(human_masks[0].astype(np.uint8), k) > 0
    out = np.full((T, len(c)), np.nan)
    for t in range(T):
        mt = box(grey[t])
        vt = np.maximum(box(grey[t] ** 2) - mt ** 2, 0)
        ncc = (box(grey[0] * grey[t]) - m0 * mt) / np.sqrt(v0 * vt + 1e-2)
        bad = person0 | (cv2.dilate(human_masks[t].astype(np.uint8), k) > 0) \
            | (np.sqrt(v0) < min_std)
        d = np.where(bad, np.nan, 1.0 - ncc)
        out[t] = d[c[:, 1], c[:, 0]]
    return out


@dataclass
class TrackFit:
    """How a joint explains a few tracks: ``states`` [T] per frame the state that reprojects
    them best (NaN where no track has moved from its frame-0 pixel) and ``frame_error_px``
    [T] its mean error there (inf elsewhere), ``error_px`` the median reprojection error
    over those observations, ``static_px`` their median distance from the frame-0 pixel
    (what staying put would leave)."""

    states: np.ndarray
    frame_error_px: np.ndarray
    error_px: float
    static_px: float


def track_fit(joint: Joint, camera, points: np.ndarray, pixels: np.ndarray,
              visible: np.ndarray, span: float, min_shift_px: float = 2.0,
              steps: int = 241) -> TrackFit:
    """The states along ``joint`` (world frame) that best reproject the track points
    ``points`` [M, 3] (frame 0) onto their pixels [T, M, 2] where visible [T, M] and moved
    at least ``min_shift_px``: each such frame's best of ``steps`` states over +-``span``
    (mean error over its tracks)."""
    from arthoi.stage1.appearance import _matrices

    grid = np.linspace(-span, span, steps)
    P = _matrices(joint, grid).double().numpy()
    moved = np.einsum("kij,mj->kmi", P[:, :3, :3], points) + P[:, None, :3, 3]
    uv = camera.project(moved)[0]  # [K, M, 2]
    shift = np.linalg.norm(pixels - camera.project(points)[0][None], axis=-1)
    info = np.asarray(visible, bool) & (shift >= min_shift_px)
    info[0] = False
    states = np.full(len(pixels), np.nan)
    errs, static = [], []
    frame_err = np.full(len(pixels), np.inf)
    for t in np.nonzero(info.any(1))[0]:
        e = np.linalg.norm(uv[:, info[t]] - pixels[t, info[t]][None], axis=-1)
        k = int(e.mean(1).argmin())
        states[t], frame_err[t] = grid[k], float(e[k].mean())
        errs.append(e[k])
        static.append(shift[t, info[t]])
    if not errs:
        return TrackFit(states, frame_err, float("inf"), 0.0)
    return TrackFit(states, frame_err, float(np.median(np.concatenate(errs))),
                    float(np.median(np.concatenate(static))))


def track_answer(fits: list, held: np.ndarray, n_moving: int, top_unit: int,
                 top_joint: Joint | None, config: Stage1Config) -> tuple[tuple | None, str | None]:
    """Whether the few moving tracks pick the part and joint (:func:`search_part`).

    ``fits``: (median error px, :class:`TrackFit`, joint, unit) for each candidate joint of
    each unit holding tracks; ``held`` [P] the moving tracks on each unit, ``n_moving`` of
    them in all; ``top_unit`` and ``top_joint`` the unit and joint the appearance ranks
    first. A fit answers within ``search_track_px`` and ``search_track_ratio`` of what
    staying put leaves. The tracks alone answer when ``min_tracks_on_part`` of them lie on
    the unit; split (a static panel's tracks dragged by the door or the arm), only where
    they agree with the frames: the appearance's first joint is also the best fit on its
    unit. Returns (the fit that answers, or the best one to report, or None;
    "tracks", "tracks and appearance", or None)."""
    c = config
    fits = sorted(fits, key=lambda f: f[0])

    def fitting(f):
        return f[0] <= c.search_track_px and f[0] <= c.search_track_ratio * f[1].static_px

    alone = [f for f in fits if held[f[3]] >= c.min_tracks_on_part * n_moving]
    on_top = [f for f in fits if f[3] == top_unit]
    agreed = on_top[:1] if on_top and top_joint is not None and on_top[0][2] is top_joint \
        else []
    if alone and fitting(alone[0]):
        return alone[0], "tracks"
    if agreed and fitting(agreed[0]):
        return agreed[0], "tracks and appearance"
    return (alone[:1] or agreed or fits[:1] or [None])[0], None


def search_part(g, mesh, camera, frames: np.ndarray, human_masks: np.ndarray,
                object_alpha: np.ndarray, object_depth: np.ndarray, config: Stage1Config,
                tracks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> tuple[np.ndarray, Joint, np.ndarray, dict] | None:
    """Find the moving part and its joint from the frames' appearance (module docstring).

    Args:
        g: the object's Gaussians (initial state, world frame). mesh: its trimesh or None.
        frames: [T, H, W, 3] uint8. human_masks: [T, H, W] bool. object_alpha, object_depth:
            [H, W] the object rendered in frame 0 (alpha; expected depth, inf off it).
        tracks: the few tracks that did move (points [M, 3] world at frame 0, pixels
            [T, M, 2], visible [T, M]), or None. A unit holding ``search_min_tracks`` of them
            is tried first, and when the frames alone explain too little and it holds
            ``min_tracks_on_part`` of them (tracks on other units moved for another
            reason; with their say split, they say nothing alone), the candidate that
            reprojects them within ``search_track_px`` (and ``search_track_ratio`` of what
            staying put leaves) answers. Split, they answer where they agree with the
            frames: the unit and joint the appearance ranks first, when that joint fits the
            tracks on that unit best and within the same bounds. Either way its states come
            from the tracks on the frames where they moved and it explains them (mean error
            within ``search_track_px``), the appearance's chain through those elsewhere.
    Returns:
        (labels [N] bool, joint with its states on every frame, moved [T] bool, evidence),
        or None with no hypothesis to try. ``evidence["accepted_by"]`` is "appearance",
        "tracks", "tracks and appearance", or None where nothing explains enough (the
        caller refuses).
    """
    c = config
    pieces = mesh_parts(g.means, mesh, c.search_touch_m, c.search_glue)
    if pieces is None:
        return None
    P = len(pieces.sizes)
    uv, on, _ = _depth_test(camera, g.means, object_depth, c.visibility_tolerance_m)
    seen = np.bincount(pieces.of[on], minlength=P)
    shown = seen >= max(c.search_min_seen, 1)
    # Each sampled pixel of the object's frame-0 surface: its change from frame 0, for the
    # motion's onset and the hypotheses' order.
    vis = np.nonzero(on)[0]
    sample = vis[::max(len(vis) // 4000, 1)]
    change = frame_change(frames, human_masks, uv[sample])
    finite = np.isfinite(change)
    per_frame = np.where(finite.any(1), np.nansum(change, 1) / np.maximum(finite.sum(1), 1),
                         0.0)
    per_frame[0] = 0.0
    T = len(frames)
    if not per_frame.max() > 0:
        return None
    onset = int(np.argmax(per_frame >= c.search_onset * per_frame.max()))
    moved = np.arange(T) >= max(onset, 1)
    late = change[moved]
    support = supporting_unit(g.means, pieces)
    piece_change = {}
    for k in np.nonzero(shown)[0]:
        v = late[:, pieces.of[sample] == k]
        if k != support and np.isfinite(v).any():
            piece_change[int(k)] = float(np.nanmean(v))
    held = np.zeros(P, int)
    if tracks is not None and len(tracks[0]):
        from scipy.spatial import cKDTree

        _, nn = cKDTree(g.means).query(tracks[0])
        held = np.bincount(pieces.of[nn], minlength=P)
    tracked = lambda k: held[k] >= c.search_min_tracks  # noqa: E731
    order = sorted(piece_change, key=lambda k: (not tracked(k), -piece_change[k])
                   )[:c.search_parts]
    if not order:
        return None
    object_mask = object_alpha > 0.5
    chk = check_frames(moved, c.appearance_frames)

    base = [appearance_data(g, np.zeros(len(g), bool), camera, frames, human_masks,
                            object_mask, moved, c, scale) for scale in (0.5, 1.0)]

    def scorer_for(member: np.ndarray) -> Scorer:
        return Scorer(*[relabelled(d, g, member[pieces.of]) for d in base], chk)

    results, fits = [], []
    for k in order:
        member = belonging(pieces, k, shown, c.search_touch_m)
        scorer = scorer_for(member)
        cands = candidate_joints(g.means, g.means[pieces.of == k], T)
        _, final = scorer.rank(cands)
        results.append((final[0][0] if final else 0.0, k, member, scorer, final))
        if tracked(k):
            on_k = pieces.of[nn] == k
            for j in cands:
                f = track_fit(j, camera, tracks[0][on_k], tracks[1][:, on_k],
                              tracks[2][:, on_k], scorer.span(j))
                fits.append((f.error_px, f, j, k))
    results.sort(key=lambda r: -r[0])
    top = results[0]
    best, by_tracks = track_answer(fits, held, len(tracks[0]) if tracks is not None else 0,
                                   top[1], top[4][0][1] if top[4] else None, c)
    accepted_by = None
    pinned = None
    pick = results[0]
    if pick[4] and pick[0] >= c.appearance_min_explained:
        accepted_by = "appearance"
        win, at_checked_states = pick[4][0][1], pick[4][0][2]
    elif by_tracks:
        accepted_by = by_tracks
        _, f, win, unit = best
        pick = next(r for r in results if r[1] == unit)
        pinned = {int(t): float(v) for t, v in enumerate(f.states)
                  if f.frame_error_px[t] <= c.search_track_px}
        at_checked_states = np.array([pinned.get(int(t), np.nan) for t in chk])
        if np.isnan(at_checked_states).any():  # frames no track informs: the appearance's
            sc = pick[3]
            s_app, _ = sc.search(sc.fine, win, np.zeros(len(chk)), sc.span(win),
                                 c.appearance_steps)
            at_checked_states = np.where(np.isnan(at_checked_states), s_app,
                                         at_checked_states)
    elif pick[4]:
        win, at_checked_states = pick[4][0][1], pick[4][0][2]
    else:
        return None
    gain, seed, member, scorer, final = pick
    at_checked = np.zeros(T)
    at_checked[chk] = at_checked_states
    labels, relabel_ev = member[pieces.of], {"changed": []}
    if c.relabel_pieces and accepted_by == "appearance":  # frames that explain too little
        # to choose the joint do not relabel its part either
        labels, relabel_ev = relabel_pieces(g, pieces, labels, with_states(win, at_checked),
                                            moved, camera, frames, human_masks, object_mask,
                                            c, base[1])
    if (labels != member[pieces.of]).any():
        scorer = scorer_for(np.array([labels[pieces.of == k].mean() > 0.5
                                      for k in range(P)]))
        gain = float((scorer.rest[id(scorer.fine)]
                      - frame_costs_at(scorer.fine, scorer.layers[id(scorer.fine)],
                                       with_states(win, at_checked), chk)).mean())
    # A refused answer keeps its checked states only (the caller reports, never uses it).
    joint = scorer.chained(win, moved, pinned) if accepted_by else with_states(win, at_checked)
    axis, st = _signed(joint.axis, joint.states)
    joint = with_states(Joint(joint.type, axis, joint.pivot, st, joint.poses), st)
    evidence = {
        "accepted_by": accepted_by, "explained": gain, "onset_frame": onset,
        "frames": chk.tolist(),
        "tracks": ({"error_px": best[0], "static_px": best[1].static_px, "unit": int(best[3]),
                    "joint": {"type": best[2].type, "axis": best[2].axis.tolist(),
                              "pivot": best[2].pivot.tolist()},
                    "on_units": {int(k): int(held[k]) for k in np.nonzero(held)[0]},
                    "frames_with_states": len(pinned or {})} if best else None),
        "rest_appearance_loss": float(scorer.rest[id(scorer.fine)].mean()),
        "pieces": relabel_ev,
        "hypotheses": [{"unit": int(k), "gaussians": int(pieces.sizes[m].sum()),
                        "tracks": int(held[k]),
                        "seen": int(seen[k]), "change": piece_change[k], "explained": gn,
                        "candidates": candidate_evidence(fn)}
                       for gn, k, m, _, fn in results],
        "runner_up_explained": results[1][0] if len(results) > 1 else None}
    return labels, joint, moved, evidence


def relabel_pieces(g, pieces: Pieces, labels: np.ndarray, joint: Joint, moved: np.ndarray,
                   camera, frames: np.ndarray, human_masks: np.ndarray,
                   object_mask: np.ndarray, config: Stage1Config, data=None
                   ) -> tuple[np.ndarray, dict]:
    """Each mesh piece wholly moving or static, as the frames prefer with ``joint`` at its
    states (world frame).

    A piece that frame 0 or the checked moved frames show (``search_min_seen`` Gaussians on
    the visible surface, off the person, the part at the joint's state) is flipped when
    that lowers the appearance loss (1 - masked local NCC, as step 9) over the checked
    frames; a unit no frame shows moves when it touches the part (within
    ``search_touch_m``, through others) and touches no shown static unit, and the unit the
    object stands on (:func:`supporting_unit`) is static. Pieces are tried most seen first,
    each against the labels so far. labels [N] bool; moved [T] bool; ``data``: an
    :func:`appearance_data` of the same frames at full scale, or None. Returns (labels,
    evidence: the pieces flipped and the loss before and after)."""
    from arthoi.perception.object_view import render_object

    c = config
    P = len(pieces.sizes)
    member = np.array([labels[pieces.of == k].mean() > 0.5 if (pieces.of == k).any()
                       else False for k in range(P)])
    chk = check_frames(moved, c.appearance_frames)
    if len(chk) == 0:
        return member[pieces.of], {"changed": [], "tried": []}
    ts = np.r_[0, chk]
    view = render_object(g, camera, member[pieces.of], joint.poses[ts],
                         scale_factor=c.depth_scale_factor)
    seen = np.zeros(P)
    lab = member[pieces.of]
    for i, t in enumerate(ts):
        P_t = joint.poses[t]
        x = np.where(lab[:, None], g.means @ P_t[:3, :3].T + P_t[:3, 3], g.means)
        uv, on, _ = _depth_test(camera, x, view.depth[i], c.visibility_tolerance_m)
        H, W = object_mask.shape
        px = np.clip(np.round(uv).astype(int), 0, [W - 1, H - 1])
        on &= ~human_masks[t][px[:, 1], px[:, 0]]
        seen += np.bincount(pieces.of[on], minlength=P)

    if data is None:
        data = appearance_data(g, lab, camera, frames, human_masks, object_mask, moved, c)

    def loss(mem):
        d = relabelled(data, g, mem[pieces.of])
        return float(frame_costs_at(d, static_layer(d, c.appearance_blur), joint, chk).mean())

    current = loss(member)
    before, changed, trials = current, [], []
    support = supporting_unit(g.means, pieces)
    member[support] = False
    tried = [k for k in np.argsort(-seen)
             if seen[k] >= max(c.search_min_seen, 1) and k != support]
    for k in tried:
        flip = member.copy()
        flip[k] = ~flip[k]
        if not flip.any():
            continue
        v = loss(flip)
        trial = {"unit": int(k), "seen": int(seen[k]), "moving": bool(flip[k]),
                 "gain": current - v}
        if v < current - c.relabel_min_gain:
            member, current = flip, v
            changed.append(trial)
        trials.append(trial)
    # The units no frame shows: with the part where they touch it and touch nothing shown
    # that stays (a drawer's box behind its front), else static (a drum inside the body).
    hidden = seen < max(c.search_min_seen, 1)
    moving = grow(pieces.gaps, member & ~hidden, hidden, ~hidden & ~member, c.search_touch_m)
    hidden_moving = [int(u) for u in np.nonzero(hidden & moving)[0]]
    return moving[pieces.of], {"changed": changed, "tried": trials, "hidden_moving":
                               hidden_moving, "loss_before": before, "loss_after": current}


__all__ = ["Pieces", "TrackFit", "belonging", "frame_change", "grow", "mesh_parts",
           "piece_contacts", "relabel_pieces", "search_part", "supporting_unit", "track_answer",
           "track_fit"]
