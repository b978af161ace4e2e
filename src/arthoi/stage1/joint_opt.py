"""The single-stage baseline (SPEC §3.2.7, the paper's "joint optimisation"): the object and
the human solved together, frame by frame, instead of the object first.

Every frame optimises the part's motion xi(t) and an offset d(t) [3] of the whole initial body
(world frame) at once. Besides Stage I's losses:

- the body must keep its image: its joints' projections stay where the initial motion put
  them (d may slide along the viewing rays, which is what a single view leaves open);
- a prior holds d near 0;
- on frames where a hand's projection lies on the moving part's mask, that hand touches the
  part: the distance from the hand's centre to the nearest moving Gaussian (moved by xi(t)).

The coupling lets the monocular body's depth error pull the object (and the object's errors
the hand): the reason the paper decouples the stages. Frames: world; pixels OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from arthoi.perception.masks import grow_masks
from arthoi.stage1.motion import MotionData, project


def hand_centres(joints: np.ndarray, names: list[str]) -> np.ndarray:
    """[T, 2, 3] mean position of each hand's joints (left, right) for Anny or SMPL-X
    joint names."""
    out = []
    for side, s, word in (("left", "L", "left"), ("right", "R", "right")):
        ids = [i for i, n in enumerate(names)
               if (n.endswith(f".{s}") and n.startswith(("wrist", "finger", "metacarpal")))
               or (n.startswith(f"{word}_") and any(k in n for k in (
                   "wrist", "index", "middle", "ring", "pinky", "thumb")))]
        if not ids:
            raise ValueError(f"no {side}-hand joints among the body's joint names")
        out.append(joints[:, ids].mean(1))
    return np.stack(out, 1)


@dataclass
class HumanCoupling:
    """Per-frame coupling of the body to the part (see the module docstring); ``dim`` = 3."""

    data: MotionData
    joints: torch.Tensor  # [T, J, 3] initial motion (world)
    joints_px: torch.Tensor  # [T, J, 2] their projections
    hands: torch.Tensor  # [T, 2, 3]
    contact: torch.Tensor  # [T, 2] bool: the hand's projection is on the part's mask
    dim: int = 3

    @classmethod
    def build(cls, data: MotionData, motion, part_masks: np.ndarray) -> "HumanCoupling":
        """From the initial motion (``InitialMotion``) and the part masks [T, H, W] bool."""
        joints = torch.as_tensor(motion.joints, dtype=torch.float32)
        hands = torch.as_tensor(hand_centres(motion.joints, list(motion.joint_names)),
                                dtype=torch.float32)
        with torch.no_grad():
            px = project(data, joints)
            hpx = project(data, hands).numpy()
        T, H, W = part_masks.shape
        grown = grow_masks(part_masks, data.config.coupling_contact_margin_px)
        contact = np.zeros((T, 2), bool)
        for t in range(T):
            c = np.clip(np.round(hpx[t]).astype(int), 0, [W - 1, H - 1])
            contact[t] = grown[t, c[:, 1], c[:, 0]]
        return cls(data, joints, px, hands, torch.as_tensor(contact))

    def loss(self, t: int, d: torch.Tensor, R: torch.Tensor, tr: torch.Tensor) -> dict:
        c = self.data.config
        sig = c.track_sigma * self.data.diag_px
        body = ((project(self.data, self.joints[t] + d) - self.joints_px[t]) / sig
                ).pow(2).sum(-1).mean()
        terms = {"body": c.w_coupling_body * body,
                 "body_prior": c.w_coupling_prior * (d / c.coupling_prior_sigma_m).pow(2).sum()}
        if bool(self.contact[t].any()):
            part = self.data.moving["means"] @ R.T + tr
            h = self.hands[t][self.contact[t]] + d
            dist = torch.cdist(h, part).min(1).values
            terms["contact"] = c.w_coupling_contact * (
                dist / c.coupling_contact_sigma_m).pow(2).mean()
        return terms
