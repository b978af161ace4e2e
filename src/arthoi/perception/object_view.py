"""The object as the camera sees it: its Gaussians rendered with the differentiable rasteriser.

The object asset comes in its initial state with no part labels, so its silhouette and depth
in frame 0 (and, once Stage I has labelled a part and its motion, in any frame) come from
rendering it rather than from a segmenter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from arthoi.scene.format import Camera
from arthoi.scene.gaussians import Gaussians


@dataclass
class ObjectView:
    """Rendered object, T frames.

    Attributes:
        alpha: [T, H, W] float32 accumulated opacity.
        depth: [T, H, W] float32 expected camera-frame depth (metres) where alpha > 0.5, else inf.
        rgb: [T, H, W, 3] float32 colour over black.
        part: [T, H, W] float32 share of each pixel's colour that comes from the moving part
            (None when rendered without part labels).
    """

    alpha: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray
    part: np.ndarray | None = None

    def mask(self, threshold: float = 0.5) -> np.ndarray:
        """[T, H, W] bool silhouette."""
        return self.alpha > threshold


def gaussian_tensors(g: Gaussians, dtype=torch.float32, device="cpu") -> dict[str, torch.Tensor]:
    """The asset's Gaussians as rasteriser inputs (world frame; colours view-independent)."""
    def t(a):
        return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

    return dict(means=t(g.means), quats=t(g.quats), scales=t(g.scales), opacities=t(g.opacities),
                colors=t(g.colors))


def camera_tensors(camera: Camera, dtype=torch.float32, device="cpu") -> dict:
    return dict(K=torch.as_tensor(camera.K, dtype=dtype, device=device),
                T_cw=torch.as_tensor(camera.T_cw, dtype=dtype, device=device),
                width=camera.width, height=camera.height)


@torch.no_grad()
def render_object(g: Gaussians, camera: Camera, part_labels: np.ndarray | None = None,
                  part_poses: np.ndarray | None = None, scale_factor: float = 1.0) -> ObjectView:
    """Render the object in its initial state (one frame), or with the moving part
    (``part_labels`` [N] bool) moved by each world-frame pose of ``part_poses`` [T, 4, 4].

    ``scale_factor`` < 1 shrinks every Gaussian: the expected depth of wide splats seen at a
    grazing angle leans several centimetres toward the camera, thin ones much less (use it for
    depth tests, not for pictures).

    Returns:
        :class:`ObjectView` with T = 1 or len(part_poses).
    """
    from arthoi.render import rasterize_gaussians

    base = gaussian_tensors(g)
    base["scales"] = base["scales"] * scale_factor
    cam = camera_tensors(camera)
    poses = np.eye(4)[None] if part_poses is None else np.asarray(part_poses, np.float64)
    labels = (np.zeros(len(g), bool) if part_labels is None
              else np.asarray(part_labels, bool))
    sel = torch.as_tensor(labels)
    alphas, depths, rgbs, parts = [], [], [], []
    part_feature = sel.float()[:, None] if sel.any() else None
    for P in poses:
        args = dict(base)
        if sel.any():
            R = torch.as_tensor(P[:3, :3], dtype=torch.float32)
            tr = torch.as_tensor(P[:3, 3], dtype=torch.float32)
            means = base["means"].clone()
            means[sel] = means[sel] @ R.T + tr
            args["means"] = means
            quats = base["quats"].clone()
            quats[sel] = rotate_quats(quats[sel], R)
            args["quats"] = quats
        out = rasterize_gaussians(**args, **cam, features=part_feature)
        a = out.alpha.numpy()
        alphas.append(a)
        if part_feature is not None:
            parts.append(out.features[..., 0].numpy() / np.maximum(a, 1e-6))
        depths.append(np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), np.inf))
        rgbs.append(out.rgb.numpy())
    return ObjectView(np.stack(alphas).astype(np.float32), np.stack(depths).astype(np.float32),
                      np.stack(rgbs).astype(np.float32),
                      np.stack(parts).astype(np.float32) if parts else None)


def rotate_quats(quats: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Quaternions [N, 4] (w, x, y, z) of Gaussians turned by the rotation R [3, 3]
    (differentiable in R)."""
    import roma

    xyzw = torch.cat([quats[:, 1:], quats[:, :1]], 1)
    r = roma.rotmat_to_unitquat(R[None]).expand(len(xyzw), 4)
    out = roma.quat_product(r, roma.quat_normalize(xyzw))
    return torch.cat([out[:, 3:], out[:, :3]], 1)
