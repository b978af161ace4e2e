"""Differentiable rendering of 3D Gaussians (functional, stateless).

- :func:`rasterize_gaussians`: the public renderer (tile-based pure PyTorch, or gsplat on CUDA).
- :func:`rasterize_gaussians_reference`: its dense, obviously correct twin, for tests.
- :func:`project_gaussians`: the EWA projection alone (means, covariances, depths in pixels).

See docs/rasteriser.md for the formulation, shapes, frames and measured performance.
"""

from arthoi.render.gaussians import (
    Projection,
    RenderOutput,
    eval_sh,
    project_gaussians,
    quat_to_rotmat,
    rasterize_gaussians,
)
from arthoi.render.reference import rasterize_gaussians_reference

__all__ = [
    "Projection",
    "RenderOutput",
    "eval_sh",
    "project_gaussians",
    "quat_to_rotmat",
    "rasterize_gaussians",
    "rasterize_gaussians_reference",
]
