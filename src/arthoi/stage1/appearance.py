"""Stage I, step 9 (docs/stage1.md): the fitted joint checked against the video's appearance.

The tracks choose the joint (:func:`arthoi.stage1.joint.select_joint`). Where few of them
are on the part, or the person drags them, that choice can be wrong while the frames show
plainly where the part is. Here each candidate joint — the fitted one, and the hinges along
the moving part's box edges and the slides along its box axes in the object's own frame
(z up, the footprint's sides) — is given, on a few moved frames, the joint state whose
rendering matches the frame best, and the candidate that explains the frames best is kept
when it beats the fitted joint clearly.

The match is shading-invariant: the local normalised cross-correlation (NCC, ``ncc_window``
px windows) between the frame and the object composited over the background, off the
person. The Gaussians carry the shading of the initial state; a door that turns to the light
changes brightness, which an L1 colour loss reads as motion (on the generated fridges and
cabinets its minimum along the true hinge lies up to 12 deg from the truth; the NCC's
within 2-4 deg, docs/bench_stage1.md session 21).

For speed the static part is rendered once; each candidate pose renders the moving part
alone and the two layers are composited per pixel by their expected depth (exact where the
layers do not interleave within a pixel, as a door before its carcass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from arthoi.config import Stage1Config
from arthoi.stage1.joint import Joint, _joint_poses, with_states
from arthoi.stage1.motion import MotionData


@dataclass
class Layers:
    """The static part's rendering on the crop of :class:`MotionData` (gain/bias applied):
    rgb [h, w, 3] premultiplied, alpha [h, w], expected depth z [h, w] (inf where empty);
    and the side (px) of the box blur both images get before they are compared (1: none)."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    z: torch.Tensor
    blur: int = 1


def _render_layer(data: MotionData, part: dict, P: torch.Tensor | None = None):
    """The Gaussians ``part`` rendered on the crop with the part moved by each pose of ``P``
    [K, 4, 4] (world frame; None: at rest), as K cameras moved by the inverse motion in one
    batched call (a rigid motion of the Gaussians and of the camera render alike).
    Returns rgb [K, h, w, 3] premultiplied (gain/bias applied), alpha [K, h, w], expected
    depth [K, h, w] (inf where empty); no K dimension when P is None."""
    from arthoi.render import rasterize_gaussians

    h, w = data.crop[3], data.crop[2]
    T_cw = data.T_cw[None] if P is None else data.T_cw @ P
    K = len(T_cw)
    if len(part["means"]) == 0:
        out = (torch.zeros(K, h, w, 3), torch.zeros(K, h, w),
               torch.full((K, h, w), float("inf")))
    else:
        r = rasterize_gaussians(part["means"], part["quats"], part["scales"],
                                part["opacities"], part["colors"],
                                data.K.expand(K, 3, 3), T_cw, w, h)
        rgb = r.rgb * data.gain + data.bias * r.alpha[..., None]
        z = torch.where(r.alpha > 1e-3, r.depth / r.alpha.clamp_min(1e-3),
                        torch.full_like(r.alpha, float("inf")))
        out = (rgb, r.alpha, z)
    return tuple(x[0] for x in out) if P is None else out


def coarser(data: MotionData, merge_px: float) -> MotionData:
    """``data`` with its moving part at a coarser level of detail: its Gaussians merged
    (:func:`arthoi.render.lod.merge_gaussians`) per voxel ``merge_px`` of the crop's pixels
    wide at the part's median camera depth (0 or no part: ``data`` itself)."""
    import dataclasses

    from arthoi.render.lod import merge_gaussians

    part = data.moving
    if merge_px <= 0 or len(part["means"]) == 0:
        return data
    z = part["means"] @ data.T_cw[2, :3] + data.T_cw[2, 3]
    voxel = merge_px * float(z.median().clamp_min(1e-3)) / float(data.K[0, 0])
    return dataclasses.replace(data, moving={**part, **merge_gaussians(
        part["means"], part["quats"], part["scales"], part["opacities"], part["colors"],
        voxel)})


def static_layer(data: MotionData, blur: int = 1) -> Layers:
    with torch.no_grad():
        return Layers(*_render_layer(data, data.static), blur=blur)


def _box(v: torch.Tensor, size: int) -> torch.Tensor:
    """Box mean of [B, C, h, w] over size x size windows, separably (each axis's own count,
    as a 2-D box without padding)."""
    v = F.avg_pool2d(v, (size, 1), 1, (size // 2, 0), count_include_pad=False)
    return F.avg_pool2d(v, (1, size), 1, (0, size // 2), count_include_pad=False)


def local_ncc(a: torch.Tensor, b: torch.Tensor, window: int,
              weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel NCC of images a [K, h, w, 3] and b [h, w, 3] over window x window
    neighbourhoods, averaged over the channels, and b's local standard deviation (mean over
    channels), both [K, h, w]. With ``weight`` [K, h, w] (1: defined, 0: not) the window
    statistics use the defined pixels only, so an undefined one (an unknown background, the
    person) does not read as a mismatch."""
    x, y = a.permute(0, 3, 1, 2), b.permute(2, 0, 1)[None]
    w = torch.ones_like(x[:, :1]) if weight is None else weight[:, None].to(x.dtype)
    n = _box(w, window).clamp_min(1e-6)

    def mean(v):
        return _box(w * v, window) / n

    mx, my = mean(x), mean(y)
    vx = (mean(x * x) - mx * mx).clamp_min(0.0)
    vy = (mean(y * y) - my * my).clamp_min(0.0)
    ncc = (mean(x * y) - mx * my) / (vx * vy + 1e-6).sqrt()
    return ncc.mean(1), vy.sqrt().mean(1)


@torch.no_grad()
def appearance_losses(data: MotionData, layers: Layers, t: int, P: torch.Tensor) -> np.ndarray:
    """1 - mean local NCC between frame t and the object with its moving part at each pose of
    ``P`` [K, 4, 4] (world), composited over the static layer and the background, over the
    crop's pixels off the person where the frame has texture (local std >
    ``appearance_min_std``) and either the object is rendered or the background is known.
    Returns [K]."""
    c = data.config
    mrgb, ma, mz = _render_layer(data, data.moving, P)
    front = mz < layers.z
    f3 = front[..., None]
    f_rgb, f_a = torch.where(f3, mrgb, layers.rgb), torch.where(front, ma, layers.alpha)
    b_rgb, b_a = torch.where(f3, layers.rgb, mrgb), torch.where(front, layers.alpha, ma)
    known = data.background_known & data.off_person[t]
    bg = torch.where(known[..., None], data.background, torch.zeros_like(data.background))
    comp = f_rgb + (1 - f_a)[..., None] * (b_rgb + (1 - b_a)[..., None] * bg)
    cover = 1 - (1 - f_a) * (1 - b_a)
    defined = (data.valid[t][None] & ((cover > 0.5) | known)).to(comp.dtype)
    frame = data.frames[t]
    if layers.blur > 1:  # a wider basin for a grid of states
        def blur(v, w):
            return _box(w * v, layers.blur) / _box(w, layers.blur).clamp_min(1e-6)

        comp = blur(comp.permute(0, 3, 1, 2), defined[:, None]).permute(0, 2, 3, 1)
        frame = blur(frame.permute(2, 0, 1)[None], data.valid[t][None, None].to(frame.dtype)
                     )[0].permute(1, 2, 0)
    ncc, std = local_ncc(comp, frame, c.ncc_window, defined)
    use = (defined > 0) & (std > c.appearance_min_std)
    n = use.sum((1, 2))
    loss = 1.0 - (ncc * use).sum((1, 2)) / n.clamp_min(1)
    return torch.where(n > 0, loss, torch.zeros_like(loss)).double().numpy()


def appearance_data(g, labels: np.ndarray, camera, frames: np.ndarray,
                    human_masks: np.ndarray, object_mask: np.ndarray, moved: np.ndarray,
                    config: Stage1Config, scale: float = 1.0) -> MotionData:
    """The :class:`MotionData` the check renders with (no tracks, no part masks), on a crop
    of at most ``scale`` x ``appearance_max_side`` px around the object grown by
    ``appearance_reach`` of its image size on the moved frames (where a candidate may put
    the part). Its background is the frames before anything moved (``moved`` [T] False), off
    the object and the person: a wrong candidate is then also charged where the video shows
    background and it shows the part. frames [T, H, W, 3] uint8; masks [T, H, W] / [H, W]
    bool."""
    import copy

    import cv2

    from arthoi.stage1.motion import prepare

    c = copy.deepcopy(config)
    c.render_max_side = max(int(round(c.appearance_max_side * scale)), 8)
    T, H, W = frames.shape[:3]
    ys, xs = np.nonzero(object_mask)
    reach = int(round(c.appearance_reach * max(np.ptp(xs), np.ptp(ys)) if len(xs) else 0))
    grown = cv2.dilate(object_mask.astype(np.uint8),
                       cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                 (2 * reach + 1, 2 * reach + 1))) > 0
    moved = np.asarray(moved, bool)
    regions = np.where(moved[:, None, None], grown[None], object_mask[None])
    zeros = np.zeros((T, H, W), bool)
    return prepare(g, labels, camera, frames, zeros, human_masks, regions, np.zeros((0, 3)),
                   np.zeros((T, 0, 2)), np.zeros((T, 0), bool), np.zeros((0, 2), np.int64), c,
                   mask_frames=np.zeros(T, bool))


def relabelled(data: MotionData, g, labels: np.ndarray) -> MotionData:
    """``data`` (an :func:`appearance_data`) with other part labels [N]: the crop, frames,
    background and colour fit do not depend on them (the fit is made at rest)."""
    import dataclasses

    from arthoi.stage1.motion import _subset

    labels = np.asarray(labels, bool)
    return dataclasses.replace(data, static=_subset(g, ~labels), moving=_subset(g, labels))


def _object_axes(all_means: np.ndarray) -> np.ndarray:
    """[3, 3] columns: the object's footprint sides (min-area rectangle of its points seen
    from above) and the vertical (world z up)."""
    import cv2

    xy = np.ascontiguousarray(all_means[:, :2], np.float32)
    (_, _), (_, _), ang = cv2.minAreaRect(xy)
    a = np.deg2rad(ang)
    e1 = np.array([np.cos(a), np.sin(a), 0.0])
    e2 = np.array([-np.sin(a), np.cos(a), 0.0])
    return np.stack([e1, e2, np.array([0.0, 0.0, 1.0])], 1)


def _part_axes(box_means: np.ndarray, distinct: float = 1.1) -> np.ndarray | None:
    """[3, 3] columns: the principal axes of the part's points (a tilted lid's width, height
    and thickness); None where two spreads are within ``distinct`` of each other (a round
    door's axes in its plane are arbitrary)."""
    X = box_means - box_means.mean(0)
    _, sv, Vt = np.linalg.svd(X, full_matrices=False)
    if (sv[:-1] < distinct * sv[1:]).any():
        return None
    E = Vt.T.copy()
    if np.linalg.det(E) < 0:
        E[:, 2] *= -1
    return E


def _box_hinges(E: np.ndarray, box_means: np.ndarray, T: int) -> list[Joint]:
    """Hinges along the 12 edges of the box of ``box_means`` in the frame of E's columns."""
    local = box_means @ E
    lo, hi = local.min(0), local.max(0)
    mid = (lo + hi) / 2
    out = []
    for k in range(3):
        others = [i for i in range(3) if i != k]
        for a in (lo[others[0]], hi[others[0]]):
            for b in (lo[others[1]], hi[others[1]]):
                q = mid.copy()
                q[others[0]], q[others[1]] = a, b
                out.append(Joint("revolute", E[:, k].copy(), E @ q, np.zeros(T),
                                 np.repeat(np.eye(4)[None], T, 0)))
    return out


def candidate_joints(all_means: np.ndarray, box_means: np.ndarray, T: int,
                     same_deg: float = 5.0) -> list[Joint]:
    """Hinges along the 12 edges of the box of ``box_means`` [M, 3] in the object's frame
    and slides along the box's 3 axes, each with zero states over T frames (world frame);
    and, when the part's principal axes are well defined and more than ``same_deg`` from
    the object's (a lid tilted open), the hinges along the edges of its box in those axes
    too."""
    E = _object_axes(all_means)
    out = _box_hinges(E, box_means, T)
    mid = E @ ((box_means @ E).min(0) + (box_means @ E).max(0)) / 2
    for k in range(3):
        out.append(Joint("prismatic", E[:, k].copy(), mid.copy(), np.zeros(T),
                         np.repeat(np.eye(4)[None], T, 0)))
    A = _part_axes(box_means) if len(box_means) >= 3 else None
    if A is not None:
        cos = np.abs(E.T @ A).max(0)
        if np.degrees(np.arccos(np.clip(cos.min(), 0.0, 1.0))) > same_deg:
            out += _box_hinges(A, box_means, T)
    return out


def part_box_points(means: np.ndarray, labels: np.ndarray,
                    pieces: np.ndarray | None) -> np.ndarray:
    """The points whose box gives the candidates' edges: the largest mesh piece (``pieces``
    [N] ids, or None) of which most Gaussians are labelled moving — a door slab, a lid —
    so that Gaussians mislabelled elsewhere do not stretch the box; else the labelled
    part. means [N, 3], labels [N] bool."""
    if pieces is not None:
        best, size = None, 0
        for k in np.unique(pieces[labels]):
            sel = pieces == k
            if labels[sel].mean() >= 0.5 and sel.sum() > size:
                best, size = sel, int(sel.sum())
        if best is not None:
            return means[best]
    return means[labels]


def _matrices(joint: Joint, s: np.ndarray) -> torch.Tensor:
    """[K, 4, 4] float32 poses of ``joint`` at the states s [K] (world)."""
    f = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float32)  # noqa: E731
    R, t = _joint_poses(joint.type, f(joint.axis), f(joint.pivot), f(np.atleast_1d(s)))
    P = torch.eye(4).repeat(len(R), 1, 1)
    P[:, :3, :3], P[:, :3, 3] = R, t
    return P


def frame_costs(data: MotionData, layers: Layers, joint: Joint, t: int,
                states: np.ndarray) -> np.ndarray:
    """The appearance loss at frame t for each joint state of ``states`` [K]. Returns [K]."""
    return appearance_losses(data, layers, t, _matrices(joint, states))


def best_states(data: MotionData, layers: Layers, joint: Joint, frames: np.ndarray,
                centres: np.ndarray, half: float, steps: int, rounds: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's state along ``joint`` that the appearance prefers: ``steps`` states
    spanning ``half`` either side of the frame's entry of ``centres`` [len(frames)], then
    ``rounds`` rounds of the choice's two neighbours at a third of the spacing. Returns
    (states, costs), each [len(frames)]."""
    step = 2 * half / (steps - 1)
    states, costs = np.zeros(len(frames)), np.zeros(len(frames))
    for i, t in enumerate(frames):
        cand = centres[i] + np.linspace(-half, half, steps)
        cost = frame_costs(data, layers, joint, int(t), cand)
        k = int(cost.argmin())
        s, best, h = cand[k], cost[k], step
        for _ in range(rounds):
            h /= 3
            fine = np.array([s - h, s + h])
            fc = frame_costs(data, layers, joint, int(t), fine)
            if fc.min() < best:
                s, best = fine[fc.argmin()], fc.min()
        states[i], costs[i] = s, best
    return states, costs


def _differs(a: Joint, b: Joint, c: Stage1Config) -> bool:
    if a.type != b.type:
        return True
    ang = np.degrees(np.arccos(np.clip(abs(float(a.axis @ b.axis)), 0.0, 1.0)))
    if ang > c.appearance_same_axis_deg:
        return True
    if a.type == "prismatic":
        return False
    d = a.pivot - b.pivot
    d = d - (d @ a.axis) * a.axis  # distance between the (near-parallel) lines
    return float(np.linalg.norm(d)) > c.appearance_same_pivot_m


def check_joint(coarse: MotionData, fine: MotionData, joint: Joint, moved: np.ndarray,
                all_means: np.ndarray, box_means: np.ndarray, track_errors=None
                ) -> tuple[Joint | None, dict]:
    """Compare the fitted ``joint`` (revolute or prismatic) with the box-edge candidates
    (:func:`candidate_joints` of ``box_means``) on ``appearance_frames`` of the ``moved``
    [T] frames (world frame throughout).

    Each is scored by the change it explains: the mean, over the checked frames, of how much
    its best state lowers the appearance loss below that of the part at rest (every
    candidate shares the rest state; the static body and the background, the same for all,
    drop out). Every candidate's states are searched over its whole range on the ``coarse``
    crop; the ``appearance_finalists`` best unlike the fitted joint, and the fitted joint
    (also at its own states), are searched again around those states on the ``fine`` one,
    which decides. Returns (the candidate to use instead, its states on every frame chosen
    by :func:`chain_states`, or None; evidence). The best candidate
    unlike the fitted joint (axis more than ``appearance_same_axis_deg`` off, or pivot line
    farther than ``appearance_same_pivot_m``) replaces it when it explains at least
    ``appearance_min_explained`` and either ``1 + appearance_margin`` times as much as the
    fitted joint, or more and the tracks as well: ``track_errors(candidate)`` (None: no
    tracks) returns the tracks' median error (px) under the fitted joint and the candidate,
    which may be at most ``appearance_track_margin_px`` worse. Where the tracks tell the two
    joints apart they keep their say; where they cannot, the frames decide."""
    c = fine.config
    frames = check_frames(moved, c.appearance_frames)
    if len(frames) == 0:
        return None, {}
    scorer = Scorer(coarse, fine, frames)
    _, final = scorer.rank([j for j in candidate_joints(all_means, box_means,
                                                            fine.num_frames)
                                if _differs(j, joint, c)])
    own = frame_costs_at(fine, scorer.layers[id(fine)], joint, frames)
    _, g_fit = scorer.search(fine, joint, joint.states[frames], scorer.spacing(joint), 5, 2)
    g_fit = max(g_fit, float((scorer.rest[id(fine)] - own).mean()))
    evidence = {"rest_appearance_loss": float(scorer.rest[id(fine)].mean()),
                "fitted_explained": g_fit, "frames": frames.tolist(), "replaced": False,
                "candidates": candidate_evidence(final)}
    if not final or final[0][0] < c.appearance_min_explained or final[0][0] <= g_fit:
        return None, evidence
    gain, win = final[0][:2]
    alt = scorer.chained(win, moved)
    if gain >= (1 + c.appearance_margin) * g_fit:
        evidence["reason"] = "the candidate explains the frames clearly better"
    else:
        errs = None if track_errors is None else track_errors(alt)
        if errs is None:
            return None, evidence
        evidence["fitted_track_px"], evidence["chosen_track_px"] = errs
        if not errs[1] <= errs[0] + c.appearance_track_margin_px:
            return None, evidence
        evidence["reason"] = ("the candidate explains the frames better and the tracks as "
                              "well")
    evidence.update(replaced=True, chosen_explained=gain)
    return alt, evidence


def check_frames(moved: np.ndarray, n: int) -> np.ndarray:
    """Up to n frames evenly spread over the ``moved`` [T] frames after frame 0."""
    ids = np.nonzero(moved)[0]
    ids = ids[ids > 0]
    if len(ids) == 0:
        return ids
    return np.unique(ids[np.linspace(0, len(ids) - 1, min(n, len(ids))).round().astype(int)])


def candidate_evidence(final: list) -> list[dict]:
    return [{"type": j.type, "axis": j.axis.tolist(), "pivot": j.pivot.tolist(),
             "explained": g, "coarse": g0} for g, j, _, g0 in final]


class Scorer:
    """Candidate joints scored on ``frames`` of a (``coarse``, ``fine``) pair of crops: each
    by the change it explains, the mean over the frames of how much its best state lowers
    the appearance loss below the part's at rest. The coarse crop renders the moving part
    :func:`coarser` (``appearance_merge_px``), its rest state too."""

    def __init__(self, coarse: MotionData, fine: MotionData, frames: np.ndarray):
        c = fine.config
        coarse = coarser(coarse, c.appearance_merge_px)
        self.coarse, self.fine, self.frames, self.config = coarse, fine, frames, c
        self.layers = {id(d): static_layer(d, c.appearance_blur) for d in (coarse, fine)}
        eye = torch.eye(4)[None]
        self.rest = {id(d): np.array([appearance_losses(d, self.layers[id(d)], int(t), eye)[0]
                                      for t in frames]) for d in (coarse, fine)}
        self._grid_costs: dict[int, tuple[Joint, dict[int, np.ndarray]]] = {}

    def grid(self, j: Joint) -> np.ndarray:
        """The coarse search's states of ``j``: ``appearance_steps`` over its whole range."""
        return np.linspace(-self.span(j), self.span(j), self.config.appearance_steps)

    def _known(self, j: Joint) -> dict[int, np.ndarray]:
        """{frame: coarse grid costs} computed so far for ``j`` (the object itself, not an
        equal joint, nor a later one given the same id)."""
        if id(j) not in self._grid_costs or self._grid_costs[id(j)][0] is not j:
            self._grid_costs[id(j)] = (j, {})
        return self._grid_costs[id(j)][1]

    def grid_costs(self, j: Joint, t: int) -> np.ndarray:
        """The coarse crop's appearance loss at frame t over :meth:`grid` (kept per joint, so
        the chain through every frame reuses the ranking's)."""
        known = self._known(j)
        if t not in known:
            known[t] = frame_costs(self.coarse, self.layers[id(self.coarse)], j, t, self.grid(j))
        return known[t]

    def search(self, d: MotionData, j: Joint, centres: np.ndarray, half: float, steps: int,
               rounds: int = 0, which=slice(None)) -> tuple[np.ndarray, float]:
        """:func:`best_states` on ``frames[which]`` (``centres`` one per such frame);
        (states, the change explained there)."""
        s, cost = best_states(d, self.layers[id(d)], j, self.frames[which], centres, half,
                              steps, rounds)
        return s, float((self.rest[id(d)][which] - cost).mean())

    def span(self, j: Joint) -> float:
        c = self.config
        return np.deg2rad(c.appearance_range_deg) if j.type == "revolute" \
            else c.appearance_range_m

    def spacing(self, j: Joint) -> float:
        return 2 * self.span(j) / (self.config.appearance_steps - 1)

    def rank(self, candidates: list[Joint]) -> tuple[list, list]:
        """Every candidate's states searched over its whole range on the coarse crop (with
        more than ``appearance_screen`` candidates, on every other frame first, the
        ``appearance_screen`` best then on the rest), the ``appearance_finalists`` best
        again around those states on the fine one. Returns (coarse, final): lists of
        (explained, joint, states on the frames[, coarse explained]), best first; coarse
        holds the candidates searched on every frame."""
        c = self.config
        n = len(self.frames)
        full = np.arange(n)
        screen = full[::2] if c.appearance_screen and len(candidates) > c.appearance_screen \
            and n > 1 else full

        def coarse(cand, which):  # best_states over the grid, its costs kept
            costs = np.stack([self.grid_costs(cand, int(t)) for t in self.frames[which]])
            return (self.grid(cand)[costs.argmin(1)],
                    float((self.rest[id(self.coarse)][which] - costs.min(1)).mean()))

        first = []
        for cand in candidates:
            s, gain = coarse(cand, screen)
            first.append((gain, cand, s))
        if len(screen) < n:  # the screen's best on the remaining frames too
            first.sort(key=lambda x: -x[0])
            rest = np.setdiff1d(full, screen)
            for i, (g0, cand, s0) in enumerate(first[:c.appearance_screen]):
                s1, g1 = coarse(cand, rest)
                s = np.zeros(n)
                s[screen], s[rest] = s0, s1
                first[i] = ((g0 * len(screen) + g1 * len(rest)) / n, cand, s)
            first = first[:c.appearance_screen]
        first.sort(key=lambda x: -x[0])
        final = []
        for g0, cand, s0 in first[:self.config.appearance_finalists]:
            s, gain = self.search(self.fine, cand, s0, self.spacing(cand), 5, 2)
            final.append((gain, cand, s, g0))
        final.sort(key=lambda x: -x[0])
        return first, final

    def chained(self, j: Joint, moved: np.ndarray, pinned: dict | None = None) -> Joint:
        """``j`` with its states on every frame (:func:`chain_states`)."""
        return with_states(j, chain_states(self.coarse, self.fine, self.layers[id(self.coarse)],
                                           self.layers[id(self.fine)], j, moved,
                                           self.span(j), self.config, pinned, self._known(j)))


def chain_states(coarse: MotionData, fine: MotionData, coarse_layers: Layers,
                 fine_layers: Layers, joint: Joint, moved: np.ndarray, half: float,
                 c: Stage1Config, pinned: dict | None = None,
                 known: dict | None = None) -> np.ndarray:
    """The states [T] of ``joint`` on every frame: 0 before the part moved (``moved`` [T]
    False); on the moved frames the appearance costs of ``appearance_steps`` states over
    ``half`` either side of rest (``coarse`` crop), all frames chosen together with a
    smoothness term of ``appearance_smooth`` per coarse spacing squared between neighbours
    (a frame whose part is hidden takes its neighbours' course), then each refined on the
    ``fine`` crop within a coarse spacing. A frame in ``pinned`` ({frame: state}, from
    tracks) keeps that state, and the chain passes through it; a frame in ``known``
    ({frame: [appearance_steps] costs}) has its coarse costs already."""
    from arthoi.stage1.joint import _chain_minimum

    T = coarse.num_frames
    grid = np.linspace(-half, half, c.appearance_steps)
    spacing = grid[1] - grid[0]
    moved = np.asarray(moved, bool).copy()
    moved[0] = False
    unary = np.where(np.isclose(grid, 0.0)[None], 0.0, 1e3).repeat(T, 0)
    ids = np.nonzero(moved)[0]
    pinned = pinned or {}
    cand = np.repeat(grid[None], T, 0)
    for t in ids:
        if int(t) in pinned:
            cand[t], unary[t] = pinned[int(t)], 0.0
        elif known and int(t) in known:
            unary[t] = known[int(t)]
        else:
            unary[t] = frame_costs(coarse, coarse_layers, joint, int(t), grid)
    states = cand[np.arange(T), _chain_minimum(cand, unary, c.appearance_smooth / spacing ** 2)]
    free = np.array([t for t in ids if int(t) not in pinned], np.int64)
    if len(free):
        states[free] = best_states(fine, fine_layers, joint, free, states[free], spacing, 5,
                                   2)[0]
    return states


def frame_costs_at(data: MotionData, layers: Layers, joint: Joint,
                   frames: np.ndarray) -> np.ndarray:
    """The appearance loss of ``joint`` at its own state on each of ``frames``."""
    return np.array([frame_costs(data, layers, joint, int(t), joint.states[t:t + 1])[0]
                     for t in frames])


__all__ = ["Layers", "Scorer", "appearance_data", "appearance_losses", "best_states",
           "candidate_joints", "chain_states", "check_joint", "coarser", "local_ncc",
           "part_box_points", "relabelled", "static_layer"]
