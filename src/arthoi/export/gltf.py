"""Animated glTF 2.0 (``scene.glb``) of the reconstructed 4D scene.

Layout (one scene, one animation "reconstruction", time = frame / fps):

    root "world"  (rotates the z-up world into glTF's y-up)
    ├── "object_static"   mesh, still
    ├── "object_moving"   mesh; translation + rotation keyed per frame: P(t) (LINEAR)
    └── "human"
        ├── "human_00000" … one mesh per frame; scale keyed 1 on its frame, 0 elsewhere (STEP)

Per-frame human meshes (rather than morph targets) open the same way in Blender, three.js and
other viewers; they share one index buffer. Vertex positions are world-frame metres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_Z_UP_TO_Y_UP = [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]  # -90 deg about x, (x, y, z, w)


class _Builder:
    """Packs arrays into one binary buffer and records their accessors."""

    def __init__(self):
        import pygltflib as g

        self.g = g
        self.blob = bytearray()
        self.views: list = []
        self.accessors: list = []

    def add(self, data: np.ndarray, kind: str, target: int | None = None,
            minmax: bool = False) -> int:
        g = self.g
        data = np.ascontiguousarray(data)
        comp = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint32): g.UNSIGNED_INT}[data.dtype]
        while len(self.blob) % 4:
            self.blob.append(0)
        self.views.append(g.BufferView(buffer=0, byteOffset=len(self.blob),
                                       byteLength=data.nbytes, target=target))
        self.blob.extend(data.tobytes())
        acc = g.Accessor(bufferView=len(self.views) - 1, componentType=comp,
                         count=int(data.shape[0]), type=kind)
        if minmax:
            flat = data.reshape(len(data), -1)
            acc.min = flat.min(0).astype(float).tolist()
            acc.max = flat.max(0).astype(float).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def mesh(self, vertices: np.ndarray, indices: int, material: int) -> "object":
        g = self.g
        pos = self.add(np.asarray(vertices, np.float32), "VEC3", g.ARRAY_BUFFER, minmax=True)
        return g.Mesh(primitives=[g.Primitive(attributes=g.Attributes(POSITION=pos),
                                              indices=indices, material=material)])


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()  # x, y, z, w


def write_scene_glb(path: str | Path, fps: float, part_poses: np.ndarray,
                    static_mesh=None, moving_mesh=None, human_vertices: np.ndarray | None = None,
                    human_faces: np.ndarray | None = None) -> Path:
    """Write the animated scene.

    Args:
        fps: frames per second of the clip.
        part_poses: [T, 4, 4] the moving part's world-frame motion, x(t) = P(t) x(0).
        static_mesh, moving_mesh: trimesh parts in the initial state (world), either may be None.
        human_vertices: [T, V, 3] world-frame body vertices per frame (None: no person);
            human_faces: [F, 3].
    """
    import pygltflib as g

    b = _Builder()
    T = len(part_poses)
    times = b.add(np.arange(T, dtype=np.float32) / float(fps), "SCALAR", minmax=True)
    materials = [g.Material(name=n, pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=c, metallicFactor=0.0, roughnessFactor=0.8), doubleSided=True)
        for n, c in (("static", [0.7, 0.7, 0.72, 1.0]), ("moving", [0.9, 0.55, 0.2, 1.0]),
                     ("human", [0.45, 0.6, 0.9, 1.0]))]
    nodes = [g.Node(name="world", rotation=_Z_UP_TO_Y_UP)]
    meshes, channels, samplers, children = [], [], [], []

    def add_node(node) -> int:
        nodes.append(node)
        return len(nodes) - 1

    for name, mesh, mat in (("object_static", static_mesh, 0), ("object_moving", moving_mesh, 1)):
        if mesh is None or len(mesh.faces) == 0:
            continue
        idx = b.add(np.asarray(mesh.faces, np.uint32).reshape(-1), "SCALAR",
                    g.ELEMENT_ARRAY_BUFFER)
        meshes.append(b.mesh(mesh.vertices, idx, mat))
        k = add_node(g.Node(name=name, mesh=len(meshes) - 1))
        children.append(k)
        if name == "object_moving":
            P = np.asarray(part_poses, np.float64)
            tr = b.add(P[:, :3, 3].astype(np.float32), "VEC3")
            rot = b.add(np.stack([_quat_xyzw(p[:3, :3]) for p in P]).astype(np.float32), "VEC4")
            for acc, prop in ((tr, "translation"), (rot, "rotation")):
                samplers.append(g.AnimationSampler(input=times, output=acc,
                                                   interpolation="LINEAR"))
                channels.append(g.AnimationChannel(
                    sampler=len(samplers) - 1,
                    target=g.AnimationChannelTarget(node=k, path=prop)))
    if human_vertices is not None:
        idx = b.add(np.asarray(human_faces, np.uint32).reshape(-1), "SCALAR",
                    g.ELEMENT_ARRAY_BUFFER)
        group = add_node(g.Node(name="human", children=[]))
        children.append(group)
        for t in range(len(human_vertices)):
            meshes.append(b.mesh(human_vertices[t], idx, 2))
            k = add_node(g.Node(name=f"human_{t:05d}", mesh=len(meshes) - 1,
                                scale=[1.0, 1.0, 1.0] if t == 0 else [0.0, 0.0, 0.0]))
            nodes[group].children.append(k)
            scale = np.zeros((T, 3), np.float32)
            scale[t] = 1.0
            samplers.append(g.AnimationSampler(input=times, output=b.add(scale, "VEC3"),
                                               interpolation="STEP"))
            channels.append(g.AnimationChannel(
                sampler=len(samplers) - 1, target=g.AnimationChannelTarget(node=k, path="scale")))
    nodes[0].children = children
    gltf = g.GLTF2(
        asset=g.Asset(generator="arthoi", version="2.0"), scene=0,
        scenes=[g.Scene(nodes=[0])], nodes=nodes, meshes=meshes, materials=materials,
        accessors=b.accessors, bufferViews=b.views, buffers=[g.Buffer(byteLength=len(b.blob))],
        animations=[g.Animation(name="reconstruction", channels=channels, samplers=samplers)])
    gltf.set_binary_blob(bytes(b.blob))
    path = Path(path)
    gltf.save_binary(str(path))
    return path
