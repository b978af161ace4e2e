"""A coarser level of detail of a Gaussian set: the Gaussians in each voxel merged into one.

Where a crop is rendered small (a pixel several millimetres wide on the object), thousands of
sub-pixel Gaussians cost binning and compositing work without changing the image much. Each
voxel's Gaussians, grouped also by the world axis their thinnest direction is closest to (a
slab's face and its edge stay apart), become one Gaussian whose mean and covariance are the
weighted mixture's (moment matching), weights opacity x footprint area (the product of the two
larger scales). Its colour is the weighted mean, its opacity the group's largest: a
surface's splats lie mostly side by side, and the merged footprint spans them at their own
opacity, not at that of their stack.
"""

from __future__ import annotations

import torch

from arthoi.render.gaussians import quat_to_rotmat


def merge_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                    opacities: torch.Tensor, colors: torch.Tensor, voxel: float
                    ) -> dict[str, torch.Tensor]:
    """Gaussians (any frame; [N, 3] means, [N, 4] w x y z quaternions, [N, 3] scales, [N]
    opacities, [N, 3] colours) merged per ``voxel``-sided cube (metres) of the same frame and
    per thinnest-axis class. Returns the merged set as a dict of the same keys ([M, ...],
    M <= N), in the input dtype; ``voxel`` <= 0 returns the input unchanged."""
    out = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors)
    if voxel <= 0 or len(means) == 0:
        return out
    from arthoi.geometry.transforms import quat_from_matrix

    dt = means.dtype
    m, s, o = means.double(), scales.double(), opacities.double()
    R = quat_to_rotmat(quats.double())  # [N, 3, 3], columns the Gaussian's axes
    thin = s.argmin(1)
    normal = R[torch.arange(len(R)), :, thin]  # [N, 3] the thinnest axis, world frame
    key = torch.cat([torch.floor(m / voxel).long(), normal.abs().argmax(1, keepdim=True)], 1)
    _, group = torch.unique(key, dim=0, return_inverse=True)
    M = int(group.max()) + 1

    def total(v):
        return torch.zeros((M,) + v.shape[1:], dtype=v.dtype).index_add_(0, group, v)

    w = o * s.prod(1) / s.gather(1, thin[:, None])[:, 0]
    W = total(w)
    mu = total(w[:, None] * m) / W[:, None]
    d = m - mu[group]
    cov = R @ torch.diag_embed(s ** 2) @ R.transpose(1, 2) + d[:, :, None] * d[:, None, :]
    cov = total(w[:, None, None] * cov) / W[:, None, None]
    col = total(w[:, None] * colors.double()) / W[:, None]
    op = torch.zeros(M, dtype=o.dtype).scatter_reduce_(0, group, o, "amax", include_self=False)
    var, V = torch.linalg.eigh(cov)
    V = V * torch.where(torch.linalg.det(V) < 0, -1.0, 1.0)[:, None, None]  # a rotation
    q = torch.as_tensor(quat_from_matrix(V.numpy()))
    return dict(means=mu.to(dt), quats=q.to(dt), scales=var.clamp_min(1e-12).sqrt().to(dt),
                opacities=op.to(dt), colors=col.to(colors.dtype))


__all__ = ["merge_gaussians"]
