"""Dense reference twin of :func:`arthoi.render.rasterize_gaussians`: obviously correct, slow.

Every visible Gaussian is evaluated at every pixel, Gaussians are sorted by depth once per camera,
and compositing is a plain cumulative product, all through PyTorch autograd. The projection is
written independently of the fast path (explicit 3x3 matrices, Rodrigues-form rotation,
``torch.linalg.inv``), and the cut-offs are the same constants: alpha clamp 0.99, skip alpha at or
below 1/255, 3-sigma extent, early termination before transmittance falls below 1e-4, near-plane
culling. Tests compare the fast path's outputs and gradients against this module.

Memory: pixels are processed in chunks and, when gradients are needed, each chunk is recomputed
in the backward and differentiated there by autograd (a checkpoint), so the peak is a few buffers
of one chunk; the cost stays N x pixels (about 1e3x slower than the fast path).
"""

from __future__ import annotations

import torch

from arthoi.render.gaussians import (ALPHA_MAX, ALPHA_MIN, FOV_CLAMP, LOWPASS, NEAR, SIGMA_CUTOFF,
                                     T_MIN, RenderOutput, check_inputs, gaussian_colors)


def _rotation(quats: torch.Tensor) -> torch.Tensor:
    """[N, 4] (w, x, y, z) -> [N, 3, 3] via R = I + 2 w [v]x + 2 [v]x^2 of the unit quaternion."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, v = q[:, 0], q[:, 1:]
    zero = torch.zeros_like(w)
    vx = torch.stack([zero, -v[:, 2], v[:, 1], v[:, 2], zero, -v[:, 0], -v[:, 1], v[:, 0], zero],
                     dim=-1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    return eye + 2 * w[:, None, None] * vx + 2 * vx @ vx


def _composite_pixels(pix, mean2d, conic, opac, rgb, depth):
    """[p, 2] pixel centres vs n depth-sorted Gaussians -> ([p, 3] rgb, [p] depth, [p] alpha)."""
    dx = pix[:, None, 0] - mean2d[None, :, 0]  # [p, n]
    dy = pix[:, None, 1] - mean2d[None, :, 1]
    a, b, c = conic[:, 0, 0], conic[:, 0, 1], conic[:, 1, 1]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy  # -d^2 / 2
    # The floor only keeps exp out of float32 underflow (very slow); such entries are cut below.
    raw = opac[None] * torch.exp(power.clamp_min(-50.0))
    keep = (power > -0.5 * SIGMA_CUTOFF ** 2) & (raw > ALPHA_MIN)
    alpha = torch.clamp(raw, max=ALPHA_MAX) * keep
    with torch.no_grad():  # early termination is a hard cut-off: a mask, not differentiated
        alive = torch.cumprod(1 - alpha, dim=1) > T_MIN
    alpha = alpha * alive
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), dim=1)
    w = alpha * T
    return w @ rgb, w @ depth, w.sum(1)


class _Chunked(torch.autograd.Function):
    """:func:`_composite_pixels` over pixel chunks, checkpointed: the forward keeps no
    intermediates, the backward recomputes each chunk and differentiates it with autograd.
    (torch.utils.checkpoint's non-reentrant mode measured about 5x this peak memory here, and
    its reentrant mode does not support torch.autograd.grad.)"""

    @staticmethod
    def forward(ctx, pix, chunk, *args):
        ctx.chunk = chunk
        ctx.save_for_backward(pix, *args)
        rgb, depth = args[3], args[4]
        outs = (rgb.new_empty(len(pix), 3), depth.new_empty(len(pix), 1), rgb.new_empty(len(pix)))
        # Written in place: keeping per-chunk results alive between the large temporaries
        # fragments the heap (RSS grew by ~10 MB per chunk).
        for s in range(0, len(pix), chunk):
            for out, v in zip(outs, _composite_pixels(pix[s:s + chunk], *args)):
                out[s:s + chunk] = v
        return outs

    @staticmethod
    def backward(ctx, *g_out):
        pix, *args = ctx.saved_tensors
        args = [a.detach().requires_grad_(a.dtype.is_floating_point) for a in args]
        grads = [torch.zeros_like(a) for a in args]
        c = ctx.chunk
        for s in range(0, len(pix), c):
            with torch.enable_grad():
                outs = _composite_pixels(pix[s:s + c], *args)
            for acc, g in zip(grads, torch.autograd.grad(
                    outs, args, [g[s:s + c] for g in g_out], allow_unused=True)):
                if g is not None:
                    acc += g
        return (None, None, *grads)


def rasterize_gaussians_reference(means, quats, scales, opacities, colors, K, T_cw, width: int,
                                  height: int, background=None, *, near: float = NEAR,
                                  pixel_chunk: int | None = None) -> RenderOutput:
    """Dense reference renderer; same arguments, conventions and outputs as
    :func:`arthoi.render.rasterize_gaussians`. ``pixel_chunk`` pixels are evaluated at once
    (default: about 2M pixel-Gaussian entries per chunk, the fastest size on CPU)."""
    inp = check_inputs(means, quats, scales, opacities, colors, K, T_cw, width, height,
                       background)
    dt, dev = inp.means.dtype, inp.means.device
    H, W = inp.height, inp.width
    ii, jj = torch.meshgrid(torch.arange(H, dtype=dt, device=dev),
                            torch.arange(W, dtype=dt, device=dev), indexing="ij")
    pix = torch.stack([jj + 0.5, ii + 0.5], -1).reshape(-1, 2)
    rgb_all = gaussian_colors(inp.colors, inp.means, inp.T_cw)  # [C, N, 3]
    cov3 = _rotation(inp.quats) @ torch.diag_embed(inp.scales ** 2) \
        @ _rotation(inp.quats).transpose(1, 2)
    outs = []
    for c in range(inp.K.shape[0]):
        Kc, R, t = inp.K[c], inp.T_cw[c, :3, :3], inp.T_cw[c, :3, 3]
        p = inp.means @ R.T + t
        sel = torch.nonzero(p[:, 2] > near).squeeze(1)
        sel = sel[torch.argsort(p[sel, 2].detach(), stable=True)]  # front to back
        p = p[sel]
        x, y, z = p.unbind(-1)
        fx, fy, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]
        limx = (cx / fx + FOV_CLAMP * 0.5 * W / fx, (W - cx) / fx + FOV_CLAMP * 0.5 * W / fx)
        limy = (cy / fy + FOV_CLAMP * 0.5 * H / fy, (H - cy) / fy + FOV_CLAMP * 0.5 * H / fy)
        tx = torch.maximum(torch.minimum(x / z, limx[1]), -limx[0]) * z
        ty = torch.maximum(torch.minimum(y / z, limy[1]), -limy[0]) * z
        zero = torch.zeros_like(z)
        J = torch.stack([fx / z, zero, -fx * tx / z ** 2, zero, fy / z, -fy * ty / z ** 2],
                        -1).reshape(-1, 2, 3)
        cov2 = J @ R @ cov3[sel] @ R.T @ J.transpose(1, 2) \
            + LOWPASS * torch.eye(2, dtype=dt, device=dev)
        conic = torch.linalg.inv(cov2)
        uvw = p @ Kc.T
        mean2d = uvw[:, :2] / uvw[:, 2:]
        args = (mean2d, conic, inp.opacities[sel], rgb_all[c, sel], z[:, None])
        chunk = pixel_chunk or max(1, (1 << 21) // max(1, len(sel)))
        rgb, depth, alpha = _Chunked.apply(pix, chunk, *args)
        rgb = rgb + (1 - alpha)[:, None] * inp.background
        outs.append((rgb.reshape(H, W, 3), alpha.reshape(H, W), depth.reshape(H, W)))
    rgb, alpha, depth = (torch.stack(v) for v in zip(*outs))
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth).unbatched(inp.batched)
