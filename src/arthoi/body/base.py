"""The body-model interface every stage uses.

Conventions: world frame z-up, metres. ``global_orient`` is the root joint's rotation in the
world (axis-angle), ``transl`` the root joint's world position. ``body_pose`` holds one axis-angle
per non-root joint in the model's own local convention (documented by each backend). Everything
is a torch tensor and differentiable.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class BodyParams:
    """Per-frame body parameters for T frames.

    Attributes:
        global_orient: [T, 3] axis-angle of the root in the world frame.
        transl: [T, 3] world position of the root joint (metres).
        body_pose: [T, J-1, 3] axis-angle per non-root joint.
        shape: [S] shape parameters, one per clip (Anny: phenotype values in [0, 1]).
    """

    global_orient: torch.Tensor
    transl: torch.Tensor
    body_pose: torch.Tensor
    shape: torch.Tensor

    @property
    def num_frames(self) -> int:
        return self.transl.shape[0]

    def detach(self) -> "BodyParams":
        return BodyParams(*(t.detach().clone() for t in
                            (self.global_orient, self.transl, self.body_pose, self.shape)))

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {
            "global_orient": self.global_orient.detach().cpu().numpy().astype(np.float32),
            "transl": self.transl.detach().cpu().numpy().astype(np.float32),
            "body_pose": self.body_pose.detach().cpu().numpy().astype(np.float32),
            "shape": self.shape.detach().cpu().numpy().astype(np.float32),
        }


@dataclass
class BodyOutput:
    """Posed body for T frames (world frame).

    Attributes:
        vertices: [T, V, 3], or [T, V', 3] when a vertex subset was asked for.
        joints: [T, J, 3] joint positions (joint heads), ordered as ``joint_names``.
        joint_frames: [T, J, 4, 4] world pose of each joint's frame.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    joint_frames: torch.Tensor


class BodyModel(ABC):
    """A differentiable parametric body model."""

    name: str
    joint_names: list[str]
    shape_names: list[str]

    @property
    @abstractmethod
    def faces(self) -> np.ndarray:
        """[F, 3] triangle indices."""

    @property
    @abstractmethod
    def num_vertices(self) -> int: ...

    @abstractmethod
    def default_shape(self) -> torch.Tensor:
        """[S] the mean shape."""

    @abstractmethod
    def forward(self, params: BodyParams, vertex_ids: torch.Tensor | None = None) -> BodyOutput:
        """Pose the body; ``vertex_ids`` [V'] restricts the (costly) skinning to a subset."""

    @abstractmethod
    def vertex_joint(self) -> np.ndarray:
        """[V] index of the joint that most influences each vertex."""

    def joint_index(self, name: str) -> int:
        return self.joint_names.index(name)

    @abstractmethod
    def hand_joint_names(self, side: str) -> list[str]:
        """Joints of one hand (``side`` in {"left", "right"}), wrist first."""

    @abstractmethod
    def palm_joint_names(self, side: str) -> list[str]:
        """Joints of one hand's palm side that meet what the hand holds: the wrist, the
        metacarpals (where the model has them) and each finger's first segment."""

    @abstractmethod
    def foot_joint_names(self, side: str, all_joints: bool = False) -> list[str]:
        """[ankle, toe] joints of one foot; every foot and toe joint with ``all_joints``."""

    def zero_params(self, num_frames: int, dtype=torch.float32) -> BodyParams:
        j = len(self.joint_names)
        return BodyParams(
            global_orient=torch.zeros(num_frames, 3, dtype=dtype),
            transl=torch.zeros(num_frames, 3, dtype=dtype),
            body_pose=torch.zeros(num_frames, j - 1, 3, dtype=dtype),
            shape=self.default_shape().to(dtype),
        )

    def _vertices_of_joints(self, names: list[str]) -> np.ndarray:
        ids = [self.joint_index(n) for n in names]
        return np.nonzero(np.isin(self.vertex_joint(), ids))[0]

    def hand_vertex_ids(self, side: str) -> np.ndarray:
        """[Vh] vertices dominated by the joints of one hand."""
        return self._vertices_of_joints(self.hand_joint_names(side))

    def palm_vertex_ids(self, side: str) -> np.ndarray:
        """[Vp] vertices dominated by the palm joints of one hand (a subset of the hand's)."""
        return self._vertices_of_joints(self.palm_joint_names(side))

    def foot_vertex_ids(self, side: str) -> np.ndarray:
        return self._vertices_of_joints(self.foot_joint_names(side, all_joints=True))
