"""Scene and run formats (SPEC §2.1-2.2): Gaussian PLY assets, scene.json, masks, video."""

from arthoi.scene.gaussians import Gaussians, read_gaussians_ply, write_gaussians_ply
from arthoi.scene.format import Camera, Scene, load_scene

__all__ = [
    "Camera",
    "Gaussians",
    "Scene",
    "load_scene",
    "read_gaussians_ply",
    "write_gaussians_ply",
]
