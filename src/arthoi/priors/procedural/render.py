"""Headless textured, lit rendering of procedural scenes with pyrender on Mesa EGL.

One :class:`SceneRenderer` holds the static room, the object and its moving part, and draws a
frame for a given moving-part pose and body mesh: rgb, camera z-depth and a per-pixel label map.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from arthoi.priors.procedural.primitives import Primitive, primitive_mesh
from arthoi.priors.procedural.textures import Material

# Label values of the segmentation pass.
BACKGROUND, OBJECT_STATIC, OBJECT_MOVING, HUMAN, SUPPORT = 0, 1, 2, 3, 4
_SEG_COLORS = {OBJECT_STATIC: (255, 0, 0), OBJECT_MOVING: (0, 255, 0), HUMAN: (0, 0, 255),
               SUPPORT: (255, 255, 0)}

# OpenCV camera axes (x right, y down, z forward) to OpenGL's (x right, y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Light:
    """A directional light: ``direction`` the way light travels (world), ``intensity`` in lux."""

    direction: np.ndarray
    intensity: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


def _pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    return pyrender


def _material(pyrender, m: Material):
    tex = pyrender.Texture(
        source=m.texture, source_channels="RGB",
        sampler=pyrender.Sampler(magFilter=pyrender.constants.GLTF.LINEAR,
                                 minFilter=pyrender.constants.GLTF.LINEAR_MIPMAP_LINEAR,
                                 wrapS=pyrender.constants.GLTF.REPEAT,
                                 wrapT=pyrender.constants.GLTF.REPEAT))
    return pyrender.MetallicRoughnessMaterial(baseColorTexture=tex, metallicFactor=m.metallic,
                                              roughnessFactor=m.roughness)


def _meshes_by_material(pyrender, prims: list[Primitive], materials: dict[str, Material],
                        pose_inv: np.ndarray | None = None):
    """pyrender Meshes (one per material). ``pose_inv`` re-expresses vertices in a part frame."""
    groups: dict[str, list] = {}
    for p in prims:
        m = primitive_mesh(p)
        v, n = m.vertices, m.normals
        if pose_inv is not None:
            v = v @ pose_inv[:3, :3].T + pose_inv[:3, 3]
            n = n @ pose_inv[:3, :3].T
        groups.setdefault(p.material, []).append((v, n, m.uvs / materials[p.material].tile_m,
                                                  m.faces))
    out = []
    for name, items in groups.items():
        prim_list = [pyrender.Primitive(positions=v.astype(np.float32), normals=n.astype(np.float32),
                                        texcoord_0=uv.astype(np.float32),
                                        indices=f.astype(np.uint32),
                                        material=_material(pyrender, materials[name]))
                     for v, n, uv, f in items]
        out.append(pyrender.Mesh(primitives=prim_list))
    return out


class SceneRenderer:
    """Renders a procedural scene from a fixed OpenCV camera.

    Args:
        width, height: image size (pixels).
        K: [3, 3] intrinsics; T_cw: [4, 4] world-to-camera.
        room, support, obj: primitives of the room, the static support (table) and the object
            (``moving`` flags pick the moving part), all at joint state 0, world frame.
        materials: material table for all primitives.
        lights: directional lights; ``ambient`` the ambient level.
    """

    def __init__(self, width: int, height: int, K: np.ndarray, T_cw: np.ndarray,
                 room: list[Primitive], support: list[Primitive], obj: list[Primitive],
                 materials: dict[str, Material], lights: list[Light], ambient: float = 0.35):
        pr = _pyrender()
        self.pr = pr
        self.scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[ambient] * 3)
        # OpenCV puts pixel centres at integer coordinates, OpenGL at half-integers.
        cam = pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                  znear=0.05, zfar=50.0)
        T_wc = np.linalg.inv(T_cw)
        self.scene.add(cam, pose=T_wc @ _CV_TO_GL)
        for light in lights:
            d = np.asarray(light.direction, float)
            d /= np.linalg.norm(d)
            # A directional light shines along its node's -z axis.
            z = -d
            x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.99 else np.array([1.0, 0, 0])
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            pose = np.eye(4)
            pose[:3, :3] = np.stack([x, y, z], axis=1)
            self.scene.add(pr.DirectionalLight(color=light.color, intensity=light.intensity),
                           pose=pose)
        self.seg_map = {}
        for mesh in _meshes_by_material(pr, room, materials):
            self.scene.add(mesh)
        for mesh in _meshes_by_material(pr, support, materials):
            self.seg_map[self.scene.add(mesh)] = _SEG_COLORS[SUPPORT]
        static = [p for p in obj if not p.moving]
        moving = [p for p in obj if p.moving]
        for mesh in _meshes_by_material(pr, static, materials):
            self.seg_map[self.scene.add(mesh)] = _SEG_COLORS[OBJECT_STATIC]
        self.moving_nodes = []
        for mesh in _meshes_by_material(pr, moving, materials):
            node = self.scene.add(mesh)
            self.moving_nodes.append(node)
            self.seg_map[node] = _SEG_COLORS[OBJECT_MOVING]
        self.human_node = None
        self.renderer = pr.OffscreenRenderer(width, height)
        self.flags = pr.RenderFlags.SHADOWS_DIRECTIONAL

    def set_part_pose(self, P: np.ndarray) -> None:
        """Move the moving part by P [4, 4] (x(t) = P x(0))."""
        for node in self.moving_nodes:
            self.scene.set_pose(node, P)

    def set_human(self, vertices: np.ndarray | None, faces: np.ndarray | None = None,
                  colors: np.ndarray | None = None) -> None:
        """Replace the body mesh: vertices [V, 3] world, faces [F, 3], colours [V, 3] in [0, 1]."""
        import trimesh

        if self.human_node is not None:
            self.seg_map.pop(self.human_node, None)
            self.scene.remove_node(self.human_node)
            self.human_node = None
        if vertices is None:
            return
        tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        mat = self.pr.MetallicRoughnessMaterial(metallicFactor=0.0, roughnessFactor=0.75)
        rgba = np.concatenate([np.clip(colors, 0, 1), np.ones((len(colors), 1))], 1)
        prim = self.pr.Primitive(positions=vertices.astype(np.float32),
                                 normals=np.asarray(tm.vertex_normals, np.float32),
                                 color_0=rgba.astype(np.float32),
                                 indices=np.asarray(faces, np.uint32), material=mat)
        mesh = self.pr.Mesh(primitives=[prim])
        self.human_node = self.scene.add(mesh)
        self.seg_map[self.human_node] = _SEG_COLORS[HUMAN]

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb [H, W, 3] uint8, depth [H, W] float32 metres (camera z, 0 = nothing),
        labels [H, W] uint8 with the module's label values)."""
        rgb, depth = self.renderer.render(self.scene, flags=self.flags)
        seg, _ = self.renderer.render(self.scene, flags=self.pr.RenderFlags.SEG,
                                      seg_node_map=self.seg_map)
        labels = np.zeros(seg.shape[:2], np.uint8)
        for value, color in _SEG_COLORS.items():
            labels[np.all(seg == np.array(color, np.uint8), axis=-1)] = value
        return rgb[..., :3].copy(), depth.astype(np.float32), labels

    def close(self) -> None:
        self.renderer.delete()
