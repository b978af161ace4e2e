"""3D Gaussian Splatting assets in the property layout of the reference 3DGS trainers.

PLY properties: ``x y z`` (means), optional ``nx ny nz``, ``f_dc_0..2`` (SH degree-0
coefficients), optional ``f_rest_*`` (higher SH bands, channel-major as the reference trainer
writes them), ``opacity`` (logit), ``scale_0..2`` (log scales), ``rot_0..3`` (quaternion w x y z,
not necessarily normalised). Files written by common 3DGS tools load as they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arthoi.errors import SceneError
from arthoi.io import atomic_path

SH_C0 = 0.28209479177387814  # degree-0 real spherical harmonic; rgb = 0.5 + SH_C0 * f_dc

_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + [
    f"scale_{i}" for i in range(3)
] + [f"rot_{i}" for i in range(4)]


@dataclass
class Gaussians:
    """A set of N 3D Gaussians, in whatever frame the caller states (assets: world frame).

    Attributes:
        means: [N, 3] centres (metres).
        quats: [N, 4] rotations as unit quaternions (w, x, y, z).
        log_scales: [N, 3] log of the per-axis standard deviations (metres).
        opacity_logits: [N] logit of opacity.
        sh_dc: [N, 3] SH degree-0 coefficients (rgb = 0.5 + SH_C0 * sh_dc).
        sh_rest: [N, K, 3] higher-order SH coefficients (K = 0, 3, 8 or 15).
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh_dc: np.ndarray
    sh_rest: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.float32))

    def __post_init__(self) -> None:
        n = len(self.means)
        if self.sh_rest.size == 0:
            self.sh_rest = np.zeros((n, 0, 3), np.float32)

    def __len__(self) -> int:
        return len(self.means)

    @property
    def colors(self) -> np.ndarray:
        """[N, 3] view-independent colour in [0, 1] (clipped)."""
        return np.clip(0.5 + SH_C0 * self.sh_dc, 0.0, 1.0)

    @property
    def scales(self) -> np.ndarray:
        return np.exp(self.log_scales)

    @property
    def opacities(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.opacity_logits))

    @staticmethod
    def from_colors(means, quats, scales, opacities, colors) -> "Gaussians":
        """Build from linear quantities: scales [N,3] > 0, opacities [N] in (0,1), colors [N,3]."""
        opacities = np.clip(np.asarray(opacities, np.float64), 1e-6, 1 - 1e-6)
        return Gaussians(
            means=np.asarray(means, np.float32),
            quats=np.asarray(quats, np.float32),
            log_scales=np.log(np.asarray(scales, np.float64)).astype(np.float32),
            opacity_logits=np.log(opacities / (1 - opacities)).astype(np.float32),
            sh_dc=((np.asarray(colors, np.float64) - 0.5) / SH_C0).astype(np.float32),
        )

    def subset(self, mask: np.ndarray) -> "Gaussians":
        return Gaussians(
            self.means[mask], self.quats[mask], self.log_scales[mask],
            self.opacity_logits[mask], self.sh_dc[mask], self.sh_rest[mask],
        )

    @staticmethod
    def concatenate(parts: list["Gaussians"]) -> "Gaussians":
        k = max(p.sh_rest.shape[1] for p in parts)
        rest = [np.pad(p.sh_rest, ((0, 0), (0, k - p.sh_rest.shape[1]), (0, 0))) for p in parts]
        return Gaussians(
            np.concatenate([p.means for p in parts]),
            np.concatenate([p.quats for p in parts]),
            np.concatenate([p.log_scales for p in parts]),
            np.concatenate([p.opacity_logits for p in parts]),
            np.concatenate([p.sh_dc for p in parts]),
            np.concatenate(rest),
        )


def write_gaussians_ply(path: str | Path, g: Gaussians) -> None:
    """Write a binary little-endian PLY in the reference 3DGS layout (atomically)."""
    from plyfile import PlyData, PlyElement

    n = len(g)
    k = g.sh_rest.shape[1]
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * k)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    data = np.empty(n, dtype=[(name, "<f4") for name in names])
    cols = [g.means, np.zeros((n, 3)), g.sh_dc]
    if k:
        # The reference trainer stores f_rest channel-major: all R coefficients, then G, then B.
        cols.append(np.transpose(g.sh_rest, (0, 2, 1)).reshape(n, 3 * k))
    cols += [g.opacity_logits[:, None], g.log_scales, g.quats]
    flat = np.concatenate([np.asarray(c, np.float32).reshape(n, -1) for c in cols], axis=1)
    for i, name in enumerate(names):
        data[name] = flat[:, i]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp))


def read_gaussians_ply(path: str | Path) -> Gaussians:
    """Read a 3DGS PLY; raise SceneError naming the file and the first problem found."""
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise SceneError(path, "Gaussian PLY file not found")
    try:
        ply = PlyData.read(str(path))
    except Exception as exc:  # plyfile raises several types for malformed files
        raise SceneError(path, f"not a readable PLY file ({exc})") from None
    if "vertex" not in ply:
        raise SceneError(path, "PLY has no 'vertex' element")
    v = ply["vertex"].data
    present = set(v.dtype.names or ())
    missing = [p for p in _REQUIRED if p not in present]
    if missing:
        raise SceneError(path, f"not a 3DGS PLY: missing properties {missing}")
    n = len(v)
    if n == 0:
        raise SceneError(path, "PLY holds no Gaussians")

    def cols(names):
        return np.stack([np.asarray(v[c], np.float32) for c in names], axis=1)

    rest_names = sorted((p for p in present if p.startswith("f_rest_")),
                        key=lambda s: int(s.split("_")[-1]))
    if len(rest_names) % 3:
        raise SceneError(path, f"{len(rest_names)} f_rest_* properties is not a multiple of 3")
    k = len(rest_names) // 3
    sh_rest = cols(rest_names).reshape(n, 3, k).transpose(0, 2, 1) if k else np.zeros((n, 0, 3))
    g = Gaussians(
        means=cols(["x", "y", "z"]),
        quats=cols([f"rot_{i}" for i in range(4)]),
        log_scales=cols([f"scale_{i}" for i in range(3)]),
        opacity_logits=np.asarray(v["opacity"], np.float32),
        sh_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]),
        sh_rest=np.asarray(sh_rest, np.float32),
    )
    for name, arr in [("means", g.means), ("scales", g.log_scales), ("rotations", g.quats),
                      ("opacities", g.opacity_logits), ("colours", g.sh_dc)]:
        bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
        if bad.any():
            raise SceneError(path, f"{int(bad.sum())} Gaussians have non-finite {name} "
                                   f"(first at index {int(np.argmax(bad))})")
    norms = np.linalg.norm(g.quats, axis=1)
    if (norms < 1e-8).any():
        raise SceneError(path, f"{int((norms < 1e-8).sum())} Gaussians have a zero quaternion")
    g.quats = g.quats / norms[:, None]
    return g
