"""Signed distance to the reconstructed object at any joint state, differentiable in the query.

Each part (static, moving) is sampled once on a regular grid in its own frame (the world frame
of the initial state) with libigl's fast winding number for the sign, so open or overlapping
meshes still have a sensible inside. At a frame, a query x is looked up in the static grid
directly and in the moving grid at P(t)^-1 x (trilinear, through ``grid_sample``); the object's
distance is the smaller. Outside a grid the distance to the grid's box is added to the
boundary value, so far points read as far and positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


def mesh_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
                         ) -> np.ndarray:
    """Exact signed distance [M] (metres, negative inside) of points [M, 3] to a triangle mesh
    (libigl; sign by the fast winding number). The slow, obviously correct reference of the
    grid lookup."""
    import igl

    d, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(points, np.float64), np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    return np.asarray(d, np.float64)


@dataclass
class GridSDF:
    """A signed distance field sampled on a regular grid.

    Attributes:
        values: [Z, Y, X] float32 signed distances (metres) at the grid nodes.
        origin: [3] world position of node (0, 0, 0) (x, y, z order).
        spacing: node spacing (metres).
    """

    values: torch.Tensor
    origin: torch.Tensor
    spacing: float

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, spacing: float = 0.01,
                  padding: float = 0.08, max_nodes: int = 6_000_000) -> "GridSDF":
        lo = vertices.min(0) - padding
        hi = vertices.max(0) + padding
        n = np.ceil((hi - lo) / spacing).astype(int) + 1
        while np.prod(n) > max_nodes:  # a huge asset: coarser grid rather than no grid
            spacing *= 1.25
            n = np.ceil((hi - lo) / spacing).astype(int) + 1
        axes = [lo[k] + spacing * np.arange(n[k]) for k in range(3)]
        Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = np.stack([X, Y, Z], -1).reshape(-1, 3)
        d = mesh_signed_distance(vertices, faces, pts).reshape(n[2], n[1], n[0])
        return cls(torch.as_tensor(d, dtype=torch.float32),
                   torch.as_tensor(lo, dtype=torch.float32), float(spacing))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance [...] at points x [..., 3] (this grid's frame)."""
        shape = x.shape[:-1]
        x = x.reshape(-1, 3).to(self.values.dtype)
        size = torch.tensor(self.values.shape[::-1], dtype=x.dtype) - 1  # nodes - 1, x y z
        g = (x - self.origin) / self.spacing  # node coordinates
        inside = g.clamp(torch.zeros(3), size)
        outside = ((g - inside) * self.spacing).norm(dim=-1)
        # grid_sample's align_corners=True maps -1 / +1 to the first / last node.
        u = (2 * inside / size - 1).reshape(1, 1, 1, -1, 3)
        d = F.grid_sample(self.values[None, None], u, mode="bilinear", align_corners=True)
        return (d.reshape(-1) + outside).reshape(shape)


class ObjectSDF:
    """The articulated object's signed distance at its frame-t state.

    ``__call__(x [T, V, 3], poses [T, 4, 4]) -> [T, V]`` with world points x and the moving
    part's world-frame motion x(t) = P(t) x(0); either part may be missing (a free rigid body
    has no static part).
    """

    def __init__(self, static: GridSDF | None, moving: GridSDF | None):
        if static is None and moving is None:
            raise ValueError("an object needs at least one part")
        self.static, self.moving = static, moving

    @classmethod
    def from_meshes(cls, static_mesh, moving_mesh, spacing: float = 0.01) -> "ObjectSDF":
        """From trimesh parts in the initial state (None for a missing part)."""
        grid = lambda m: None if m is None or len(m.faces) == 0 else GridSDF.from_mesh(  # noqa
            np.asarray(m.vertices), np.asarray(m.faces), spacing)
        return cls(grid(static_mesh), grid(moving_mesh))

    def part(self, x: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """[T, V] signed distance to the moving part alone (inf without one)."""
        if self.moving is None:
            return torch.full(x.shape[:-1], float("inf"))
        P = torch.as_tensor(poses, dtype=x.dtype)
        R, t = P[:, :3, :3], P[:, :3, 3]
        local = torch.einsum("tji,tvj->tvi", R, x - t[:, None])  # R^T (x - t)
        return self.moving(local)

    def __call__(self, x: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        d = self.part(x, poses)
        if self.static is not None:
            d = torch.minimum(d, self.static(x))
        return d
