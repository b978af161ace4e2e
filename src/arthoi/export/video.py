"""Videos of the reconstruction: ``overlay.mp4`` (rendered over the input video from the scene
camera) and ``orbit.mp4`` (the 4D scene from a camera circling it).

Rendering is pyrender on Mesa EGL, headless, with flat-coloured lit meshes: the static part
grey, the moving part orange, the body blue (its contact hands highlighted), so what moved and
who touched it reads at a glance. Cameras: OpenCV K and T_cw, world frame z up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arthoi.geometry import look_at_T_cw

_COLORS = {"static": (0.72, 0.72, 0.75), "moving": (0.95, 0.55, 0.15),
           "human": (0.35, 0.55, 0.95), "contact": (0.95, 0.2, 0.3)}
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class MeshRenderer:
    """Draws the object parts and the body for one camera per call."""

    def __init__(self, width: int, height: int, static_mesh=None, moving_mesh=None,
                 faces: np.ndarray | None = None):
        from arthoi.priors.procedural.render import _pyrender

        pr = _pyrender()
        self.pr, self.faces = pr, faces
        self.scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.35] * 3)
        self.renderer = pr.OffscreenRenderer(width, height)
        self.moving = None
        for name, mesh in (("static", static_mesh), ("moving", moving_mesh)):
            if mesh is None or len(mesh.faces) == 0:
                continue
            node = self.scene.add(pr.Mesh.from_trimesh(mesh, material=self._material(name),
                                                       smooth=False))
            if name == "moving":
                self.moving = node
        light = pr.DirectionalLight(color=np.ones(3), intensity=3.0)
        self.light = self.scene.add(light, pose=np.eye(4))
        self.camera = None
        self.human = None

    def _material(self, name: str):
        return self.pr.MetallicRoughnessMaterial(baseColorFactor=[*_COLORS[name], 1.0],
                                                 metallicFactor=0.0, roughnessFactor=0.7,
                                                 doubleSided=True)

    def render(self, K: np.ndarray, T_cw: np.ndarray, part_pose: np.ndarray,
               vertices: np.ndarray | None = None, highlight: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [H, W, 3] uint8, coverage [H, W] bool) for one frame: the part moved by
        ``part_pose``, the body at ``vertices`` [V, 3] (None: none) with the vertices of
        ``highlight`` [V] bool in the contact colour."""
        import trimesh

        pr = self.pr
        if self.camera is not None:
            self.scene.remove_node(self.camera)
        cam = pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                  znear=0.05, zfar=50.0)
        T_wc = np.linalg.inv(T_cw)
        self.camera = self.scene.add(cam, pose=T_wc @ _CV_TO_GL)
        self.scene.set_pose(self.light, T_wc @ _CV_TO_GL)  # a head light: nothing in shadow
        if self.moving is not None:
            self.scene.set_pose(self.moving, part_pose)
        if self.human is not None:
            self.scene.remove_node(self.human)
            self.human = None
        if vertices is not None:
            tm = trimesh.Trimesh(vertices, self.faces, process=False)
            col = np.tile([*_COLORS["human"], 1.0], (len(vertices), 1))
            if highlight is not None:
                col[highlight] = [*_COLORS["contact"], 1.0]
            prim = pr.Primitive(positions=vertices.astype(np.float32),
                                normals=np.asarray(tm.vertex_normals, np.float32),
                                color_0=col.astype(np.float32),
                                indices=np.asarray(self.faces, np.uint32),
                                material=pr.MetallicRoughnessMaterial(metallicFactor=0.0,
                                                                      roughnessFactor=0.7))
            self.human = self.scene.add(pr.Mesh(primitives=[prim]))
        rgb, depth = self.renderer.render(self.scene)
        return rgb[..., :3].copy(), depth > 0

    def close(self) -> None:
        self.renderer.delete()


def orbit_cameras(centre: np.ndarray, T_cw: np.ndarray, n: int,
                  min_distance: float = 0.0) -> list[np.ndarray]:
    """n world-to-camera poses circling ``centre`` once, starting at the scene camera's
    position: its distance and elevation, the distance raised to ``min_distance`` when
    shorter (world frame, z up)."""
    eye0 = np.linalg.inv(T_cw)[:3, 3]
    d = eye0 - centre
    dist = float(np.linalg.norm(d))
    if 0 < dist < min_distance:
        d = d * (min_distance / dist)
    r = float(np.hypot(d[0], d[1]))
    a0 = float(np.arctan2(d[1], d[0]))
    out = []
    for k in range(n):
        a = a0 + 2 * np.pi * k / n
        eye = centre + np.array([r * np.cos(a), r * np.sin(a), d[2]])
        out.append(look_at_T_cw(eye, centre))
    return out


def write_videos(out_dir: str | Path, frames: np.ndarray, fps: float, camera, part_poses,
                 static_mesh=None, moving_mesh=None, human_vertices=None, faces=None,
                 hand_ids: dict | None = None, contacts: np.ndarray | None = None
                 ) -> dict[str, Path]:
    """Write overlay.mp4 and orbit.mp4 into ``out_dir``.

    Args:
        frames: [T, H, W, 3] uint8 input video.
        camera: the scene camera; part_poses [T, 4, 4].
        human_vertices: [T, V, 3] or None; faces [F, 3].
        hand_ids: {"left": ids, "right": ids} vertices of each hand; contacts [T, 2] bool.
    """
    from arthoi.scene.video import write_video

    out_dir = Path(out_dir)
    T, H, W = frames.shape[:3]
    r = MeshRenderer(W, H, static_mesh, moving_mesh, faces)
    highlight = None
    try:
        overlay, orbit = [], []
        pts = [m.vertices for m in (static_mesh, moving_mesh) if m is not None]
        if human_vertices is not None:
            pts.append(human_vertices[0])
        pts = np.concatenate(pts) if pts else np.zeros((1, 3))
        # The scene's bounding sphere stays in view from every side of the circle (seen from
        # the input camera's side the object may be far from the centre, from behind near).
        lo, hi = pts.min(0), pts.max(0)
        centre = 0.5 * (lo + hi)
        half_fov = np.arctan(0.5 * min(W, H) / float(max(camera.K[0, 0], camera.K[1, 1])))
        reach = 1.1 * float(np.linalg.norm(pts - centre, axis=1).max()) / np.sin(half_fov)
        cams = orbit_cameras(centre, camera.T_cw, T, min_distance=reach)
        for t in range(T):
            v = None if human_vertices is None else human_vertices[t]
            if v is not None and hand_ids is not None and contacts is not None:
                highlight = np.zeros(len(v), bool)
                for k, side in enumerate(("left", "right")):
                    if contacts[t, k]:
                        highlight[hand_ids[side]] = True
            rgb, cov = r.render(camera.K, camera.T_cw, part_poses[t], v, highlight)
            blend = frames[t].astype(np.float32)
            blend[cov] = 0.35 * blend[cov] + 0.65 * rgb[cov]
            overlay.append(blend.astype(np.uint8))
            rgb, cov = r.render(camera.K, cams[t], part_poses[t], v, highlight)
            rgb[~cov] = 245  # a light background
            orbit.append(rgb)
    finally:
        r.close()
    paths = {"overlay": out_dir / "overlay.mp4", "orbit": out_dir / "orbit.mp4"}
    write_video(paths["overlay"], np.stack(overlay), fps)
    write_video(paths["orbit"], np.stack(orbit), fps)
    return paths
