"""Textured solid primitives (boxes, cylinders) with exact signed distances.

Every procedural object is a union of primitives, so its mesh, its Gaussians and its signed
distance field all come from one description. Frames: a primitive's ``pose`` maps its local
frame (centred, axis-aligned) to the world frame at joint state 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Primitive:
    """A box (``size`` = full extents x, y, z) or a z-aligned cylinder (``size`` = (2r, 2r, h)).

    Attributes:
        kind: "box" or "cylinder".
        size: [3] full extents in the local frame (metres).
        pose: [4, 4] local-to-world at joint state 0.
        material: key into the object's material table.
        moving: True for the moving part.
        role: free tag ("handle", "door", "body", ...) used by the choreography.
    """

    kind: str
    size: np.ndarray
    pose: np.ndarray
    material: str
    moving: bool = False
    role: str = ""

    def transformed(self, T: np.ndarray) -> "Primitive":
        return Primitive(self.kind, self.size, T @ self.pose, self.material, self.moving, self.role)


@dataclass
class TriMesh:
    """Triangle mesh with per-vertex UVs (metres along the surface; divide by the material's
    tile size to get texture coordinates). vertices/normals [V, 3] world, uvs [V, 2], faces [F, 3]."""

    vertices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray


def _box_mesh(size: np.ndarray) -> TriMesh:
    h = np.asarray(size, np.float64) / 2
    verts, norms, uvs, faces = [], [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            n = np.zeros(3)
            n[axis] = sign
            if np.cross(np.eye(3)[u_ax], np.eye(3)[v_ax]) @ n < 0:
                # Counter-clockwise seen from outside: renderers cull the other side.
                u_ax, v_ax = v_ax, u_ax
            base = len(verts)
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis] = sign * h[axis]
                p[u_ax] = du * h[u_ax]
                p[v_ax] = dv * h[v_ax]
                verts.append(p)
                norms.append(n)
                uvs.append([p[u_ax] + h[u_ax], p[v_ax] + h[v_ax]])
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return TriMesh(np.array(verts), np.array(norms), np.array(uvs), np.array(faces))


def _cylinder_mesh(size: np.ndarray, segments: int = 32) -> TriMesh:
    r, hh = size[0] / 2, size[2] / 2
    ang = np.linspace(0, 2 * np.pi, segments + 1)
    verts, norms, uvs, faces = [], [], [], []
    for i, a in enumerate(ang):  # side, with a seam column so UVs stay continuous
        c, s = np.cos(a), np.sin(a)
        for z in (-hh, hh):
            verts.append([r * c, r * s, z])
            norms.append([c, s, 0.0])
            uvs.append([a * r, z + hh])
    for i in range(segments):
        a0, b0, a1, b1 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        faces += [[a0, a1, b1], [a0, b1, b0]]
    for z, sgn in ((-hh, -1.0), (hh, 1.0)):  # caps
        centre = len(verts)
        verts.append([0, 0, z])
        norms.append([0, 0, sgn])
        uvs.append([r, r])
        for a in ang[:-1]:
            verts.append([r * np.cos(a), r * np.sin(a), z])
            norms.append([0, 0, sgn])
            uvs.append([r + r * np.cos(a), r + r * np.sin(a)])
        for i in range(segments):
            p, q = centre + 1 + i, centre + 1 + (i + 1) % segments
            faces.append([centre, p, q] if sgn > 0 else [centre, q, p])
    return TriMesh(np.array(verts), np.array(norms), np.array(uvs), np.array(faces))


def primitive_mesh(p: Primitive) -> TriMesh:
    """The primitive's surface in world coordinates at state 0."""
    m = _box_mesh(p.size) if p.kind == "box" else _cylinder_mesh(p.size)
    R, t = p.pose[:3, :3], p.pose[:3, 3]
    return TriMesh(m.vertices @ R.T + t, m.normals @ R.T, m.uvs, m.faces)


def merge_meshes(meshes: list[TriMesh]) -> TriMesh:
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return TriMesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.normals for m in meshes]),
        np.concatenate([m.uvs for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offs)]),
    )


# --- signed distances -----------------------------------------------------------------------

def local_sdf(kind: str, size, x):
    """Signed distance (negative inside) of local points x [..., 3] to one centred primitive.

    Works on numpy arrays and torch tensors alike (the same arithmetic), so the generator's
    optimisation and the ground-truth checks use one definition.
    """
    lib = torch if isinstance(x, torch.Tensor) else np
    half = size / 2
    if kind == "box":
        q = lib.abs(x) - half
        outside = lib.sqrt((lib.clip(q, 0, None) ** 2).sum(-1) + 1e-18)
        inside = lib.clip(q.max(-1) if lib is np else q.max(-1).values, None, 0)
        return outside + inside
    radial = lib.sqrt((x[..., :2] ** 2).sum(-1) + 1e-18) - half[0]
    axial = lib.abs(x[..., 2]) - half[2]
    q = lib.stack([radial, axial], -1)
    outside = lib.sqrt((lib.clip(q, 0, None) ** 2).sum(-1) + 1e-18)
    inside = lib.clip(q.max(-1) if lib is np else q.max(-1).values, None, 0)
    return outside + inside


def sdf_numpy(prims: list[Primitive], x: np.ndarray, part_pose: np.ndarray | None = None,
              ) -> np.ndarray:
    """Signed distance [...] of world points x [..., 3] to the union of ``prims``.

    ``part_pose`` [4, 4] moves the moving primitives (x(t) = P x(0)); None means state 0.
    """
    best = np.full(x.shape[:-1], np.inf)
    for p in prims:
        pose = part_pose @ p.pose if (p.moving and part_pose is not None) else p.pose
        inv = np.linalg.inv(pose)
        xl = x @ inv[:3, :3].T + inv[:3, 3]
        best = np.minimum(best, local_sdf(p.kind, np.asarray(p.size), xl))
    return best


class TorchSDF:
    """Differentiable SDF of a primitive union whose moving part has a per-point pose.

    ``__call__(x [..., 3], part_poses [..., 4, 4])`` returns [...] distances (metres); the
    leading dims of ``part_poses`` broadcast against those of ``x`` (e.g. [T, 1, 4, 4] with
    x [T, V, 3]; [M, 4, 4] with x [M, 3]).
    """

    def __init__(self, prims: list[Primitive], dtype=torch.float32):
        self.prims = prims
        self.inv0 = torch.tensor(np.stack([np.linalg.inv(p.pose) for p in prims]), dtype=dtype)
        self.sizes = [torch.tensor(np.asarray(p.size), dtype=dtype) for p in prims]
        self.moving = [p.moving for p in prims]
        self.dtype = dtype

    def __call__(self, x: torch.Tensor, part_poses: torch.Tensor) -> torch.Tensor:
        inv_part = torch.linalg.inv(part_poses.to(self.dtype))
        out = None
        for i, p in enumerate(self.prims):
            inv = self.inv0[i]
            if self.moving[i]:
                inv = inv @ inv_part  # world at this state -> primitive's local frame
                xl = (inv[..., :3, :3] @ x[..., None])[..., 0] + inv[..., :3, 3]
            else:
                xl = x @ inv[:3, :3].T + inv[:3, 3]
            d = local_sdf(p.kind, self.sizes[i], xl)
            out = d if out is None else torch.minimum(out, d)
        return out


class Collider:
    """Collision penalty of points against each primitive separately, with sphere culling.

    The penalty sum_i sum_x relu(margin - sdf_i(x))^2 over primitives i bounds the penalty of
    the union from above and needs no min over primitives, so each primitive only sees the
    points near its bounding sphere (found once per refresh, without gradients).
    """

    def __init__(self, prims: list[Primitive], dtype=torch.float32):
        self.prims = prims
        self.inv0 = torch.tensor(np.stack([np.linalg.inv(p.pose) for p in prims]), dtype=dtype)
        self.centres = torch.tensor(np.stack([p.pose[:3, 3] for p in prims]), dtype=dtype)
        self.radii = torch.tensor([np.linalg.norm(p.size) / 2 for p in prims], dtype=dtype)
        self.sizes = [torch.tensor(np.asarray(p.size), dtype=dtype) for p in prims]
        self.dtype = dtype

    def near_pairs(self, x: torch.Tensor, part_poses: torch.Tensor, radius: float,
                   skip: list[bool] | None = None, max_pairs: int = 8000):
        """For each primitive, the (t, v) indices of points x [T, V, 3] within ``radius`` of
        its surface (or inside it) at each frame's state (part_poses [T, 4, 4]). A bounding
        sphere test first discards primitives no point comes near."""
        pairs = []
        with torch.no_grad():
            inv_part = torch.linalg.inv(part_poses)
            for i, p in enumerate(self.prims):
                if skip is not None and skip[i]:
                    pairs.append(None)
                    continue
                c = self.centres[i]
                if p.moving:
                    c = (part_poses[:, :3, :3] @ c) + part_poses[:, :3, 3]  # [T, 3]
                    d = (x - c[:, None]).norm(dim=-1)
                else:
                    d = (x - c).norm(dim=-1)
                cand = d < self.radii[i] + radius
                if not cand.any():
                    pairs.append(None)
                    continue
                t, v = torch.nonzero(cand, as_tuple=True)
                inv = self.inv0[i]
                pts = x[t, v]
                if p.moving:
                    inv = inv @ inv_part[t]
                    xl = (inv[:, :3, :3] @ pts[..., None])[..., 0] + inv[:, :3, 3]
                else:
                    xl = pts @ inv[:3, :3].T + inv[:3, 3]
                sd = local_sdf(p.kind, self.sizes[i], xl)
                keep = torch.nonzero(sd < radius)[:, 0]
                if len(keep) > max_pairs:  # bound the cost when a body sweeps through a part:
                    # a uniform subsample, from a local generator (no global random state)
                    g = torch.Generator().manual_seed(len(keep))
                    keep = keep[torch.randperm(len(keep), generator=g)[:max_pairs]]
                pairs.append((t[keep], v[keep]) if len(keep) else None)
        return pairs

    def penalty(self, x: torch.Tensor, part_poses: torch.Tensor, pairs, margin: float):
        """Sum of squared margin violations. part_poses [T, 4, 4] (its inverse is cached)."""
        if getattr(self, "_poses_key", None) is not part_poses:
            self._poses_key, self._inv_part = part_poses, torch.linalg.inv(part_poses)
        total = x.new_zeros(())
        for i, p in enumerate(self.prims):
            if pairs[i] is None:
                continue
            t, v = pairs[i]
            pts = x[t, v]
            inv = self.inv0[i]
            if p.moving:
                inv = inv @ self._inv_part[t]
                xl = (inv[:, :3, :3] @ pts[..., None])[..., 0] + inv[:, :3, 3]
            else:
                xl = pts @ inv[:3, :3].T + inv[:3, 3]
            d = local_sdf(p.kind, self.sizes[i], xl)
            total = total + (torch.relu(margin - d) ** 2).sum()
        return total
