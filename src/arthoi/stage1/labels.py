"""Stage I, step 3 (SPEC §3.2.3): per-Gaussian part labels by visibility-aware back-projection
of the dense part masks, voted over frames.

Frame 0 shows the object in its initial state, where the Gaussians are: a Gaussian seen there
(its depth agrees with the rendered depth) votes for the label of the part mask at its pixel.
Once the part's motion P(t) is estimated, each later frame tests the *moving* hypothesis: moved
by P(t), would the Gaussian be seen, and is it then inside the part mask (a vote for the part)
or outside it, off the person (a vote against)? Gaussians hidden in frame 0 (a door's inside,
a drawer's sides) are labelled this way once the motion reveals them; those no frame sees take
the majority label of their nearest voted neighbours.

Frames: Gaussian means in the world frame, poses world-frame x(t) = P(t) x(0), pixels OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthoi.config import Stage1Config
from arthoi.scene.format import Camera


@dataclass
class LabelVotes:
    """Votes and the resulting labels, one entry per object Gaussian.

    Attributes:
        part: [N] float, weighted votes for the moving part.
        static: [N] float, weighted votes for the static part.
        labels: [N] bool, True = moving part.
        observed: [N] bool, at least one frame voted (the rest were propagated).
    """

    part: np.ndarray
    static: np.ndarray
    labels: np.ndarray
    observed: np.ndarray

    @property
    def confidence(self) -> np.ndarray:
        """[N] in [0, 1]: the winning share of the votes (0.5 = undecided, propagated)."""
        tot = self.part + self.static
        win = np.maximum(self.part, self.static)
        return np.where(tot > 0, win / np.maximum(tot, 1e-9), 0.5)


def _lookup(img: np.ndarray, uv: np.ndarray, inside: np.ndarray, fill) -> np.ndarray:
    H, W = img.shape[:2]
    c = np.clip(np.round(uv).astype(int), 0, [W - 1, H - 1])
    out = img[c[:, 1], c[:, 0]]
    return np.where(inside, out, fill)


def _depth_test(camera: Camera, x: np.ndarray, depth: np.ndarray, tol: float):
    """Pixels [N, 2] of world points x [N, 3], and against a rendered depth map [H, W] (inf
    where empty): ``on`` [N] the point lies on the visible surface (within tol), ``front`` [N]
    it lies in front of it (or where nothing is rendered)."""
    uv, z = camera.project(x)
    H, W = depth.shape
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) \
        & (uv[:, 1] < H - 0.5)
    d = _lookup(depth, uv, inside, np.inf)
    on = inside & np.isfinite(d) & (np.abs(z - d) <= tol)
    front = inside & (z < d - tol)
    return uv, on, front


def vote_labels(means: np.ndarray, camera: Camera, part_masks: np.ndarray,
                human_masks: np.ndarray, depth0: np.ndarray, frames: np.ndarray | None = None,
                poses: np.ndarray | None = None, depths: np.ndarray | None = None,
                config: Stage1Config = Stage1Config(),
                extra: tuple[np.ndarray, np.ndarray] | None = None) -> LabelVotes:
    """Label the object's Gaussians from the part masks.

    Args:
        means: [N, 3] Gaussian centres in the initial state (world frame).
        camera: the scene camera.
        part_masks: [T, H, W] bool dense moving-part masks M^d(t).
        human_masks: [T, H, W] bool; pixels of the person cast no vote.
        depth0: [H, W] rendered object depth in frame 0 (inf where empty).
        frames: moved frames that vote (besides frame 0); needs ``poses`` and ``depths``.
        poses: [T, 4, 4] the part's estimated world-frame motion.
        depths: [len(frames), H, W] the object rendered at those frames with the current
            labels and poses (its visible surface there).
    """
    N = len(means)
    part = np.zeros(N)
    static = np.zeros(N)
    tol = config.visibility_tolerance_m
    uv0, vis0, _ = _depth_test(camera, means, depth0, tol)
    vis0 &= ~_lookup(human_masks[0], uv0, vis0, True)
    in0 = _lookup(part_masks[0], uv0, vis0, False)
    w0 = config.frame0_vote_weight * config.mask_vote_weight
    part += w0 * (vis0 & in0)
    static += w0 * (vis0 & ~in0)
    if frames is not None and len(frames):
        for t, depth in zip(frames, depths):
            P = poses[t]
            moved = means @ P[:3, :3].T + P[:3, 3]
            uvm, on, front = _depth_test(camera, moved, depth, tol)
            seen = (on | front) & (np.linalg.norm(uvm - uv0, axis=1) >= config.vote_min_shift_px)
            seen &= ~_lookup(human_masks[t], uvm, seen, True)
            inside = _lookup(part_masks[t], uvm, seen, False)
            # Moved with the part, a point on the part's visible surface where the part is seen
            # is the part; one in front of that surface, or seen where the part is not, cannot
            # be (it would hide what is seen).
            wm = config.mask_vote_weight
            part += wm * (seen & inside & on)
            static += wm * (seen & (front | ~inside))
    if extra is not None:
        part += extra[0]
        static += extra[1]
    observed = (part + static) > 0
    labels = part > static
    labels = propagate_labels(means, labels, observed, config.label_neighbours)
    return LabelVotes(part, static, labels, observed)


def propagate_labels(means: np.ndarray, labels: np.ndarray, observed: np.ndarray,
                     k: int) -> np.ndarray:
    """Unobserved Gaussians take the majority label of their k nearest observed ones."""
    from scipy.spatial import cKDTree

    out = labels.copy()
    if observed.all() or not observed.any():
        return out
    src = np.nonzero(observed)[0]
    k = min(k, len(src))
    _, nn = cKDTree(means[src]).query(means[~observed], k=k)
    nn = nn.reshape(len(nn), -1)
    out[~observed] = labels[src][nn].mean(1) > 0.5
    return out


def binding_pairs(means: np.ndarray, labels: np.ndarray, camera: Camera, depth0: np.ndarray,
                  hinge_px: np.ndarray, radius_px: float, poses: np.ndarray | None = None,
                  config: Stage1Config = Stage1Config()) -> np.ndarray:
    """Quasi-static binding (SPEC §3.2.4): the pair set E [P, 2] of (moving, static) Gaussian
    indices.

    The hinge region is where the slowest dynamic tracks are (``hinge_px`` [M, 2], their
    frame-0 pixels): moving Gaussians seen in frame 0 within ``radius_px`` of one. When a
    first estimate of the motion is given (``poses`` [T, 4, 4]), only those it moves by at most
    ``quasi_static_max_m`` count (slow in the image is not slow in 3D: the slowest tracks can
    be a hand's width from the hinge, and binding them would hold the part shut). Each is
    paired with every static Gaussian within ``binding_radius`` of the object's bounding-box
    diagonal, evenly subsampled to ``max_binding_pairs``.
    """
    from scipy.spatial import cKDTree

    if len(hinge_px) == 0 or labels.all() or not labels.any():
        return np.zeros((0, 2), np.int64)
    uv, vis, _ = _depth_test(camera, means, depth0, config.visibility_tolerance_m)
    cand = np.nonzero(labels & vis)[0]
    if len(cand) == 0:
        return np.zeros((0, 2), np.int64)
    d, _ = cKDTree(hinge_px).query(uv[cand], k=1)
    moving = cand[d <= radius_px]
    if poses is not None and len(moving):
        x = means[moving]
        travel = np.linalg.norm(np.einsum("tij,nj->tni", poses[:, :3, :3], x)
                                + poses[:, None, :3, 3] - x[None], axis=-1).max(0)
        moving = moving[travel <= config.quasi_static_max_m]
    if len(moving) == 0:
        return np.zeros((0, 2), np.int64)
    diag = float(np.linalg.norm(means.max(0) - means.min(0)))
    static_ids = np.nonzero(~labels)[0]
    tree = cKDTree(means[static_ids])
    pairs = [(i, static_ids[j]) for i, js in zip(moving, tree.query_ball_point(
        means[moving], config.binding_radius * diag)) for j in js]
    if not pairs:
        return np.zeros((0, 2), np.int64)
    pairs = np.asarray(pairs, np.int64)
    if len(pairs) > config.max_binding_pairs:
        keep = np.linspace(0, len(pairs) - 1, config.max_binding_pairs).round().astype(int)
        pairs = pairs[keep]
    return pairs


def mesh_pieces(mesh) -> np.ndarray | None:
    """[F] int: each face's connected piece of ``mesh`` (faces joined by shared edges); None
    when the mesh is missing or in one piece."""
    import trimesh

    if mesh is None or len(mesh.faces) == 0:
        return None
    comps = trimesh.graph.connected_components(mesh.face_adjacency,
                                               nodes=np.arange(len(mesh.faces)))
    if len(comps) < 2:
        return None
    face_piece = np.empty(len(mesh.faces), np.int64)
    for k, faces in enumerate(comps):
        face_piece[faces] = k
    return face_piece


def piece_ids(means: np.ndarray, mesh) -> np.ndarray | None:
    """[N] int: the piece of ``mesh`` (:func:`mesh_pieces`) whose surface is
    nearest each Gaussian centre of ``means`` [N, 3] (world, initial state), by the exact
    point-to-triangle distance; None when the mesh is missing or in one piece. (Sampled
    surface points misassign the Gaussians along a door's edge, millimetres from the carcass:
    3000 samples capped the generated scenes' piece-level part IoU at 0.83-0.88.)"""
    import igl

    face_piece = mesh_pieces(mesh)
    if face_piece is None:
        return None
    _, face, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(means, np.float64), np.ascontiguousarray(mesh.vertices, np.float64),
        np.ascontiguousarray(mesh.faces, np.int64))
    return face_piece[np.asarray(face, np.int64)]


def group_by_components(means: np.ndarray, votes: LabelVotes, mesh,
                        min_share: float = 0.6, min_observed: float = 0.25) -> np.ndarray:
    """Labels made consistent over the collision mesh's connected pieces.

    A mesh made of separate rigid pieces (a door slab, a handle, a carcass wall) says which
    Gaussians belong together: each Gaussian joins the piece whose surface is nearest, and a
    piece whose observed votes agree (the winner has ``min_share`` of them) labels all its
    Gaussians, the ones no frame saw included (a door's back face), if at least
    ``min_observed`` of them were seen: a carcass panel seen edge-on, a few of its Gaussians
    beside the door's edge, must not follow the door. Pieces with split or scant votes, or a
    mesh in one piece, keep the per-Gaussian labels.

    Args:
        means: [N, 3] Gaussian centres (world, initial state). mesh: a trimesh.Trimesh or None.
    """
    labels = votes.labels.copy()
    comp = piece_ids(means, mesh)
    if comp is None:
        return labels
    for k in range(int(comp.max()) + 1):
        sel = comp == k
        part, static = votes.part[sel].sum(), votes.static[sel].sum()
        tot = part + static
        seen = votes.observed[sel].mean() if sel.any() else 0.0
        if tot > 0 and max(part, static) >= min_share * tot and seen >= min_observed:
            labels[sel] = part > static
    return labels


def track_hypothesis_votes(means: np.ndarray, camera: Camera, depth0: np.ndarray,
                           points: np.ndarray, pixels: np.ndarray, visible: np.ndarray,
                           poses: np.ndarray, dynamic: np.ndarray | None = None,
                           config: Stage1Config = Stage1Config()
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Flow evidence per Gaussian: which motion explains each frame-0 track.

    Each object track seeded in frame 0 has a 3D point x (its frame-0 pixel on the object's
    surface). Moved by the part's motion, P(t) x should reproject onto its tracked pixels if
    it lies on the part; left where it is, if it is static. The hypothesis with the smaller
    median error over the moved frames wins when it explains the track (within
    ``track_vote_px``) and beats the other by ``track_vote_margin``; near the hinge both
    explain it and neither wins. A winning track votes, with weight ``track_vote_weight``,
    for every Gaussian seen in frame 0 within ``track_vote_radius_px`` of its pixel.

    Args:
        means: [N, 3] Gaussians (initial state). points: [M, 3] the tracks' world points.
        pixels: [T, M, 2] and visible: [T, M] the tracks. poses: [T, 4, 4] the part's motion.
    Returns:
        (part, static) vote weights [N].
    """
    from scipy.spatial import cKDTree

    N = len(means)
    part, static = np.zeros(N), np.zeros(N)
    if len(points) == 0:
        return part, static
    moved = np.einsum("tij,nj->tni", poses[:, :3, :3], points) + poses[:, None, :3, 3]
    uv_m, _ = camera.project(moved)
    uv_s, _ = camera.project(points)
    e_m = np.linalg.norm(uv_m - pixels, axis=-1)
    e_s = np.linalg.norm(uv_s[None] - pixels, axis=-1)
    # Only frames where the hypotheses differ say anything.
    informative = visible & (np.linalg.norm(uv_m - uv_s[None], axis=-1)
                             >= config.vote_min_shift_px)
    n = informative.sum(0)
    med = lambda e: np.array([np.median(e[k, j]) if k.any() else np.inf  # noqa: E731
                              for j, k in enumerate(informative.T)])
    mm, ms = med(e_m), med(e_s)
    ok = n >= 2
    is_part = ok & (mm <= config.track_vote_px) & (mm + config.track_vote_margin_px <= ms)
    is_static = ok & (ms <= config.track_vote_px) & (ms + config.track_vote_margin_px <= mm)
    weights = [(is_part, part, config.track_vote_weight),
               (is_static, static, config.track_vote_weight)]
    if dynamic is not None:
        undecided = ~(is_part | is_static)
        weights.append((undecided & dynamic, part, 0.5 * config.track_vote_weight))
    uv0, on0, _ = _depth_test(camera, means, depth0, config.visibility_tolerance_m)
    seen = np.nonzero(on0)[0]
    if len(seen) == 0:
        return part, static
    tree = cKDTree(uv0[seen])
    for sel, out, w in weights:
        for js in tree.query_ball_point(uv_s[sel], config.track_vote_radius_px):
            out[seen[js]] += w
    return part, static
