"""Differentiable 3D Gaussian splatting rasteriser: tile-based, pure PyTorch, fast on CPU.

Formulation (Kerbl et al. 2023, the reference 3DGS renderer):

- Each Gaussian i has a world-frame mean mu_i, covariance Sigma_i = R_i S_i S_i^T R_i^T (R_i from
  its quaternion, w x y z, normalised here; S_i = diag(scales)), opacity o_i and colour c_i.
- EWA projection: with camera-frame mean t = R_cw mu + t_cw (OpenCV: x right, y down, z forward),
  the 2D covariance is J R_cw Sigma R_cw^T J^T + 0.3 I (the low-pass dilation, pixels^2), where J is
  the perspective Jacobian at t; as in the reference, x/z and y/z inside J are clamped to 1.3x the
  field of view so Gaussians far off-screen do not explode. Gaussians with z <= ``near`` are culled.
- Pixel (row i, col j) has its centre at image coordinates (j, i), where a camera-frame point
  projects to (fx x/z + cx, fy y/z + cy): the OpenCV convention of the scene format (SPEC §2).
  Internally K is shifted by half a pixel so the kernels (like gsplat) sample at j + 0.5, i + 0.5.
- At a pixel, alpha_i = min(0.99, o_i exp(-d_i^2 / 2)) with d_i the Mahalanobis distance of the
  pixel centre; the Gaussian contributes only where d_i < 3 (3-sigma extent) and
  o_i exp(-d_i^2 / 2) > 1/255. Contributions are composited front to back in order of camera-frame
  depth z_i: w_i = alpha_i prod_{j<i} (1 - alpha_j), stopping before the transmittance would fall
  below 1e-4 (early termination, as in the reference).
- Outputs: rgb = sum_i w_i c_i + (1 - alpha) background, alpha = sum_i w_i, and
  depth = sum_i w_i z_i, the *accumulated* (not normalised) depth; divide by alpha for the
  expected depth of the visible surface.

Speed: Gaussians are binned into square tiles (4x4 pixels by default) with vectorised ops and
an exact ellipse-tile test, each tile's list is depth-sorted, and tiles with similar list lengths
are processed together as padded [tiles, pixels, list] blocks, so the work follows the
footprints, not N x pixels. The compositing is a custom autograd Function with a hand-written
backward; the forward keeps each block's alpha and weights for it (recomputed instead beyond
512 MB, so memory stays bounded). It is tested against the dense reference in
``arthoi.render.reference`` (outputs and gradients) and with fp64 gradcheck.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from arthoi.errors import ArthoiError, ShapeError

ALPHA_MAX = 0.99  # per-Gaussian alpha clamp
ALPHA_MIN = 1.0 / 255.0  # contributions at or below this alpha are skipped
T_MIN = 1e-4  # early termination: stop before transmittance falls below this
SIGMA_CUTOFF = 3.0  # screen-space extent in standard deviations (Mahalanobis distance)
LOWPASS = 0.3  # dilation added to the 2D covariance (pixels^2)
NEAR = 0.01  # default near plane (metres)
FOV_CLAMP = 0.3  # Jacobian clamp: x/z limited to the frustum widened by 30% of tan(fov/2)

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)

# Padded blocks hold at most this many [pixel, Gaussian] entries (unless one tile's list alone is
# longer); at most 6 such float buffers are live at once, ~50 MB of workspace in float32.
_BLOCK_ELEMS = 1 << 21
_PAD_RATIO = 1.15  # tiles share a block when their list lengths are within this ratio
_SMALL_BLOCK = 1 << 16  # ... or while the padded block stays below this many entries
# The forward keeps each block's alpha and transmittance for the backward up to this size
# (else the backward recomputes them); 512^2 with 100k Gaussians needs about 0.3 GB.
_KEEP_BYTES = 1 << 29


@dataclass
class RenderOutput:
    """What :func:`rasterize_gaussians` returns (leading ``C`` only when cameras are batched).

    Attributes:
        rgb: [H, W, 3] or [C, H, W, 3] composited colour over the background.
        alpha: [H, W] or [C, H, W] accumulated opacity, 1 - final transmittance.
        depth: [H, W] or [C, H, W] accumulated camera-frame depth sum_i w_i z_i (metres), not
            normalised: ``depth / alpha`` is the expected depth where alpha > 0.
        features: [H, W, F] or [C, H, W, F] accumulated extra features sum_i w_i f_i (no
            background), or None when none were given.
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    features: torch.Tensor | None = None

    def unbatched(self, batched: bool) -> "RenderOutput":
        """Drop the leading camera dimension when the caller gave a single camera."""
        if batched:
            return self
        return RenderOutput(self.rgb[0], self.alpha[0], self.depth[0],
                            None if self.features is None else self.features[0])


@dataclass
class Projection:
    """Gaussians projected into C cameras (see :func:`project_gaussians`).

    Attributes:
        means2d: [C, N, 2] projected centres (u, v) in pixels, in the coordinates K defines.
        covs2d: [C, N, 3] dilated 2D covariance (xx, xy, yy), pixels^2.
        conics: [C, N, 3] its inverse (a, b, c): d^2 = a dx^2 + 2 b dx dy + c dy^2.
        depths: [C, N] camera-frame z (metres).
        visible: [C, N] bool, z > near (culled Gaussians carry finite placeholder values).
    """

    means2d: torch.Tensor
    covs2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    visible: torch.Tensor


@dataclass
class _Inputs:
    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4]
    scales: torch.Tensor  # [N, 3]
    opacities: torch.Tensor  # [N]
    colors: torch.Tensor  # [N, 3] rgb or [N, K, 3] SH
    K: torch.Tensor  # [C, 3, 3]
    T_cw: torch.Tensor  # [C, 4, 4]
    width: int
    height: int
    background: torch.Tensor  # [3]
    batched: bool
    features: torch.Tensor | None = None  # [N, F]


def _check_shape(t: torch.Tensor, name: str, shape: tuple[int, ...], expected: str) -> None:
    if tuple(t.shape) != shape:
        raise ShapeError(name, expected, tuple(t.shape))


def check_inputs(means, quats, scales, opacities, colors, K, T_cw, width, height,
                 background=None, features=None) -> _Inputs:
    """Validate and normalise the public arguments (shared by every backend).

    Raises:
        ShapeError: a tensor has the wrong shape.
        ArthoiError: non-tensor input, NaN/inf values, zero-norm quaternion, opacity outside
            [0, 1], non-pinhole K, non-positive image size, mixed devices.
    """
    named = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                 K=K, T_cw=T_cw)
    if background is not None:
        named["background"] = background
    if features is not None:
        named["features"] = features
    for name, t in named.items():
        if not isinstance(t, torch.Tensor):
            raise ArthoiError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    for v in (width, height):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0:
            raise ArthoiError(f"image size must be positive integers, got width={width!r}, "
                              f"height={height!r}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise ShapeError("means", "[N, 3]", tuple(means.shape))
    n = means.shape[0]
    _check_shape(quats, "quats", (n, 4), f"[N, 4] with N = {n}")
    _check_shape(scales, "scales", (n, 3), f"[N, 3] with N = {n}")
    _check_shape(opacities, "opacities", (n,), f"[N] with N = {n}")
    if features is not None and (features.ndim != 2 or features.shape[0] != n
                                 or features.shape[1] < 1):
        raise ShapeError("features", f"[N, F] with N = {n} and F >= 1", tuple(features.shape))
    if not (colors.ndim == 2 and tuple(colors.shape) == (n, 3)) and not (
            colors.ndim == 3 and colors.shape[0] == n and colors.shape[1] in (1, 4, 9, 16)
            and colors.shape[2] == 3):
        raise ShapeError("colors", f"[N, 3] rgb or [N, K, 3] SH with K in 1, 4, 9, 16 and N = {n}",
                         tuple(colors.shape))
    if K.ndim not in (2, 3) or tuple(K.shape[-2:]) != (3, 3):
        raise ShapeError("K", "[3, 3] or [C, 3, 3]", tuple(K.shape))
    if T_cw.ndim not in (2, 3) or tuple(T_cw.shape[-2:]) != (4, 4):
        raise ShapeError("T_cw", "[4, 4] or [C, 4, 4]", tuple(T_cw.shape))
    batched = K.ndim == 3 or T_cw.ndim == 3
    c = K.shape[0] if K.ndim == 3 else T_cw.shape[0] if T_cw.ndim == 3 else 1
    if T_cw.ndim == 3 and T_cw.shape[0] != c:
        raise ShapeError("T_cw", f"[C, 4, 4] with C = {c} (as K)", tuple(T_cw.shape))
    if c == 0:
        raise ShapeError("K", "[C, 3, 3] with C >= 1", tuple(K.shape))
    if background is None:
        background = torch.zeros(3, dtype=means.dtype, device=means.device)
    _check_shape(background, "background", (3,), "[3]")
    if not means.dtype.is_floating_point:
        raise ArthoiError(f"means must be a floating-point tensor, got {means.dtype}")
    dev = means.device
    for name, t in named.items():
        if t.device != dev:
            raise ArthoiError(f"{name} is on {t.device} but means is on {dev}")
    dt = means.dtype
    quats, scales, opacities, colors, K, T_cw, background = (
        t.to(dt) for t in (quats, scales, opacities, colors, K, T_cw, background))
    named.update(quats=quats, scales=scales, opacities=opacities, colors=colors, K=K, T_cw=T_cw,
                 background=background)
    if features is not None:
        features = named["features"] = features.to(dt)
    for name, t in named.items():
        if not bool(torch.isfinite(t).all()):
            raise ArthoiError(f"{name} contains NaN or infinite values")
    if n and bool((quats.detach().norm(dim=-1) == 0).any()):
        raise ArthoiError("quats has a zero-norm row; quaternions must be non-zero (w, x, y, z)")
    if n and bool(((opacities < 0) | (opacities > 1)).any()):
        raise ArthoiError("opacities must lie in [0, 1] (linear opacity, not logits)")
    K = K.expand(c, 3, 3) if K.ndim == 2 else K
    # OpenCV pixel centres (j, i) -> the kernels' half-integer centres (j + .5, i + .5).
    K = K + torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.0]], dtype=dt, device=dev)
    T_cw = T_cw.expand(c, 4, 4) if T_cw.ndim == 2 else T_cw
    Kd = K.detach()
    if bool((Kd[:, 0, 1] != 0).any() | (Kd[:, 1, 0] != 0).any()
            | (Kd[:, 2] != torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev)).any()
            | (Kd[:, 0, 0] <= 0).any() | (Kd[:, 1, 1] <= 0).any()):
        raise ArthoiError("K must be pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                          "with fx, fy > 0")
    return _Inputs(means, quats, scales, opacities, colors, K, T_cw, int(width), int(height),
                   background, batched, features)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[..., 4] quaternions (w, x, y, z), any non-zero norm -> [..., 3, 3] rotation matrices."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*quats.shape[:-1], 3, 3)


def eval_sh(coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics of degree sqrt(K) - 1 <= 3, the 3DGS convention.

    Args:
        coeffs: [..., K, 3] coefficients, K in 1, 4, 9, 16 (band-major, as ``f_dc`` then
            ``f_rest`` reshaped per band).
        dirs: [..., 3] unit viewing directions (world frame, camera centre -> Gaussian).
    Returns:
        [..., 3] sum_k Y_k(dir) coeffs_k; add 0.5 and clamp at 0 for the 3DGS colour.
    """
    k = coeffs.shape[-2]
    out = SH_C0 * coeffs[..., 0, :]
    if k == 1:
        return out
    x, y, z = (d[..., None] for d in dirs.unbind(-1))
    out = out - SH_C1 * y * coeffs[..., 1, :] + SH_C1 * z * coeffs[..., 2, :] \
        - SH_C1 * x * coeffs[..., 3, :]
    if k == 4:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * coeffs[..., 4, :] + SH_C2[1] * yz * coeffs[..., 5, :]
           + SH_C2[2] * (2 * zz - xx - yy) * coeffs[..., 6, :]
           + SH_C2[3] * xz * coeffs[..., 7, :] + SH_C2[4] * (xx - yy) * coeffs[..., 8, :])
    if k == 9:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * coeffs[..., 9, :]
            + SH_C3[1] * xy * z * coeffs[..., 10, :]
            + SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[..., 11, :]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[..., 12, :]
            + SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[..., 13, :]
            + SH_C3[5] * z * (xx - yy) * coeffs[..., 14, :]
            + SH_C3[6] * x * (xx - 3 * yy) * coeffs[..., 15, :])


def gaussian_colors(colors: torch.Tensor, means: torch.Tensor, T_cw: torch.Tensor) -> torch.Tensor:
    """Per-camera colour of each Gaussian.

    Args:
        colors: [N, 3] rgb (used as is) or [N, K, 3] SH coefficients.
        means: [N, 3] world frame.  T_cw: [C, 4, 4] world-to-camera.
    Returns:
        [C, N, 3]; for SH, max(0, 0.5 + SH(dir)) with dir from the camera centre to the mean.
    """
    c = T_cw.shape[0]
    if colors.ndim == 2:
        return colors.expand(c, *colors.shape)
    R, t = T_cw[:, :3, :3], T_cw[:, :3, 3]
    centres = -(R.transpose(1, 2) @ t[..., None])[..., 0]  # [C, 3] camera centres, world frame
    dirs = F.normalize(means[None] - centres[:, None], dim=-1)
    return torch.clamp_min(eval_sh(colors[None], dirs) + 0.5, 0.0)


def project_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                      K: torch.Tensor, T_cw: torch.Tensor, width: int, height: int,
                      near: float = NEAR) -> Projection:
    """EWA projection of 3D Gaussians into C pinhole cameras (differentiable).

    Args:
        means: [N, 3] world frame (metres).  quats: [N, 4] (w, x, y, z), any non-zero norm.
        scales: [N, 3] linear standard deviations along the Gaussian's axes (metres).
        K: [C, 3, 3] pinhole intrinsics (pixels).  T_cw: [C, 4, 4] world-to-camera, OpenCV.
        width, height: image size (pixels), used for the Jacobian's field-of-view clamp.
        near: Gaussians with camera-frame z <= near are marked invisible.
    Returns:
        :class:`Projection` with [C, N, ...] fields.
    """
    R_cw, t_cw = T_cw[:, :3, :3], T_cw[:, :3, 3]
    p = means[None] @ R_cw.transpose(1, 2) + t_cw[:, None]  # [C, N, 3] camera frame
    x, y, z = p.unbind(-1)
    visible = z > near
    # Culled Gaussians get z = 1 so no division below produces inf (and NaN gradients).
    z = torch.where(visible, z, torch.ones_like(z))
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    xz, yz = x / z, y / z
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    jx = torch.clamp(xz, -(cx / fx + FOV_CLAMP * tan_x), (width - cx) / fx + FOV_CLAMP * tan_x)
    jy = torch.clamp(yz, -(cy / fy + FOV_CLAMP * tan_y), (height - cy) / fy + FOV_CLAMP * tan_y)
    M = R_cw[:, None] @ (quat_to_rotmat(quats) * scales[:, None, :])[None]  # [C, N, 3, 3]
    # Rows of J M, with J = [[fx/z, 0, -fx jx/z], [0, fy/z, -fy jy/z]].
    r0 = (fx / z)[..., None] * (M[..., 0, :] - jx[..., None] * M[..., 2, :])
    r1 = (fy / z)[..., None] * (M[..., 1, :] - jy[..., None] * M[..., 2, :])
    sxx = (r0 * r0).sum(-1) + LOWPASS
    sxy = (r0 * r1).sum(-1)
    syy = (r1 * r1).sum(-1) + LOWPASS
    det = sxx * syy - sxy * sxy  # >= LOWPASS^2 > 0: the dilation keeps it positive definite
    conics = torch.stack([syy / det, -sxy / det, sxx / det], dim=-1)
    means2d = torch.stack([fx * xz + cx, fy * yz + cy], dim=-1)
    return Projection(means2d, torch.stack([sxx, sxy, syy], dim=-1), conics, z, visible)


# ----------------------------------------------------------------------------------------------
# Tile binning (no gradients): which Gaussians touch which tile, depth-sorted per tile.


@dataclass
class _TilePlan:
    tile: int
    ntx: int
    nty: int
    cams: int
    height: int
    width: int
    n_inst: int  # C * N instances; index n_inst is the padding "dummy"
    blocks: list  # [(tile ids [nt] long, instance lists [nt, L] long)]
    centres: torch.Tensor  # [C * nty * ntx, 2] tile centres (u, v) in pixels
    mono: torch.Tensor  # [P, 6] monomials (1, u, v, u^2, uv, v^2) of tile-local pixel centres


def _bin_tiles(means2d, covs2d, depths, visible, opacities, width, height, tile) -> _TilePlan:
    """Assign each visible (camera, Gaussian) instance to the tiles its cut-off ellipse touches.

    The ellipse {d^2 < d2max}, d2max = min(9, 2 ln(255 o)) (beyond it a contribution is either
    outside 3 sigma or below 1/255), has the exact bounding box |du| < sqrt(d2max sxx),
    |dv| < sqrt(d2max syy); the per-pixel test inside the blocks is exact, so this only has to
    be conservative. All inputs are detached: [C, N, 2], [C, N, 3], [C, N], [C, N], [N].
    """
    C, N = depths.shape
    dev = depths.device
    ntx, nty = -(-width // tile), -(-height // tile)
    ntiles = C * ntx * nty
    m2 = means2d.reshape(-1, 2).double()
    cov = covs2d.reshape(-1, 3).double()
    o = opacities.double().expand(C, N).reshape(-1)
    d2max = torch.clamp(2.0 * torch.log(255.0 * o.clamp_min(1e-30)), max=SIGMA_CUTOFF ** 2)
    vis = visible.reshape(-1) & (d2max > 0)
    d2max = d2max.clamp_min(0.0)
    ex = torch.sqrt(d2max * cov[:, 0]) * (1 + 1e-6) + 1e-3
    ey = torch.sqrt(d2max * cov[:, 2]) * (1 + 1e-6) + 1e-3
    # Pixel j covers the centre j + 0.5; keep pixels with |j + 0.5 - u| < ex.
    j0, j1 = torch.floor(m2[:, 0] - ex - 0.5), torch.ceil(m2[:, 0] + ex - 0.5)
    i0, i1 = torch.floor(m2[:, 1] - ey - 0.5), torch.ceil(m2[:, 1] + ey - 0.5)
    vis &= (j1 >= 0) & (j0 <= width - 1) & (i1 >= 0) & (i0 <= height - 1)
    inst = torch.nonzero(vis).squeeze(1)
    # Depth order first; the stable sort by tile below keeps each tile's list front to back.
    inst = inst[torch.argsort(depths.reshape(-1)[inst], stable=True)]
    tx0 = torch.div(j0[inst].clamp(0, width - 1), tile, rounding_mode="floor")
    tx1 = torch.div(j1[inst].clamp(0, width - 1), tile, rounding_mode="floor")
    ty0 = torch.div(i0[inst].clamp(0, height - 1), tile, rounding_mode="floor")
    ty1 = torch.div(i1[inst].clamp(0, height - 1), tile, rounding_mode="floor")
    nx = (tx1 - tx0 + 1).float()
    cnt = (nx * (ty1 - ty0 + 1).float()).long()
    total = int(cnt.sum())
    rep = torch.repeat_interleave(torch.arange(len(inst), device=dev), cnt)
    # Float arithmetic is exact here (values < 2^24) and much faster than int64 division.
    local = torch.arange(total, device=dev, dtype=torch.float32) \
        - (torch.cumsum(cnt, 0) - cnt).float().index_select(0, rep)
    nxr = nx.index_select(0, rep)
    row = torch.floor(local / nxr)
    tx = tx0.float().index_select(0, rep) + (local - row * nxr)
    ty = ty0.float().index_select(0, rep) + row
    # Exact culling: drop the bounding-box tiles that the cut-off ellipse misses (about 40% of
    # them for small footprints), using the minimum of d^2 over the tile's pixel centres.
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    ca, cb, cc = cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det
    cdet = ca * cc - cb * cb
    # 1-D gathers: index_select along dim 1 of a 2-D table takes a much slower path.
    gi = inst.index_select(0, rep)
    u, v, *coefs, dm = (t.float().index_select(0, gi) for t in (
        m2[:, 0], m2[:, 1], ca, cc, cb / cc, cb / ca, cdet / cc, cdet / ca, d2max))
    keep = _ellipse_meets_tile(tx * tile + 0.5 - u, ty * tile + 0.5 - v, tile, coefs, dm)
    tid = ((gi // N).float() * nty + ty) * ntx + tx
    keep = torch.nonzero(keep).squeeze(1)
    gi, tid = gi.index_select(0, keep), tid.index_select(0, keep)
    if ntiles > 1 << 24:
        raise ArthoiError(f"too many tiles ({ntiles}); use a larger tile_size or fewer cameras")
    # Radix sort cost grows with the key width: use the narrowest integer type that fits.
    key_t = torch.int16 if ntiles < 1 << 15 else torch.int32
    tid, perm = torch.sort(tid.to(key_t), stable=True)
    total = len(gi)
    pairs = torch.cat([gi.index_select(0, perm), torch.full((1,), C * N, dtype=torch.long,
                                                            device=dev)])
    counts = torch.bincount(tid.long(), minlength=ntiles)
    starts = torch.cumsum(counts, 0) - counts

    blocks = []
    active = torch.nonzero(counts).squeeze(1)
    if len(active):
        cnt_a = counts[active]
        order = torch.argsort(cnt_a, descending=True)
        active, cnt_list = active[order], cnt_a[order].tolist()
        P = tile * tile
        i = 0
        while i < len(cnt_list):
            L = cnt_list[i]
            max_tiles = max(1, _BLOCK_ELEMS // (P * L))
            j = i + 1
            # Tiles join while their lists are within the padding ratio, or while the block is
            # small anyway (fewer, larger ops: per-op overhead dominates small blocks).
            while j < len(cnt_list) and j - i < max_tiles and (
                    cnt_list[j] * _PAD_RATIO >= L or (j - i + 1) * P * L <= _SMALL_BLOCK):
                j += 1
            tiles = active[i:j]
            ar = torch.arange(L, device=dev)
            pos = torch.where(ar < counts[tiles, None], starts[tiles, None] + ar, total)
            blocks.append((tiles, pairs.index_select(0, pos.reshape(-1)).view(j - i, L)))
            i = j

    t = torch.arange(ntiles, device=dev) % (ntx * nty)
    centres = torch.stack([(t % ntx) * tile + 0.5 * tile, (t // ntx) * tile + 0.5 * tile], -1)
    p = torch.arange(tile * tile, device=dev)
    u = (p % tile).double() + 0.5 - 0.5 * tile
    v = (p // tile).double() + 0.5 - 0.5 * tile
    mono = torch.stack([torch.ones_like(u), u, v, u * u, u * v, v * v], -1)
    return _TilePlan(tile, ntx, nty, C, height, width, C * N, blocks,
                     centres.to(means2d.dtype), mono.to(means2d.dtype))


def _ellipse_meets_tile(x0, y0, tile, coefs, d2max) -> torch.Tensor:
    """[M] bool: may {d^2 < d2max} of a pair's Gaussian contain a pixel centre of its tile?

    x0, y0: [M] offsets (pixels) of the tile's first pixel centre from the Gaussian's mean;
    coefs: [6, M] (a, c, b/c, b/a, det/c, det/a) of its conic [[a, b], [b, c]]; d2max: [M].
    The minimum of the convex quadratic d^2 over the rectangle spanned by the tile's pixel
    centres is 0 if the mean is inside; otherwise it lies on an edge that faces the mean, i.e.
    on the column dx = clamp(0, x0, x1) or the row dy = clamp(0, y0, y1) (a non-facing one of
    these crosses the rectangle, so it never undercuts the minimum). Along the column,
    d^2 = c (dy + dx b/c)^2 + dx^2 det/c is minimised by clamping dy, and likewise along the row;
    the sums of squares need no cancellation, so float32 with a tiny margin is conservative.
    """
    a, c, b_c, b_a, det_c, det_a = coefs
    x1, y1 = x0 + (tile - 1), y0 + (tile - 1)
    q = []
    # In-place ops: these arrays have one entry per candidate pair, and allocations dominate.
    for lo, hi, olo, ohi, k, diag, k_det in ((x0, x1, y0, y1, b_c, c, det_c),
                                            (y0, y1, x0, x1, b_a, a, det_a)):
        d = torch.minimum(lo.clamp_min(0.0), hi)  # the facing column (row) offset
        s = d * k
        e = torch.clamp(s.neg(), olo, ohi).add_(s)  # clamped 1-D minimiser minus the free one
        q.append(e.mul_(e).mul_(diag).add_(d.mul_(d).mul_(k_det)))
    return torch.minimum(q[0], q[1], out=q[0]) < d2max * (1 + 1e-5) + 1e-5


# ----------------------------------------------------------------------------------------------
# Compositing blocks: a custom autograd Function with a hand-written backward.


def _block_lists(pk: torch.Tensor, idx: torch.Tensor, centres: torch.Tensor):
    """Gather a block's per-list values, [nt, L] each, with means relative to the tile centres.

    Args: pk [8, I + 1] instance table (see :func:`_pack`), idx [nt, L], centres [nt, 2].
    Returns (ux, uy, a, b, c, pthr, o, kk, a ux + b uy, b ux + c uy).
    """
    nt, L = idx.shape
    flat = idx.reshape(-1)
    # 1-D gathers: index_select along dim 1 of a 2-D table takes a much slower path.
    mx, my, a, b, c, pthr, o, kk = (row.index_select(0, flat).view(nt, L) for row in pk)
    ux = mx - centres[:, 0, None]
    uy = my - centres[:, 1, None]
    return ux, uy, a, b, c, pthr, o, kk, a * ux + b * uy, b * ux + c * uy


def _block_coefs(lists) -> torch.Tensor:
    """[nt, 6, L] coefficients with power - pthr = mono(u, v) . coef at tile-local pixel (u, v),
    mono = (1, u, v, u^2, uv, v^2): expanding the quadratic per list entry turns the whole
    [tiles, P, L] evaluation into one batched matmul. Tile-local positions keep the expanded
    terms small (float32-safe)."""
    ux, uy, a, b, c, pthr, _, _, aux_buy, bux_cuy = lists
    c0 = -0.5 * (ux * aux_buy + uy * bux_cuy) - pthr
    return torch.stack([c0, aux_buy, bux_cuy, -0.5 * a, -b, -0.5 * c], dim=1)


def _block_forward(coef, mono, kk, alpha, w, T_excl):
    """Fill a block's alpha [nt, P, L] (every cut-off applied), weights w = alpha T_excl and
    exclusive transmittance T_excl (all [nt, P, L]); returns w."""
    nt, P, _ = alpha.shape
    torch.bmm(mono.expand(nt, P, 6), coef, out=alpha)  # s = power - pthr
    # exp of s <= -88 underflows through float32 denormals, which is ~100x slower: clamp first.
    alpha.clamp_min_(-80.0).exp_()
    F.threshold_(alpha, 1.0, 0.0)  # exp(s) <= 1, s <= 0: outside 3 sigma or alpha <= 1/255
    alpha.mul_(kk[:, None, :]).clamp_max_(ALPHA_MAX)  # o exp(power) = kk exp(s)
    T_excl[..., 0] = 1.0
    torch.sub(1.0, alpha[..., :-1], out=T_excl[..., 1:])
    T_excl.cumprod_(-1)
    T_final = T_excl[..., -1] * (1.0 - alpha[..., -1])  # [nt, P]
    dead = T_final <= T_MIN
    if bool(dead.any()):
        # The reference stops before T would fall below 1e-4: zero alpha from there on. Only
        # the pixels that terminate are touched. T_excl past that point is left as computed:
        # it only ever multiplies a zero alpha.
        ti, pi = dead.nonzero(as_tuple=True)
        T_incl = torch.cat([T_excl[ti, pi, 1:], T_final[ti, pi, None]], dim=-1)
        alpha[ti, pi] = alpha[ti, pi] * (T_incl > T_MIN)
    return torch.mul(alpha, T_excl, out=w)


class _Composite(torch.autograd.Function):
    """[I, ...] projected instances -> [C, H, W, F + 1] accumulated (features, alpha)."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, plan: _TilePlan):
        ctx.plan = plan
        ctx.save_for_backward(means2d, conics, opacities, feats)
        pk, f1 = _pack(means2d, conics, opacities, feats)
        P = plan.tile * plan.tile
        out = torch.zeros(plan.cams * plan.nty * plan.ntx, P, f1.shape[1], dtype=f1.dtype,
                          device=f1.device)
        # Keep alpha and w for the backward when they fit, else it recomputes them.
        total = sum(idx.numel() * P for _, idx in plan.blocks)
        keep = any(ctx.needs_input_grad[:4]) and 2 * total * f1.element_size() <= _KEEP_BYTES
        ws = _workspace(plan, 1 if keep else 3, f1)
        ctx.kept = []
        for tiles, idx in plan.blocks:
            nt, L = idx.shape
            lists = _block_lists(pk, idx, plan.centres[tiles])
            if keep:
                alpha, w = (torch.empty(nt, P, L, dtype=f1.dtype, device=f1.device)
                            for _ in range(2))
                ctx.kept.append((alpha, w))
            else:
                alpha, w = _views(ws[1:], nt, P, L)
            _block_forward(_block_coefs(lists), plan.mono, lists[7], alpha, w,
                           _views(ws, nt, P, L)[0])
            out[tiles] = torch.bmm(w, f1.index_select(0, idx.reshape(-1)).view(nt, L, -1))
        return _tiles_to_image(out, plan)

    @staticmethod
    def backward(ctx, g_img):
        plan = ctx.plan
        means2d, conics, opacities, feats = ctx.saved_tensors
        pk, f1 = _pack(means2d, conics, opacities, feats)
        P = plan.tile * plan.tile
        g_tiles = _image_to_tiles(g_img.to(f1.dtype), plan)
        g_pk = torch.zeros(plan.n_inst + 1, 6, dtype=f1.dtype, device=f1.device)
        g_f = torch.zeros_like(f1)
        ws = _workspace(plan, 4 if ctx.kept else 6, f1)
        mono_t = plan.mono.t().contiguous()
        for b, (tiles, idx) in enumerate(plan.blocks):
            nt, L = idx.shape
            q, suf, r, g_pow, *rest = _views(ws, nt, P, L)
            lists = _block_lists(pk, idx, plan.centres[tiles])
            ux, uy, a, b_, c, _, o, kk, aux_buy, bux_cuy = lists
            if ctx.kept:
                alpha, w = ctx.kept[b]
            else:
                alpha, w = rest
                _block_forward(_block_coefs(lists), plan.mono, kk, alpha, w, q)
            gt = g_tiles[tiles]  # [nt, P, F + 1]
            fb = f1.index_select(0, idx.reshape(-1)).view(nt, L, -1)  # [nt, L, F + 1]
            g_f.index_add_(0, idx.reshape(-1),
                           torch.bmm(w.transpose(1, 2), gt).reshape(-1, fb.shape[-1]))
            torch.bmm(gt, fb.transpose(1, 2), out=q)  # dL/dw_i at each pixel
            q.mul_(w)
            # With T_i = prod_{j<i} (1 - alpha_j) and w_i = alpha_i T_i:
            # alpha_i dL/dalpha_i = w_i gw_i - (sum_{j>i} w_j gw_j) alpha_i / (1 - alpha_i).
            torch.cumsum(q, -1, out=suf)
            torch.sub(suf[..., -1:], suf, out=suf)
            torch.sub(1.0, alpha, out=r)
            torch.div(alpha, r, out=r)
            torch.sub(q, suf.mul_(r), out=g_pow)  # d alpha/d power = alpha: this is dL/dpower
            G = torch.matmul(mono_t, g_pow)  # [nt, 6, L] gradients of the coefficients
            hot = torch.nonzero(o.reshape(-1) > ALPHA_MAX).squeeze(1)
            if len(hot):
                # Clamped alphas (== 0.99) pass no gradient. Only opacities > 0.99 can clamp, so
                # only their (few) columns are gathered, and their clamped part is taken off G.
                ti, li = hot // L, hot % L
                flat = ((ti * (P * L) + li)[:, None] + torch.arange(P, device=li.device) * L)
                flat = flat.reshape(-1)
                clamped = alpha.reshape(-1).index_select(0, flat) >= ALPHA_MAX
                g_cl = (g_pow.reshape(-1).index_select(0, flat) * clamped).view(-1, P)
                G.transpose(1, 2).index_put_((ti, li), -(g_cl @ plan.mono), accumulate=True)
            G0, G1, G2, G3, G4, G5 = G.unbind(1)  # each [nt, L]
            grads = torch.stack([
                G1 * a + G2 * b_ - G0 * aux_buy,
                G1 * b_ + G2 * c - G0 * bux_cuy,
                ux * (G1 - 0.5 * G0 * ux) - 0.5 * G3,
                G1 * uy + G2 * ux - G0 * ux * uy - G4,
                uy * (G2 - 0.5 * G0 * uy) - 0.5 * G5,
                G0 / o,  # alpha = o exp(power): d alpha / d o = alpha / o
            ], dim=-1)
            g_pk.index_add_(0, idx.reshape(-1), grads.reshape(-1, 6))
        I = plan.n_inst
        return (g_pk[:I, 0:2], g_pk[:I, 2:5], g_pk[:I, 5], g_f[:I, :-1], None)


def _views(ws: list[torch.Tensor], nt: int, P: int, L: int) -> list[torch.Tensor]:
    return [w[:nt * P * L].view(nt, P, L) for w in ws]


def _pack(means2d, conics, opacities, feats):
    """Instance tables with a zero-contribution dummy row appended (the lists' padding).

    Returns pk [8, I + 1] rows (u, v, a, b, c, pthr, o, kk) where a pixel counts iff
    power > pthr = max(-4.5, -ln(255 o)) and then alpha = kk exp(power - pthr), kk = o e^pthr;
    and f1 [I + 1, F + 1], the features with a ones column (which accumulates alpha).
    """
    dt, dev = feats.dtype, feats.device
    o = opacities.clamp_min(ALPHA_MIN)  # culled instances never reach a block
    pthr = torch.clamp_min(-torch.log(255.0 * o), -0.5 * SIGMA_CUTOFF ** 2)
    pk = torch.cat([means2d.t(), conics.t(), pthr[None], o[None], (o * torch.exp(pthr))[None]])
    dummy = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 1e4, 1.0, 0.0], dtype=dt, device=dev)
    pk = torch.cat([pk, dummy[:, None]], dim=1)
    f1 = torch.cat([feats, torch.ones_like(feats[:, :1])], dim=1)
    f1 = torch.cat([f1, torch.zeros_like(f1[:1])])
    return pk.detach().contiguous(), f1.detach()


def _workspace(plan: _TilePlan, k: int, like: torch.Tensor) -> list[torch.Tensor]:
    """k flat buffers sized for the largest block, reused by every block of this call."""
    P = plan.tile * plan.tile
    n = max((idx.numel() * P for _, idx in plan.blocks), default=0)
    return [torch.empty(n, dtype=like.dtype, device=like.device) for _ in range(k)]


def _tiles_to_image(t: torch.Tensor, plan: _TilePlan) -> torch.Tensor:
    """[C * nty * ntx, P, F] -> [C, H, W, F]."""
    s = plan.tile
    img = t.view(plan.cams, plan.nty, plan.ntx, s, s, -1).permute(0, 1, 3, 2, 4, 5)
    img = img.reshape(plan.cams, plan.nty * s, plan.ntx * s, -1)
    return img[:, :plan.height, :plan.width]


def _image_to_tiles(img: torch.Tensor, plan: _TilePlan) -> torch.Tensor:
    """[C, H, W, F] -> [C * nty * ntx, P, F] (zero-padded to whole tiles)."""
    s = plan.tile
    img = F.pad(img, (0, 0, 0, plan.ntx * s - plan.width, 0, plan.nty * s - plan.height))
    t = img.view(plan.cams, plan.nty, s, plan.ntx, s, -1).permute(0, 1, 3, 2, 4, 5)
    return t.reshape(plan.cams * plan.nty * plan.ntx, s * s, -1)


# ----------------------------------------------------------------------------------------------
# Public API.


def rasterize_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                        opacities: torch.Tensor, colors: torch.Tensor, K: torch.Tensor,
                        T_cw: torch.Tensor, width: int, height: int,
                        background: torch.Tensor | None = None, *,
                        features: torch.Tensor | None = None, near: float = NEAR,
                        backend: str = "auto", tile_size: int = 4) -> RenderOutput:
    """Render 3D Gaussians into one or C pinhole cameras; differentiable w.r.t. every tensor.

    Convention: world frame in metres; ``T_cw`` world-to-camera, OpenCV camera (x right, y
    down, z forward); pixel (i, j) has its centre at (j, i) (OpenCV); quaternions (w, x, y, z).

    Args:
        means: [N, 3] Gaussian centres, world frame (metres).
        quats: [N, 4] rotations (w, x, y, z), normalised internally (any non-zero norm).
        scales: [N, 3] linear standard deviations along the rotated axes (metres), not log.
        opacities: [N] linear opacity in [0, 1], not logits.
        colors: [N, 3] rgb, or [N, K, 3] SH coefficients (K = 1, 4, 9, 16; colour
            max(0, 0.5 + SH(view direction)) as in 3DGS).
        K: [3, 3] or [C, 3, 3] pinhole intrinsics (pixels).
        T_cw: [4, 4] or [C, 4, 4] world-to-camera extrinsics.
        width, height: image size in pixels (> 0).
        background: [3] colour behind the Gaussians (default black).
        features: [N, F] extra per-Gaussian channels (labels, ids) composited like colour,
            in the same pass (no background); returned as ``RenderOutput.features``.
        near: Gaussians with camera-frame depth <= near are culled.
        backend: "torch" (this module), "gsplat" (CUDA, needs the ``gsplat`` extra), or "auto"
            (gsplat for CUDA tensors when it is installed, else torch).
        tile_size: tile side in pixels for the torch backend (4 is fastest on CPU).
    Returns:
        :class:`RenderOutput`; a leading C dimension when K or T_cw is batched. A camera that
        sees no Gaussian (e.g. all behind it) gives the background, alpha 0 and depth 0.
    Raises:
        ShapeError, ArthoiError: see :func:`check_inputs`; unknown or unavailable backend.
    """
    if backend not in ("auto", "torch", "gsplat"):
        raise ArthoiError(f"backend must be 'auto', 'torch' or 'gsplat', got {backend!r}")
    inp = check_inputs(means, quats, scales, opacities, colors, K, T_cw, width, height,
                       background, features)
    if backend == "gsplat" or (backend == "auto" and inp.means.is_cuda):
        from arthoi.render import gsplat_backend

        if backend == "gsplat" or gsplat_backend.available():
            return gsplat_backend.rasterize(inp, near=near)
    if not isinstance(tile_size, int) or tile_size < 1:
        raise ArthoiError(f"tile_size must be a positive integer, got {tile_size!r}")
    return _rasterize_torch(inp, near, tile_size)


def _rasterize_torch(inp: _Inputs, near: float, tile: int) -> RenderOutput:
    C, N = inp.K.shape[0], inp.means.shape[0]
    proj = project_gaussians(inp.means, inp.quats, inp.scales, inp.K, inp.T_cw, inp.width,
                             inp.height, near)
    rgb = gaussian_colors(inp.colors, inp.means, inp.T_cw)  # [C, N, 3]
    parts = [rgb, proj.depths[..., None]]
    if inp.features is not None:
        parts.append(inp.features.expand(C, N, inp.features.shape[1]))
    feats = torch.cat(parts, dim=-1)
    feats = feats.reshape(C * N, feats.shape[-1])
    opac = inp.opacities.expand(C, N).reshape(C * N)
    plan = _bin_tiles(proj.means2d.detach(), proj.covs2d.detach(), proj.depths.detach(),
                      proj.visible, inp.opacities.detach(), inp.width, inp.height, tile)
    acc = _Composite.apply(proj.means2d.reshape(C * N, 2), proj.conics.reshape(C * N, 3), opac,
                           feats, plan)  # [C, H, W, 5 + F]: rgb, depth, features, alpha
    alpha = acc[..., -1]
    rgb = acc[..., :3] + (1.0 - alpha)[..., None] * inp.background
    extra = None if inp.features is None else acc[..., 4:-1]
    return RenderOutput(rgb=rgb, alpha=alpha, depth=acc[..., 3],
                        features=extra).unbatched(inp.batched)
