"""The recovered articulation as files: ``articulation.json`` (SPEC §2.2), the object's mesh
split into its static and moving parts, ``object.urdf`` and ``object.xml`` (MJCF).

Both simulator files use the same construction, so that a simulator's joint at state s
reproduces the recovered pose P(s) exactly: the base link carries the static mesh in world
coordinates; the moving link's frame coincides with the world frame at state 0 and carries the
moving mesh in world coordinates; the joint sits at the pivot with its axis (world frame).
A free body gets a free joint (MJCF) / floating joint (URDF) on the whole object.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from arthoi.io import atomic_path, write_json


def split_mesh(mesh, means: np.ndarray, labels: np.ndarray):
    """(static, moving) trimesh parts of the object's mesh: each connected piece goes to the
    part most of its surface is nearest to (by the labelled Gaussians); a piece both parts
    claim a fair share of is split per face."""
    import trimesh
    from scipy.spatial import cKDTree

    tree = cKDTree(means)
    pieces = mesh.split(only_watertight=False) if len(mesh.faces) else [mesh]
    static, moving = [], []
    for piece in pieces:
        _, nn = tree.query(piece.triangles_center, k=min(5, len(means)))
        face_moving = labels[nn].reshape(len(nn), -1).mean(1) > 0.5
        share = float(np.average(face_moving, weights=piece.area_faces + 1e-12))
        if share >= 0.8:
            moving.append(piece)
        elif share <= 0.2:
            static.append(piece)
        else:
            if face_moving.any():
                moving.append(piece.submesh([np.nonzero(face_moving)[0]], append=True))
            if (~face_moving).any():
                static.append(piece.submesh([np.nonzero(~face_moving)[0]], append=True))
    cat = lambda ms: trimesh.util.concatenate(ms) if ms else None  # noqa: E731
    return cat(static), cat(moving)


def object_parts(mesh, means: np.ndarray, labels: np.ndarray, joint_type: str):
    """(static, moving) trimesh parts for a joint: the labelled split, or for a free rigid
    body no static part and the whole mesh moving."""
    if joint_type == "free":
        return None, mesh
    return split_mesh(mesh, means, np.asarray(labels, bool))


def articulation_record(joint, labels: np.ndarray, camera, evidence: dict,
                        label_confidence: np.ndarray | None = None, extra: dict | None = None
                        ) -> dict:
    """The ``articulation.json`` content (format "arthoi.articulation/1")."""
    R, t = camera.T_cw[:3, :3], camera.T_cw[:3, 3]
    rec = {
        "format": "arthoi.articulation/1",
        "type": joint.type,
        "frame": "world",
        "axis": np.asarray(joint.axis).tolist(),
        "pivot": np.asarray(joint.pivot).tolist(),
        "camera_frame": {"axis": (R @ joint.axis).tolist(),
                         "pivot": (R @ joint.pivot + t).tolist(),
                         "T_cw": np.asarray(camera.T_cw).tolist()},
        "limits": list(joint.limits),
        "state_unit": {"revolute": "rad", "prismatic": "m", "free": "none"}[joint.type],
        "states": np.asarray(joint.states).tolist(),
        "part_poses": np.asarray(joint.poses).tolist(),
        "num_gaussians": int(len(labels)),
        "num_moving_gaussians": int(np.sum(labels)),
        "part_labels": "part_labels.npy",
        "confidence": {
            "joint_residual": float(joint.residual),
            "mean_label_confidence": (float(np.mean(label_confidence))
                                      if label_confidence is not None else None),
        },
        "evidence": evidence,
    }
    if extra:
        rec.update(extra)
    return rec


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def write_meshes(out: Path, static, moving) -> dict[str, str]:
    """Write the part meshes as OBJ under out/meshes; returns their relative paths."""
    paths = {}
    for name, m in (("static", static), ("moving", moving)):
        if m is None or len(m.faces) == 0:
            continue
        rel = f"meshes/{name}.obj"
        with atomic_path(out / rel) as tmp:
            m.export(tmp, file_type="obj")
        paths[name] = rel
    return paths


_URDF_MUJOCO = ('  <mujoco><compiler meshdir="." strippath="false" discardvisual="true"/>'
                '</mujoco>\n')  # MuJoCo's URDF reader: keep mesh paths relative to the file


def urdf_text(joint, meshes: dict[str, str], name: str = "object") -> str:
    def link(lname, mesh_key, offset=np.zeros(3)):
        if mesh_key not in meshes:
            return f'  <link name="{lname}"/>\n'
        geo = (f'<origin xyz="{_fmt(offset)}" rpy="0 0 0"/>'
               f'<geometry><mesh filename={quoteattr(meshes[mesh_key])}/></geometry>')
        return (f'  <link name="{lname}">\n    <visual>{geo}</visual>\n'
                f'    <collision>{geo}</collision>\n'
                f'    <inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" '
                f'ixy="0" ixz="0" iyz="0"/></inertial>\n  </link>\n')

    if joint.type == "free":
        body = link("world_base", "") + link("part", "moving")
        j = ('  <joint name="free" type="floating">\n    <parent link="world_base"/>'
             '<child link="part"/>\n  </joint>\n')
        return (f'<?xml version="1.0"?>\n<robot name="{name}">\n{_URDF_MUJOCO}{body}{j}'
                f'</robot>\n')
    lo, hi = joint.limits
    kind = "revolute" if joint.type == "revolute" else "prismatic"
    origin = np.asarray(joint.pivot if joint.type == "revolute" else np.zeros(3), float)
    # The child link's frame is the joint frame at the pivot; its mesh is offset back.
    body = link("base", "static") + link("part", "moving", -origin)
    j = (f'  <joint name="joint" type="{kind}">\n    <parent link="base"/><child link="part"/>\n'
         f'    <origin xyz="{_fmt(origin)}" rpy="0 0 0"/>\n    <axis xyz="{_fmt(joint.axis)}"/>\n'
         f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="100" velocity="10"/>\n'
         f'  </joint>\n')
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n{_URDF_MUJOCO}{body}{j}</robot>\n'


def mjcf_text(joint, meshes: dict[str, str], name: str = "object") -> str:
    assets = "".join(f'    <mesh name="{k}" file={quoteattr(v)}/>\n' for k, v in meshes.items())
    lo, hi = joint.limits
    static_geom = ('      <geom type="mesh" mesh="static"/>\n' if "static" in meshes else "")
    moving_geom = ('        <geom type="mesh" mesh="moving"/>\n' if "moving" in meshes else "")
    if joint.type == "free":
        key = "moving" if "moving" in meshes else "static"
        geom = f'      <geom type="mesh" mesh="{key}"/>\n' if key in meshes else ""
        world = f'    <body name="part">\n      <freejoint name="free"/>\n{geom}    </body>\n'
    else:
        kind = "hinge" if joint.type == "revolute" else "slide"
        pos = joint.pivot if joint.type == "revolute" else np.zeros(3)
        world = (f'    <body name="base">\n{static_geom}'
                 f'      <body name="part">\n'
                 f'        <joint name="joint" type="{kind}" pos="{_fmt(pos)}" '
                 f'axis="{_fmt(joint.axis)}" range="{lo:.9g} {hi:.9g}" limited="true"/>\n'
                 f'{moving_geom}      </body>\n    </body>\n')
    return (f'<mujoco model="{name}">\n  <compiler angle="radian" meshdir="."/>\n'
            f'  <asset>\n{assets}  </asset>\n  <worldbody>\n{world}  </worldbody>\n'
            f'</mujoco>\n')


def write_articulated(out: str | Path, joint, labels: np.ndarray, means: np.ndarray, mesh,
                      camera, evidence: dict, label_confidence=None, extra=None):
    """Write articulation.json, part_labels.npy, meshes/*.obj, object.urdf and object.xml
    into the folder ``out`` (each file atomically). Returns the (static, moving) meshes (None
    without a mesh)."""
    from arthoi.io import write_npy

    out = Path(out)
    write_json(out / "articulation.json",
               articulation_record(joint, labels, camera, evidence, label_confidence, extra))
    write_npy(out / "part_labels.npy", np.asarray(labels, bool))
    meshes = {}
    static = moving = None
    if mesh is not None:
        static, moving = object_parts(mesh, means, labels, joint.type)
        meshes = write_meshes(out, static, moving)
    for fname, text in (("object.urdf", urdf_text(joint, meshes)),
                        ("object.xml", mjcf_text(joint, meshes))):
        with atomic_path(out / fname) as tmp:
            tmp.write_text(text)
    return static, moving
