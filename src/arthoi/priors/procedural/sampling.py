"""Turn textured primitives into a 3D Gaussian Splatting asset with baked lighting.

Gaussians are flat discs on the surface (two tangent scales from the sampling density, a thin
normal scale), coloured by the texture at the sample point times the scene's diffuse lighting,
as a 3DGS reconstruction of the same lit object would be.
"""

from __future__ import annotations

import cv2
import numpy as np

from arthoi.geometry import quat_from_matrix
from arthoi.priors.procedural.primitives import Primitive, primitive_mesh
from arthoi.priors.procedural.render import Light
from arthoi.priors.procedural.textures import Material
from arthoi.scene.gaussians import Gaussians


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample a tiling [S, S, 3] float image at texture coordinates uv [N, 2] (repeat wrap).

    uv = (0, 0) is the first texel row as OpenGL samples it (v up from the image's last row).
    """
    s = img.shape[0]
    x = (uv[:, 0] % 1.0) * s - 0.5
    y = (1.0 - (uv[:, 1] % 1.0)) * s - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0 % s, y0 % s
    x1, y1 = (x0 + 1) % s, (y0 + 1) % s
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy)
            + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)


def shade(normals: np.ndarray, lights: list[Light], ambient: float) -> np.ndarray:
    """[N] diffuse irradiance factor at surfaces with unit normals [N, 3] (no shadows)."""
    f = np.full(len(normals), ambient)
    for light in lights:
        d = np.asarray(light.direction, float)
        d = d / np.linalg.norm(d)
        f += light.intensity / np.pi * np.clip(normals @ -d, 0.0, None)
    return f


def sample_gaussians(prims: list[Primitive], materials: dict[str, Material], count: int,
                     rng: np.random.Generator, lights: list[Light], ambient: float,
                     part_pose: np.ndarray | None = None) -> tuple[Gaussians, np.ndarray]:
    """Sample ``count`` surface Gaussians over ``prims`` (area-weighted).

    Args:
        part_pose: [4, 4] applied to moving primitives (the asset's initial state); None = state 0.
    Returns:
        (gaussians in the world frame, labels [N] bool: True where the Gaussian is on a moving
        primitive).
    """
    tris, tri_n, tri_uv, tri_mat, tri_moving = [], [], [], [], []
    mat_names = sorted({p.material for p in prims})
    for p in prims:
        pp = p.transformed(part_pose) if (p.moving and part_pose is not None) else p
        m = primitive_mesh(pp)
        tris.append(m.vertices[m.faces])
        tri_n.append(m.normals[m.faces].mean(1))
        tri_uv.append(m.uvs[m.faces] / materials[p.material].tile_m)
        tri_mat.append(np.full(len(m.faces), mat_names.index(p.material)))
        tri_moving.append(np.full(len(m.faces), p.moving))
    tris = np.concatenate(tris)
    tri_n = np.concatenate(tri_n)
    tri_n /= np.linalg.norm(tri_n, axis=1, keepdims=True)
    tri_uv, tri_mat = np.concatenate(tri_uv), np.concatenate(tri_mat)
    tri_moving = np.concatenate(tri_moving)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    total = float(area.sum())
    # Stratified allocation: each triangle gets floor(expected) samples plus a random remainder,
    # so small parts (handles) are never left without Gaussians.
    expected = area / total * count
    n_per = np.floor(expected).astype(int)
    n_per += rng.random(len(expected)) < (expected - n_per)
    tri_idx = np.repeat(np.arange(len(tris)), n_per)
    r1, r2 = rng.random(len(tri_idx)), rng.random(len(tri_idx))
    s1 = np.sqrt(r1)
    bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], 1)
    pts = (tris[tri_idx] * bary[:, :, None]).sum(1)
    uv = (tri_uv[tri_idx] * bary[:, :, None]).sum(1)
    nrm = tri_n[tri_idx]
    spacing = np.sqrt(total / max(len(pts), 1))
    colors = np.zeros((len(pts), 3))
    for k, name in enumerate(mat_names):
        sel = tri_mat[tri_idx] == k
        if not sel.any():
            continue
        mat = materials[name]
        tex = mat.texture.astype(np.float32) / 255.0
        # Blur the texture to the Gaussians' footprint so each colour is an area average.
        texel_m = mat.tile_m / tex.shape[0]
        sigma = max(0.5 * spacing / texel_m, 0.5)
        pad = min(int(3 * sigma) + 1, tex.shape[0])
        tex = cv2.GaussianBlur(np.pad(tex, ((pad, pad), (pad, pad), (0, 0)), mode="wrap"),
                               (0, 0), sigmaX=sigma)[pad:-pad, pad:-pad]  # blur as a tile
        colors[sel] = _bilinear(tex, uv[sel])
    colors = np.clip(colors * shade(nrm, lights, ambient)[:, None], 0.0, 1.0)
    # Orientation: local z along the normal, x along an arbitrary tangent.
    helper = np.where(np.abs(nrm[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(nrm, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(nrm, t1)
    R = np.stack([t1, t2, nrm], axis=2)
    quats = quat_from_matrix(R)
    scales = np.stack([np.full(len(pts), 0.6 * spacing), np.full(len(pts), 0.6 * spacing),
                       np.full(len(pts), max(0.05 * spacing, 5e-4))], 1)
    g = Gaussians.from_colors(pts, quats, scales, np.full(len(pts), 0.92), colors)
    return g, tri_moving[tri_idx].astype(bool)
