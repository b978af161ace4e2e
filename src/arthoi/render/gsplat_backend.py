"""Optional CUDA path: the same API rendered by gsplat (``pip install 'arthoi[gsplat]'``).

Imported lazily by :func:`arthoi.render.rasterize_gaussians`; importing arthoi never imports
gsplat. gsplat implements the same 3DGS formulation (EWA with 0.3 px dilation, 1/255 skip,
T < 1e-4 termination, pixel centres at +0.5 (check_inputs shifts K), accumulated depth for render mode "D"), with two
small differences from the torch backend: it clamps alpha at 0.999 instead of 0.99, and it
bounds footprints by a 3-sigma square from the largest eigenvalue rather than by a per-pixel
3-sigma Mahalanobis test. Parity is therefore close, not exact (see tests/test_raster.py).
"""

from __future__ import annotations

import math

import torch

from arthoi.errors import ArthoiError
from arthoi.render.gaussians import LOWPASS, RenderOutput, _Inputs, gaussian_colors


def available() -> bool:
    """True when gsplat imports and a CUDA device is present."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def rasterize(inp: _Inputs, near: float) -> RenderOutput:
    """Render validated inputs (see :func:`arthoi.render.gaussians.check_inputs`) with gsplat."""
    if not inp.means.is_cuda:
        raise ArthoiError("backend='gsplat' needs CUDA tensors; use backend='torch' on CPU")
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise ArthoiError("backend='gsplat' needs the gsplat package: "
                          "pip install 'arthoi[gsplat]'") from exc
    sh_degree = None if inp.colors.ndim == 2 else int(round(math.sqrt(inp.colors.shape[1]))) - 1
    colors = inp.colors
    if inp.features is not None:
        # Extra channels ride along with the colour (evaluated here when it is SH).
        C, N = inp.T_cw.shape[0], inp.means.shape[0]
        rgb = gaussian_colors(inp.colors, inp.means, inp.T_cw)
        colors = torch.cat([rgb, inp.features.expand(C, N, -1)], dim=-1)
        sh_degree = None
    renders, alphas, _ = rasterization(
        means=inp.means, quats=inp.quats, scales=inp.scales, opacities=inp.opacities,
        colors=colors, viewmats=inp.T_cw, Ks=inp.K, width=inp.width, height=inp.height,
        near_plane=near, eps2d=LOWPASS, sh_degree=sh_degree, packed=False,
        render_mode="RGB+D", rasterize_mode="classic")
    alpha = alphas[..., 0]
    # Background composited here (not by gsplat) so it never leaks into the depth channel.
    rgb = renders[..., :3] + (1.0 - alpha)[..., None] * inp.background
    extra = None if inp.features is None else renders[..., 3:-1]
    return RenderOutput(rgb=rgb, alpha=alpha, depth=renders[..., -1],
                        features=extra).unbatched(inp.batched)
