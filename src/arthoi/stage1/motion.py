"""Stage I, step 5 (SPEC §3.2.5): the moving part's rigid motion in every frame.

The part moves by P(t) = [R(t) | c + v(t) - R(t) c] (world frame, relative to frame 0), with
rotation vector w(t) and translation v(t) about the part's centre c: the parameters xi(t) =
(w, v) [6]. Each frame minimises

    L = w_rec L_rec + w_tracks L_tr + w_binding L_a + w_smooth L_s

warm-started from the previous frame: first the render-free terms with L-BFGS, then all of them
with Adam and the rasteriser. Every term is a mean of squared residuals over its noise scale
(see :class:`arthoi.config.Stage1Config`):

- L_rec: L1 colour error of the rendered object (a per-channel gain/bias fitted on frame 0
  absorbs the shading the unlit Gaussians lack) plus the squared error of the rendered part's
  coverage against M^d(t), on the object's crop, person pixels excluded;
- L_tr: Cauchy-robust reprojection error of the dynamic tracks' 3D points (lifted from frame 0's
  rendered depth) against their tracked pixels, visible frames only;
- L_a: change of length of the bound (moving, static) pairs;
- L_s: change of xi from the previous frame, or from the constant-velocity prediction
  (``stage1.smooth_order``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from arthoi.config import Stage1Config
from arthoi.perception.masks import grow_masks
from arthoi.scene.format import Camera
from arthoi.scene.gaussians import Gaussians


def rotvec_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] rotation vectors -> [..., 3, 3] (smooth at 0)."""
    import roma

    return roma.rotvec_to_rotmat(w)


def pose_matrices(xi: torch.Tensor, centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """xi [..., 6] about ``centre`` [3] -> R [..., 3, 3], t [..., 3] with x' = R x + t."""
    R = rotvec_to_matrix(xi[..., :3])
    t = centre + xi[..., 3:] - (R @ centre[:, None])[..., 0]
    return R, t


def xi_from_pose(P: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_matrices` for [..., 4, 4] poses -> [..., 6]."""
    from scipy.spatial.transform import Rotation

    P = np.asarray(P, np.float64)
    R = P[..., :3, :3].reshape(-1, 3, 3)
    w = Rotation.from_matrix(R).as_rotvec().reshape(P.shape[:-2] + (3,))
    v = P[..., :3, 3] - centre + np.einsum("...ij,j->...i", P[..., :3, :3], centre)
    return np.concatenate([w, v], -1)


def to_matrix(R: torch.Tensor, t: torch.Tensor) -> np.ndarray:
    P = np.tile(np.eye(4), R.shape[:-2] + (1, 1))
    P[..., :3, :3] = R.detach().double().numpy()
    P[..., :3, 3] = t.detach().double().numpy()
    return P


@dataclass
class MotionData:
    """Everything the per-frame losses read, prepared once (float32 tensors).

    Gaussians are split into the static set and the moving set (``labels``); the camera is
    cropped to the object's image region (``crop`` = x0, y0, width, height, at ``scale``).
    """

    static: dict[str, torch.Tensor]
    moving: dict[str, torch.Tensor]
    centre: torch.Tensor  # [3] world
    K: torch.Tensor  # [3, 3] cropped (and scaled) intrinsics
    K_full: torch.Tensor  # [3, 3] the scene camera's
    T_cw: torch.Tensor  # [4, 4]
    crop: tuple[int, int, int, int]
    frames: torch.Tensor  # [T, h, w, 3] in [0, 1]
    part_masks: torch.Tensor  # [T, h, w] float
    valid: torch.Tensor  # [T, h, w] bool: off the person, inside the object's region
    background: torch.Tensor  # [h, w, 3] in [0, 1]: what is seen where the object is not
    background_known: torch.Tensor  # [h, w] bool: where ``background`` was observed
    off_person: torch.Tensor  # [T, h, w] bool: off the (grown) person mask
    silhouette_frames: torch.Tensor  # [T] bool: frames whose part mask the silhouette term uses
    gain: torch.Tensor  # [3]
    bias: torch.Tensor  # [3]
    track_x: torch.Tensor  # [M, 3] world points of the dynamic tracks (frame 0)
    track_px: torch.Tensor  # [T, M, 2] tracked pixels (full image)
    track_vis: torch.Tensor  # [T, M] bool
    pairs: torch.Tensor  # [P, 2] (moving index into ``moving``, static index into ``static``)
    rest: torch.Tensor  # [P] frame-0 lengths
    diag_px: float
    config: Stage1Config = field(default_factory=Stage1Config)
    mask_iou0: float = 1.0  # :func:`mask_agreement` of the part masks on frame 0

    @property
    def num_frames(self) -> int:
        return self.frames.shape[0]


def _subset(g: Gaussians, mask: np.ndarray) -> dict[str, torch.Tensor]:
    from arthoi.perception.object_view import gaussian_tensors

    return gaussian_tensors(g.subset(mask))


def prepare(g: Gaussians, labels: np.ndarray, camera: Camera, frames: np.ndarray,
            part_masks: np.ndarray, human_masks: np.ndarray, regions: np.ndarray,
            track_x: np.ndarray, track_px: np.ndarray, track_vis: np.ndarray,
            pairs: np.ndarray, config: Stage1Config = Stage1Config(),
            centre: np.ndarray | None = None,
            mask_frames: np.ndarray | None = None) -> MotionData:
    """Build :class:`MotionData`.

    Args:
        g: the object's Gaussians (initial state). labels: [N] bool moving part.
        frames: [T, H, W, 3] uint8 video. part_masks, human_masks, regions: [T, H, W] bool
            (regions: where the object can be at t; the rendering loss looks only there).
        track_x: [M, 3] world points of the dynamic tracks; track_px [T, M, 2]; track_vis [T, M].
        pairs: [P, 2] binding pairs as indices into g (moving, static).
        centre: [3] the motion parameters' centre (default: the moving Gaussians' mean).
        mask_frames: [T] bool, the frames whose part mask was prompted at all (default all):
            elsewhere an empty mask is no evidence that the part is absent. The silhouette
            term is dropped on every frame when frame 0's mask, where the part is at rest,
            disagrees with the labelled part's rendering (``silhouette_agreement_min``).
    """
    import cv2

    T, H, W = frames.shape[:3]
    ys, xs = np.nonzero(regions.any(0))
    pad = 4
    x0, x1 = max(int(xs.min()) - pad, 0), min(int(xs.max()) + pad + 1, W)
    y0, y1 = max(int(ys.min()) - pad, 0), min(int(ys.max()) + pad + 1, H)
    scale = min(1.0, config.render_max_side / max(x1 - x0, y1 - y0))
    w, h = max(int(round((x1 - x0) * scale)), 1), max(int(round((y1 - y0) * scale)), 1)

    def fit(x, interp):
        return cv2.resize(np.ascontiguousarray(x), (w, h), interpolation=interp) \
            if scale < 1 else x

    def crop(a, interp):
        return np.stack([fit(x[y0:y1, x0:x1], interp) for x in a])

    hum = grow_masks(human_masks, config.human_margin_px)
    valid = regions & ~hum
    bg, bg_known = _background(frames[:, y0:y1, x0:x1], (regions | hum)[:, y0:y1, x0:x1])
    K = camera.K.copy().astype(np.float64)
    # Pixel centres stay at integer coordinates under the crop and the scaling.
    K[0, 2] = (K[0, 2] - x0 + 0.5) * scale - 0.5
    K[1, 2] = (K[1, 2] - y0 + 0.5) * scale - 0.5
    K[:2, :2] *= scale
    fr = crop(frames, cv2.INTER_AREA).astype(np.float32) / 255.0
    pm = crop(part_masks.astype(np.float32), cv2.INTER_AREA)
    va = crop(valid.astype(np.uint8), cv2.INTER_NEAREST) > 0
    off = crop((~hum).astype(np.uint8), cv2.INTER_NEAREST) > 0
    bgc = fit(bg, cv2.INTER_AREA).astype(np.float32) / 255.0
    bgk = fit(bg_known.astype(np.uint8), cv2.INTER_NEAREST) > 0
    labels = np.asarray(labels, bool)
    static, moving = _subset(g, ~labels), _subset(g, labels)
    sidx = -np.ones(len(labels), np.int64)
    sidx[~labels] = np.arange((~labels).sum())
    midx = -np.ones(len(labels), np.int64)
    midx[labels] = np.arange(labels.sum())
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    pr = np.stack([midx[pairs[:, 0]], sidx[pairs[:, 1]]], 1)
    keep = (pr >= 0).all(1)  # both ends on the right side of the labels
    pr = pr[keep]
    rest = np.linalg.norm(g.means[pairs[keep, 0]] - g.means[pairs[keep, 1]], axis=1)
    if centre is None:
        centre = g.means[labels].mean(0) if labels.any() else g.means.mean(0)
    f = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    data = MotionData(static, moving, f(centre), f(K), f(camera.K), f(camera.T_cw),
                      (x0, y0, w, h), f(fr), f(pm), torch.as_tensor(va), f(bgc),
                      torch.as_tensor(bgk), torch.as_tensor(off),
                      torch.as_tensor(np.ones(T, bool) if mask_frames is None
                                      else np.asarray(mask_frames, bool)), f(np.ones(3)),
                      f(np.zeros(3)), f(track_x), f(track_px), torch.as_tensor(track_vis),
                      torch.as_tensor(pr, dtype=torch.long), f(rest),
                      float(np.hypot(H, W)), config)
    with torch.no_grad():
        rest = render(data, torch.eye(3), torch.zeros(3))  # gain and bias act on rgb only
    _fit_colour(data, rest[0], rest[1])
    data.mask_iou0 = mask_agreement(data, rest[2])
    if data.mask_iou0 < config.silhouette_agreement_min:
        data.silhouette_frames[:] = False
    return data


@torch.no_grad()
def mask_agreement(data: MotionData, part: torch.Tensor | None = None) -> float:
    """IoU, over frame 0's pixels off the person, of the part mask with the labelled part
    rendered at rest (``part`` [h, w], that rendering's part coverage, when already made;
    1 when both are empty)."""
    if part is None:
        part = render(data, torch.eye(3), torch.zeros(3))[2]
    v = data.off_person[0]
    a, b = (part > 0.5) & v, (data.part_masks[0] > 0.5) & v
    union = int((a | b).sum())
    return float((a & b).sum()) / union if union else 1.0


def _background(frames: np.ndarray, covered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scene without the object and the person: per pixel, the median colour over the
    frames where neither can be there (covered [T, H, W] bool: the object's possible region or
    the person). Returns ([H, W, 3] uint8, [H, W] bool: seen at least once)."""
    seen = ~covered
    known = seen.any(0)
    bg = np.zeros(frames.shape[1:], np.uint8)
    if known.any():
        vals = np.where(seen[:, known, None], frames[:, known].astype(np.float32), np.nan)
        with np.errstate(all="ignore"):
            bg[known] = np.round(np.nanmedian(vals, axis=0)).astype(np.uint8)
    return bg, known


def render(data: MotionData, R: torch.Tensor, t: torch.Tensor):
    """Render the object with the moving part at (R, t) on the crop.

    Returns rgb [h, w, 3] (gain/bias applied), alpha [h, w], part coverage [h, w], depth
    [h, w] (accumulated, see RenderOutput).
    """
    from arthoi.perception.object_view import rotate_quats
    from arthoi.render import rasterize_gaussians

    s, m = data.static, data.moving
    means = torch.cat([s["means"], m["means"] @ R.T + t])
    quats = torch.cat([s["quats"], rotate_quats(m["quats"], R)])
    cat = lambda k: torch.cat([s[k], m[k]])  # noqa: E731
    label = torch.cat([torch.zeros(len(s["means"]), 1), torch.ones(len(m["means"]), 1)])
    out = rasterize_gaussians(means, quats, cat("scales"), cat("opacities"), cat("colors"),
                              data.K, data.T_cw, data.crop[2], data.crop[3], features=label)
    rgb = out.rgb * data.gain + data.bias * out.alpha[..., None]
    return rgb, out.alpha, out.features[..., 0], out.depth


@torch.no_grad()
def _fit_colour(data: MotionData, rgb: torch.Tensor, alpha: torch.Tensor) -> None:
    """Per-channel gain and bias of the unlit Gaussians' colour against frame 0, from the
    object rendered at rest with unit gain and zero bias (rgb [h, w, 3], alpha [h, w])."""
    sel = (alpha > 0.95) & data.valid[0]
    if int(sel.sum()) < 20:
        return
    x, y = rgb[sel], data.frames[0][sel]
    for c in range(3):
        A = torch.stack([x[:, c], torch.ones_like(x[:, c])], 1)
        sol = torch.linalg.lstsq(A, y[:, c:c + 1]).solution[:, 0]
        data.gain[c], data.bias[c] = sol[0].clamp(0.3, 3.0), sol[1].clamp(-0.5, 0.5)


def project(data: MotionData, x: torch.Tensor) -> torch.Tensor:
    """World points [..., 3] -> full-image pixels [..., 2]."""
    xc = x @ data.T_cw[:3, :3].T + data.T_cw[:3, 3]
    uv = xc @ data.K_full.T
    return uv[..., :2] / uv[..., 2:].clamp_min(1e-6)


def track_loss(data: MotionData, t: int, R: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    vis = data.track_vis[t]
    if not bool(vis.any()):
        return torch.zeros(())
    x = data.track_x[vis] @ R.T + tr
    e = (project(data, x) - data.track_px[t, vis]).norm(dim=-1) / (
        data.config.track_sigma * data.diag_px)
    d = data.config.track_robust
    # Cauchy: a track that slid onto the hand or re-locked elsewhere stops pulling.
    return (d * d * torch.log1p((e / d) ** 2)).mean()


def track_losses(data: MotionData, R: torch.Tensor, tr: torch.Tensor,
                 frames: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`track_loss` of many frames at once: the part at R [K, 3, 3], tr [K, 3] on the
    ``frames`` [K] (default all T). Returns [K]; 0 where no track is seen."""
    t = torch.arange(data.num_frames) if frames is None else torch.as_tensor(frames)
    vis = data.track_vis[t]
    x = torch.einsum("kij,mj->kmi", R, data.track_x) + tr[:, None]
    px = torch.where(vis[..., None], data.track_px[t], 0.0)
    e = (project(data, x) - px).norm(dim=-1) / (data.config.track_sigma * data.diag_px)
    d = data.config.track_robust
    rho = torch.where(vis, d * d * torch.log1p((e / d) ** 2), 0.0)
    return rho.sum(1) / vis.sum(1).clamp_min(1)


def binding_losses(data: MotionData, R: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    """:func:`binding_loss` of the part at each of R [K, 3, 3], tr [K, 3]. Returns [K]."""
    if len(data.pairs) == 0:
        return torch.zeros(len(R))
    mi = torch.einsum("kij,pj->kpi", R, data.moving["means"][data.pairs[:, 0]]) + tr[:, None]
    sj = data.static["means"][data.pairs[:, 1]]
    return (((mi - sj).norm(dim=-1) - data.rest) / data.config.binding_sigma_m).pow(2).mean(1)


@torch.no_grad()
def track_residuals(data: MotionData, poses: np.ndarray) -> np.ndarray:
    """[M] each track's median reprojection error (pixels) over the frames it is seen on,
    its point moved by the part's motion poses [T, 4, 4] (NaN: never seen)."""
    P = torch.as_tensor(np.asarray(poses), dtype=torch.float32)
    x = torch.einsum("tij,mj->tmi", P[:, :3, :3], data.track_x) + P[:, None, :3, 3]
    err = (project(data, x) - data.track_px).norm(dim=-1).numpy()
    seen = data.track_vis.numpy().any(0)
    out = np.full(err.shape[1], np.nan)
    if seen.any():
        out[seen] = np.nanmedian(np.where(data.track_vis.numpy(), err, np.nan)[:, seen], axis=0)
    return out


def keep_tracks(data: MotionData, keep: np.ndarray) -> MotionData:
    """``data`` with only the tracks ``keep`` [M] bool, the motion centred on their mean."""
    k = torch.as_tensor(np.asarray(keep, bool))
    x = data.track_x[k]
    return replace(data, track_x=x, track_px=data.track_px[:, k], track_vis=data.track_vis[:, k],
                   centre=x.mean(0))


def binding_loss(data: MotionData, R: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    if len(data.pairs) == 0:
        return torch.zeros(())
    mi = data.moving["means"][data.pairs[:, 0]] @ R.T + tr
    sj = data.static["means"][data.pairs[:, 1]]
    return (((mi - sj).norm(dim=-1) - data.rest) / data.config.binding_sigma_m).pow(2).mean()


def smooth_loss(data: MotionData, xi: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    """L_s: change of xi [6] from ``anchor`` [6] (see :func:`smooth_anchor`)."""
    c = data.config
    d = xi - anchor
    return (d[..., :3] / c.smooth_sigma_rad).pow(2).sum(-1).mean() + \
        (d[..., 3:] / c.smooth_sigma_m).pow(2).sum(-1).mean()


def render_loss(data: MotionData, t: int, R: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    rgb, alpha, part, _ = render(data, R, tr)
    v = data.valid[t]
    if not bool(v.any()):
        return torch.zeros(())
    c = data.config
    shown = v & (alpha.detach() > 0.5)
    if c.render_background:
        # Composited over the background, the object is also compared where it should be and
        # is not rendered: a part placed wrong shows background where the video shows it.
        known = data.background_known & data.off_person[t]
        comp = torch.where(known[..., None], rgb + (1 - alpha[..., None]) * data.background, rgb)
        shown = shown | known
    else:
        comp = rgb
    colour = (comp - data.frames[t]).abs().mean(-1)
    l_rgb = colour[shown].mean() / c.rgb_sigma if bool(shown.any()) else torch.zeros(())
    if not bool(data.silhouette_frames[t]):
        return l_rgb
    l_sil = ((part - data.part_masks[t])[v] / c.silhouette_sigma).pow(2).mean()
    return l_rgb + l_sil


def smooth_weight(data: MotionData, t: int | None = None) -> float:
    """lambda_s as weighed against L_tr: SPEC's L_tr sums over the visible tracks, ours is their
    mean, so lambda_s is divided by their number (at frame t; None: the mean over frames >= 1).
    With none (or tracking off), lambda_s weighs against the other terms alone."""
    c = data.config
    if not (c.use_tracking and c.w_tracks > 0):
        return c.w_smooth
    vis = data.track_vis[t] if t is not None else data.track_vis[1:]
    n = float(vis.sum()) / (1 if t is not None else max(len(vis), 1))
    return c.w_smooth / max(n, 1.0)


def _extrapolate(xi: torch.Tensor, t: int) -> torch.Tensor:
    """Frame t >= 1 predicted at constant velocity from the solved frames xi [T, D] before it
    (frame 1 has only frame 0: its copy)."""
    prev = xi[t - 1]
    return prev + (prev - xi[t - 2]) if t >= 2 else prev.clone()


def smooth_anchor(data: MotionData, xi: torch.Tensor, t: int) -> torch.Tensor:
    """What L_s at frame t >= 1 pulls towards, from the solved frames xi [T, D] before t: the
    previous frame (``smooth_order`` 1) or the constant-velocity prediction (2)."""
    return _extrapolate(xi, t) if data.config.smooth_order == 2 else xi[t - 1].clone()


def frame_loss(data: MotionData, t: int, xi: torch.Tensor, anchor: torch.Tensor,
               with_render: bool, coupling=None) -> tuple[torch.Tensor, dict[str, float]]:
    """The per-frame objective at frame t for parameters xi [6] (plus ``coupling.dim``
    parameters of a coupled model, see :mod:`arthoi.stage1.joint_opt`); ``anchor`` [6+]:
    the smoothness term's reference (:func:`smooth_anchor`)."""
    c = data.config
    extra, xi = xi[6:], xi[:6]
    anchor = anchor[:6]
    R, tr = pose_matrices(xi, data.centre)
    terms = {}
    if coupling is not None:
        terms.update(coupling.loss(t, extra, R, tr))
    if c.use_tracking and c.w_tracks > 0:
        terms["tracks"] = c.w_tracks * track_loss(data, t, R, tr)
    if c.use_binding and c.w_binding > 0:
        terms["binding"] = c.w_binding * binding_loss(data, R, tr)
    terms["smooth"] = smooth_weight(data, t) * smooth_loss(data, xi, anchor)
    if with_render and c.use_rendering and c.w_rec > 0:
        terms["render"] = c.w_rec * render_loss(data, t, R, tr)
    total = sum(terms.values())
    return total, {k: float(v.detach()) for k, v in terms.items()}


def pnp_pose(data: MotionData, t: int, min_tracks: int = 6,
             reprojection_px: float = 2.0) -> np.ndarray | None:
    """The part's motion P_t [4, 4] (world to world, as :func:`pose_matrices`) at frame t from
    its visible tracks alone: RANSAC PnP (SQPnP, then refined on the inliers) of their frame-0
    world points ``track_x`` against their frame-t pixels, T_cw P_t being the camera pose PnP
    finds. None with fewer than ``min_tracks`` tracks or inliers (within
    ``reprojection_px``)."""
    import cv2

    vis = data.track_vis[t].numpy()
    if vis.sum() < min_tracks:
        return None
    X = data.track_x.numpy()[vis].astype(np.float64)
    uv = data.track_px[t].numpy()[vis].astype(np.float64)
    K = data.K_full.double().numpy()
    # SQPnP: a door's tracks are nearly coplanar, where EPnP and P3P flip the plane.
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(X, uv, K, None, iterationsCount=200,
                                                     reprojectionError=reprojection_px,
                                                     flags=cv2.SOLVEPNP_SQPNP)
        if not ok or inliers is None or len(inliers) < min_tracks:
            return None
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], K, None, rvec, tvec)
    except cv2.error:  # degenerate point sets (all on a line)
        return None
    M = np.eye(4)
    M[:3, :3] = cv2.Rodrigues(rvec)[0]
    M[:3, 3] = tvec[:, 0]
    return np.linalg.inv(data.T_cw.double().numpy()) @ M


def _lbfgs(loss_fn, x: torch.Tensor, iterations: int) -> torch.Tensor:
    x = x.clone().requires_grad_()
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=iterations, history_size=20,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-9,
                            tolerance_change=1e-12)

    def closure():
        opt.zero_grad()
        loss = loss_fn(x)
        loss.backward()
        return loss

    opt.step(closure)
    return x.detach()


@dataclass
class FrameMotion:
    """Per-frame result of :func:`solve_frames`.

    Attributes:
        xi: [T, 6] parameters (rotation vector, translation) about ``centre``.
        poses: [T, 4, 4] world-frame part motion relative to frame 0.
        terms: per frame, the final value of each loss term.
        coupled: [T, D] the coupled model's parameters (D = 0 without one).
    """

    xi: np.ndarray
    poses: np.ndarray
    terms: list[dict[str, float]]
    coupled: np.ndarray | None = None


def solve_frames(data: MotionData, with_render: bool = True,
                 render_frames: np.ndarray | None = None, coupling=None,
                 init: np.ndarray | None = None) -> FrameMotion:
    """Frame-by-frame solve (frame 0 is the identity), each warm-started from the previous
    frame extrapolated at constant velocity. The rendering loss is used on ``render_frames``
    ([T] bool; default all): frames where the part has not moved yet need none. A
    ``coupling`` adds its parameters and losses to every frame's (frame 0 included: the
    part stays at the identity there); its solution is in ``FrameMotion.coupled``. ``init``
    [T, 4, 4] poses start each frame instead of the extrapolation."""
    c = data.config
    T = data.num_frames
    dim = 6 + (coupling.dim if coupling is not None else 0)
    xi = torch.zeros(T, dim)
    if coupling is not None:
        def loss0(p):
            return frame_loss(data, 0, torch.cat([torch.zeros(6), p]), xi[0], False,
                              coupling)[0]
        xi[0, 6:] = _lbfgs(loss0, xi[0, 6:], max(c.track_iterations, 1))
    terms: list[dict[str, float]] = [{}]
    for t in range(1, T):
        prev = xi[t - 1]
        guess = _extrapolate(xi, t)
        anchor = smooth_anchor(data, xi, t)
        if init is not None:
            guess = prev.clone()
            guess[:6] = torch.as_tensor(xi_from_pose(init[t], data.centre.double().numpy()),
                                        dtype=torch.float32)
        x = guess
        if c.track_iterations:
            def lf(p):
                return frame_loss(data, t, p, anchor, False, coupling)[0]

            x = _lbfgs(lf, x, c.track_iterations)
            # The warm start follows a slow part; one that turns 10° a frame leaves its basin
            # (the fridge door's first motion settled on the wrong edge's hinge). A start from
            # the tracks alone is tried too, and the lower loss kept.
            pose = pnp_pose(data, t, c.pnp_min_tracks, c.pnp_reprojection_px) \
                if c.pnp_start and c.use_tracking else None
            if pose is not None:
                alt = guess.clone()
                alt[:6] = torch.as_tensor(xi_from_pose(pose, data.centre.double().numpy()),
                                          dtype=torch.float32)
                alt = _lbfgs(lf, alt, c.track_iterations)
                with torch.no_grad():
                    if float(lf(alt)) < float(lf(x)):
                        x = alt
        rendered = with_render and (render_frames is None or bool(render_frames[t]))
        if rendered and c.use_rendering and c.render_iterations:
            x = x.clone().requires_grad_()
            opt = torch.optim.Adam([x], lr=c.render_lr)
            for _ in range(c.render_iterations):
                opt.zero_grad()
                loss, _ = frame_loss(data, t, x, anchor, True, coupling)
                loss.backward()
                opt.step()
            x = x.detach()
        with torch.no_grad():
            _, tm = frame_loss(data, t, x, anchor, rendered, coupling)
        xi[t] = x
        terms.append(tm)
    R, tr = pose_matrices(xi[:, :6], data.centre)
    return FrameMotion(xi[:, :6].double().numpy(), to_matrix(R, tr), terms,
                       xi[:, 6:].double().numpy())
