"""Anny (NAVER, Apache-2.0 code, CC0 assets) behind :class:`BodyModel`.

Anny is z-up with the body facing -y at rest; the root joint sits at the pelvis. ``body_pose``
is Anny's "local-ref" parameterisation: each joint's rotation about its head, expressed in
world-aligned axes of the rest pose. The first ``Anny()`` builds a ~790 MB cache
(``ANNY_CACHE_DIR``, about a minute); later loads take well under a second.
"""

from __future__ import annotations

import numpy as np
import roma
import torch

from arthoi.body.base import BodyModel, BodyOutput, BodyParams

_SIDE = {"left": "L", "right": "R"}


class AnnyBody(BodyModel):
    name = "anny"

    def __init__(self, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        import anny

        self.model = anny.Anny().to(dtype=dtype, device=device)
        self.dtype, self.device = dtype, torch.device(device)
        self.joint_names = list(self.model.bone_labels)
        self.shape_names = list(self.model.phenotype_labels)
        self._faces = self.model.get_triangular_faces().cpu().numpy().astype(np.int64)
        w = self.model.vertex_bone_weights
        self._weights = w.to(dtype)
        self._bone_ids = self.model.vertex_bone_indices
        idx = torch.argmax(w, dim=1)
        self._rest_cache = None
        self._vertex_joint = torch.gather(self._bone_ids, 1, idx[:, None])[:, 0].cpu().numpy()

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @property
    def num_vertices(self) -> int:
        return int(self.model.template_vertices.shape[0])

    def default_shape(self) -> torch.Tensor:
        return torch.full((len(self.shape_names),), 0.5, dtype=self.dtype)

    def vertex_joint(self) -> np.ndarray:
        return self._vertex_joint

    def hand_joint_names(self, side: str) -> list[str]:
        s = _SIDE[side]
        return [n for n in self.joint_names
                if n.endswith(f".{s}") and (n.startswith(("wrist", "finger", "metacarpal")))]

    def palm_joint_names(self, side: str) -> list[str]:
        return [n for n in self.hand_joint_names(side)
                if n.startswith(("wrist", "metacarpal")) or n.split(".")[0].endswith("-1")]

    def foot_joint_names(self, side: str, all_joints: bool = False) -> list[str]:
        s = _SIDE[side]
        if all_joints:
            return [n for n in self.joint_names
                    if n.endswith(f".{s}") and n.startswith(("foot", "toe"))]
        return [f"foot.{s}", f"toe1-1.{s}"]

    def _deltas(self, params: BodyParams) -> torch.Tensor:
        """[T, J, 4, 4] Anny delta transforms from axis-angle parameters."""
        t = params.num_frames
        rotvecs = torch.cat([params.global_orient[:, None], params.body_pose], dim=1)
        R = roma.rotvec_to_rotmat(rotvecs.to(self.dtype))
        D = torch.zeros(t, len(self.joint_names), 4, 4, dtype=self.dtype, device=self.device)
        D[..., :3, :3] = R
        D[:, 0, :3, 3] = params.transl.to(self.dtype)
        D[..., 3, 3] = 1.0
        return D

    def rest(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rest-pose vertices [1, V, 3] and joint poses [1, J, 4, 4] for a shape [S]."""
        m = self.model
        coeffs = m._get_phenotype_blendshape_coefficients(
            shape.to(self.dtype)[None],
            torch.zeros(1, len(m.local_change_labels), dtype=self.dtype),
            torch.zeros(1, len(m.facial_action_labels), dtype=self.dtype),
        )
        return m.get_rest_model(coeffs)

    def forward(self, params: BodyParams, vertex_ids: torch.Tensor | None = None) -> BodyOutput:
        if params.shape.requires_grad:
            rest = self.rest(params.shape)
        else:
            # The rest model of a fixed shape is the same at every step of an optimisation.
            key = params.shape.detach().cpu().numpy().tobytes()
            if self._rest_cache is None or self._rest_cache[0] != key:
                with torch.no_grad():
                    self._rest_cache = (key, self.rest(params.shape))
            rest = self._rest_cache[1]
        D = self._deltas(params)
        transforms, poses = self.model.get_bone_transforms(D, rest["rest_bone_poses"])
        if vertex_ids is None:
            verts = self.model.get_skinned_vertices(
                rest["rest_vertices"].expand(D.shape[0], -1, -1), transforms)
        else:
            verts = linear_blend_skinning(rest["rest_vertices"][0, vertex_ids], transforms,
                                          self.dense_weights(vertex_ids))
        return BodyOutput(vertices=verts, joints=poses[..., :3, 3], joint_frames=poses)


    def dense_weights(self, vertex_ids: torch.Tensor) -> torch.Tensor:
        """[V', J] skinning weights of a vertex subset as a dense matrix."""
        ids = torch.as_tensor(vertex_ids)
        W = torch.zeros(len(ids), len(self.joint_names), dtype=self.dtype)
        W.scatter_add_(1, self._bone_ids[ids], self._weights[ids])
        return W


def linear_blend_skinning(rest_vertices: torch.Tensor, transforms: torch.Tensor,
                          weights: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning in plain torch (one matmul blends the transforms).

    Args:
        rest_vertices: [V, 3] rest-pose positions.
        transforms: [T, J, 4, 4] rest-to-posed joint transforms.
        weights: [V, J] dense skinning weights (rows sum to 1).
    Returns:
        [T, V, 3] posed vertices.
    """
    t, j = transforms.shape[:2]
    top = transforms[..., :3, :].reshape(t, j, 12)
    blended = torch.einsum("vj,tjk->tvk", weights, top).reshape(t, -1, 3, 4)
    return (blended[..., :3] @ rest_vertices[None, :, :, None])[..., 0] + blended[..., 3]
