"""SMPL-X behind :class:`BodyModel`, from a licensed model file the user supplies.

The model arrays are read with ``np.load(allow_pickle=False)`` (the official ``.npz`` also holds
pickled dictionaries we never need), and the forward pass is the ``smplx`` package's functional
core (``smplx.lbs``) on those arrays; tests compare it with a direct ``smplx.SMPLX`` call.

Conventions. SMPL-X's canonical frame is y-up with the body facing +z; our world is z-up and Anny
faces -y at rest, so the backend bakes in the fixed rotation ``R_ZUP`` (x -> x, y -> z, z -> -y):
the rest body stands along +z and faces -y, like Anny. ``global_orient`` is the root rotation in
the world *after* that fix: the root of the posed model is ``R(global_orient) @ R_ZUP``. ``transl``
is the world position of the pelvis joint (not SMPL-X's ``transl``, which is added to the
shape-dependent rest pelvis). ``body_pose`` [T, 54, 3] is SMPL-X's own parent-relative axis-angle
per joint, in SMPL-X joint order without the root: 21 body joints, jaw, left eye, right eye,
15 left-hand and 15 right-hand joints; the hand rotations are offsets from the model's mean hand
pose unless ``flat_hand_mean`` (GVHMR uses the mean hand pose). ``shape`` holds ``num_betas`` betas;
expression is zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import roma
import torch

from arthoi.body.base import BodyModel, BodyOutput, BodyParams
from arthoi.errors import SceneError

# SMPL-X's 55 skeleton joints, in the model's order (the ``smplx`` package's JOINT_NAMES[:55]).
SMPLX_JOINT_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
    *[f"{s}_{f}{i}" for s in ("left", "right")
      for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)],
]
NUM_BODY_JOINTS = 21
NUM_HAND_JOINTS = 15

# Surface points of the SMPL-X mesh (the ``smplx`` package's VERTEX_IDS["smplx"]); used to
# place keypoints that are not skeleton joints (face, heels, toes).
SMPLX_VERTEX_IDS = {
    "nose": 9120, "right_eye": 9929, "left_eye": 9448, "right_ear": 616, "left_ear": 6,
    "left_big_toe": 5770, "left_small_toe": 5780, "left_heel": 8846,
    "right_big_toe": 8463, "right_small_toe": 8474, "right_heel": 8635,
    "left_index_tip": 4933, "left_pinky_tip": 5286, "left_thumb_tip": 5361,
    "right_index_tip": 7669, "right_pinky_tip": 8022, "right_thumb_tip": 8079,
}

# y-up, facing +z  ->  z-up, facing -y.
R_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

_REQUIRED = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")


def _read_model_file(path: Path) -> dict[str, np.ndarray]:
    """The arrays the forward pass needs, validated; raises SceneError naming the file."""
    if path.suffix.lower() != ".npz":
        raise SceneError(path, "SMPL-X model must be an .npz file (pickled .pkl models are not "
                               "loaded; convert them to .npz)")
    if not path.is_file():
        raise SceneError(path, "SMPL-X model file does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _REQUIRED if k not in z.files]
            if missing:
                raise SceneError(path, f"not an SMPL-X model: missing {', '.join(missing)}")
            data = {k: np.asarray(z[k]) for k in _REQUIRED}
            for k in ("hands_meanl", "hands_meanr"):
                if k in z.files:
                    data[k] = np.asarray(z[k])
    except SceneError:
        raise
    except (OSError, ValueError, EOFError) as e:  # zip/npy corruption, object arrays
        raise SceneError(path, f"cannot read SMPL-X model ({e.__class__.__name__}: {e})") from None
    v = data["v_template"]
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] <= max(SMPLX_VERTEX_IDS.values()):
        raise SceneError(path, f"v_template must be [V, 3] with V >= 10000 (SMPL-X), "
                               f"got {list(v.shape)}")
    n_v, n_j = v.shape[0], len(SMPLX_JOINT_NAMES)
    expect = {"J_regressor": (n_j, n_v), "weights": (n_v, n_j), "kintree_table": (2, n_j)}
    for k, shp in expect.items():
        if data[k].shape != shp:
            raise SceneError(path, f"{k} must be {list(shp)}, got {list(data[k].shape)}")
    if data["shapedirs"].ndim != 3 or data["shapedirs"].shape[:2] != (n_v, 3):
        raise SceneError(path, f"shapedirs must be [V, 3, B], got {list(data['shapedirs'].shape)}")
    if data["posedirs"].shape != (n_v, 3, 9 * (n_j - 1)):
        raise SceneError(path, f"posedirs must be [{n_v}, 3, {9 * (n_j - 1)}], "
                               f"got {list(data['posedirs'].shape)}")
    return data


def resolve_model_path(path: str | Path, gender: str = "neutral") -> Path:
    """A model file, or ``SMPLX_{GENDER}.npz`` inside a folder."""
    p = Path(path)
    return p / f"SMPLX_{gender.upper()}.npz" if p.is_dir() else p


class SmplxBody(BodyModel):
    """SMPL-X (``smplx`` package's LBS) on a user-supplied model file. See the module docstring
    for the frames and the meaning of each parameter."""

    name = "smplx"

    def __init__(self, model_path: str | Path, gender: str = "neutral", num_betas: int = 10,
                 flat_hand_mean: bool = False, dtype: torch.dtype = torch.float32):
        self.path = resolve_model_path(model_path, gender)
        data = _read_model_file(self.path)
        self.dtype = dtype
        self.gender = gender
        self.flat_hand_mean = flat_hand_mean
        as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=dtype)  # noqa: E731
        nb = min(num_betas, data["shapedirs"].shape[2])
        self.v_template = as_t(data["v_template"])  # [V, 3]
        self.shapedirs = as_t(data["shapedirs"][:, :, :nb])  # [V, 3, B]
        n_v = self.v_template.shape[0]
        # [P, V*3] as smplx.lbs expects (P = 9 * 54 pose-blend features).
        self.posedirs = as_t(data["posedirs"].reshape(n_v * 3, -1).T)
        self.J_regressor = as_t(data["J_regressor"])  # [J, V]
        self.lbs_weights = as_t(data["weights"])  # [V, J]
        parents = data["kintree_table"][0].astype(np.int64)
        parents[0] = -1
        self.parents = torch.as_tensor(parents)
        self._faces = data["f"].astype(np.int64)
        # Joints are linear in the betas: regress the template and the shape directions once.
        self.J_template = self.J_regressor @ self.v_template  # [J, 3]
        self.J_shapedirs = torch.einsum("jv,vkb->jkb", self.J_regressor, self.shapedirs)
        zeros = np.zeros(3 * NUM_HAND_JOINTS)
        hands = [zeros if flat_hand_mean else data.get(k, zeros) for k in
                 ("hands_meanl", "hands_meanr")]
        self.pose_mean = torch.zeros(len(SMPLX_JOINT_NAMES) - 1, 3, dtype=dtype)
        self.pose_mean[-2 * NUM_HAND_JOINTS:] = as_t(np.concatenate(hands)).reshape(-1, 3)
        self.R_zup = torch.as_tensor(R_ZUP, dtype=dtype)
        self.joint_names = list(SMPLX_JOINT_NAMES)
        self.shape_names = [f"beta{i}" for i in range(nb)]
        self._vertex_joint = self.lbs_weights.argmax(dim=1).numpy()

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_betas(self) -> int:
        return len(self.shape_names)

    def default_shape(self) -> torch.Tensor:
        return torch.zeros(self.num_betas, dtype=self.dtype)

    def vertex_joint(self) -> np.ndarray:
        return self._vertex_joint

    def hand_joint_names(self, side: str) -> list[str]:
        return [f"{side}_wrist"] + [n for n in self.joint_names
                                    if n.startswith(f"{side}_") and n[-1].isdigit()]

    def palm_joint_names(self, side: str) -> list[str]:
        return [n for n in self.hand_joint_names(side) if n.endswith(("_wrist", "1"))]

    def foot_joint_names(self, side: str, all_joints: bool = False) -> list[str]:
        return [f"{side}_ankle", f"{side}_foot"]

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """[J, 3] rest-pose joints in SMPL-X's canonical (y-up) frame for betas [B]."""
        return self.J_template + torch.einsum("jkb,b->jk", self.J_shapedirs,
                                              shape.to(self.dtype))

    def forward(self, params: BodyParams, vertex_ids: torch.Tensor | None = None) -> BodyOutput:
        from smplx.lbs import batch_rigid_transform, blend_shapes

        t = params.num_frames
        betas = params.shape.to(self.dtype)
        J = self.rest_joints(betas)
        ids = slice(None) if vertex_ids is None else torch.as_tensor(vertex_ids)
        v_shaped = self.v_template[ids] + blend_shapes(betas[None], self.shapedirs[ids])[0]
        root = roma.rotvec_to_rotmat(params.global_orient.to(self.dtype)) @ self.R_zup
        rest = roma.rotvec_to_rotmat(params.body_pose.to(self.dtype) + self.pose_mean)
        R = torch.cat([root[:, None], rest], dim=1)  # [T, J, 3, 3]
        # Pose-corrective blend shapes (restricted to the asked vertices).
        n_sub = v_shaped.shape[0]
        posedirs = self.posedirs.reshape(-1, self.num_vertices, 3)[:, ids].reshape(-1, n_sub * 3)
        eye = torch.eye(3, dtype=self.dtype)
        v_posed = v_shaped + ((R[:, 1:] - eye).reshape(t, -1) @ posedirs).reshape(t, n_sub, 3)
        joints, A = batch_rigid_transform(R, J.expand(t, -1, -1), self.parents, dtype=self.dtype)
        W = self.lbs_weights[ids]
        Tv = torch.einsum("vj,tjab->tvab", W, A)
        verts = (Tv[..., :3, :3] @ v_posed[..., None])[..., 0] + Tv[..., :3, 3]
        # World placement: the posed pelvis (at J[0]) moves to ``transl``.
        offset = (params.transl.to(self.dtype) - J[0])[:, None]
        frames = torch.zeros(t, len(self.joint_names), 4, 4, dtype=self.dtype)
        frames[..., :3, :3] = A[..., :3, :3]  # global joint rotations
        frames[..., :3, 3] = joints + offset
        frames[..., 3, 3] = 1.0
        return BodyOutput(vertices=verts + offset, joints=joints + offset, joint_frames=frames)

    def smplx_inputs(self, params: BodyParams) -> dict[str, torch.Tensor]:
        """The same body as keyword arguments of ``smplx.SMPLX(..., use_pca=False).forward``:
        its root rotation includes ``R_ZUP`` and its ``transl`` is ``transl - J0(betas)``, so a
        direct ``smplx`` call returns our world-frame vertices. For exporters and cross-checks."""
        t = params.num_frames
        root = roma.rotmat_to_rotvec(
            roma.rotvec_to_rotmat(params.global_orient.to(self.dtype)) @ self.R_zup)
        J0 = self.rest_joints(params.shape)[0]
        pose = params.body_pose.to(self.dtype)
        nb = NUM_BODY_JOINTS
        return {
            "betas": params.shape.to(self.dtype)[None].expand(t, -1),
            "global_orient": root,
            "body_pose": pose[:, :nb].reshape(t, -1),
            "jaw_pose": pose[:, nb], "leye_pose": pose[:, nb + 1], "reye_pose": pose[:, nb + 2],
            "left_hand_pose": pose[:, nb + 3:nb + 3 + NUM_HAND_JOINTS].reshape(t, -1),
            "right_hand_pose": pose[:, nb + 3 + NUM_HAND_JOINTS:].reshape(t, -1),
            "transl": params.transl.to(self.dtype) - J0,
        }

