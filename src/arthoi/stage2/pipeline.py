"""Stage II (SPEC §3.3): the human's motion refined on the Stage-I object, held fixed.

    contacts (interaction frames, 3D hand targets on the part) -> whole-clip body
    optimisation (keypoints, silhouette, prior, contact, collision, foot sliding, smoothness)
    -> fingers closed on the part while a hand holds it

The object's signed distance comes from its mesh split by the Stage-I labels (each part on a
grid in its own frame, ``stage2.sdf``). Nothing here reads the scene's ``gt/``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from arthoi.config import Config
from arthoi.stage2.contacts import ContactTargets, find_contacts
from arthoi.stage2.optimise import HumanMotion, refine_human


@dataclass
class Stage2Result:
    """The refined human and the contacts it was refined to (world frame).

    Attributes:
        motion: the refined body.
        body: the body model it was refined with.
        contacts: the contact frames and targets.
        initial_joints: [T, J, 3] the initial motion's joints (for comparison).
        notes: what was left out (no mesh: no collision term).
        timings: seconds per step.
    """

    motion: HumanMotion
    body: object
    contacts: ContactTargets
    initial_joints: np.ndarray
    notes: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def object_sdf(scene, gaussians, labels: np.ndarray, joint_type: str, spacing: float):
    """The reconstructed object's ``ObjectSDF`` (None when the scene has no mesh)."""
    from arthoi.export.articulated import object_parts
    from arthoi.stage1.pipeline import _load_mesh
    from arthoi.stage2.sdf import ObjectSDF

    mesh = _load_mesh(scene)
    if mesh is None:
        return None
    return ObjectSDF.from_meshes(*object_parts(mesh, gaussians.means, labels, joint_type),
                                 spacing)


@dataclass
class Stage2Inputs:
    """What Stage II needs besides its loss settings: the object's signed distance, its
    rendered views (part moved per frame) and the contacts. They depend on the scene, the
    observations, Stage I and the contact settings only, so ablations share them."""

    body: object
    poses: np.ndarray
    sdf: object
    view: object
    contacts: ContactTargets
    notes: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def prepare_human(scene, obs, stage1, config: Config | None = None, body=None
                  ) -> Stage2Inputs:
    """Steps 1-2 of Stage II: contact frames and targets, and the object's distance field."""
    from arthoi.body import load_body_model
    from arthoi.errors import ArthoiError
    from arthoi.perception.object_view import render_object
    from arthoi.scene.gaussians import read_gaussians_ply
    from arthoi.stage1.joint_opt import hand_centres

    cfg = config or Config()
    cfg.stage2.validate()
    if obs.motion is None or obs.keypoints is None:
        raise ArthoiError(f"{scene.root}: stage II needs a person in the video (no initial "
                          "motion was found)")
    timings: dict[str, float] = {}
    notes: list[str] = []
    t0 = time.perf_counter()
    if body is None:
        body = load_body_model(obs.motion.model)
    g = read_gaussians_ply(scene.object_gaussians)
    joint = stage1.joint
    poses = np.asarray(joint.poses, np.float64)
    sdf = object_sdf(scene, g, stage1.labels, joint.type, cfg.stage2.sdf_spacing_m)
    if sdf is None:
        notes.append("the scene has no object mesh: no collision term")
    timings["sdf"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    view = render_object(g, scene.camera, stage1.labels, poses)
    hands = hand_centres(obs.motion.joints, list(obs.motion.joint_names))
    contacts = find_contacts(obs, scene.camera, g, stage1.labels, poses, hands, cfg.stage2,
                             full_view=view)
    for grasp in contacts.grasps:
        for hand, why in grasp["refused"].items():
            notes.append(f"frames {grasp['frames'][0]}-{grasp['frames'][1] - 1}: no contact "
                         f"for the {hand} hand: {why} (the object's motion is not what the "
                         "hand did)")
    timings["contacts"] = time.perf_counter() - t1
    return Stage2Inputs(body, poses, sdf, view, contacts, notes, timings)


def reconstruct_human(scene, obs, stage1, config: Config | None = None, body=None,
                      inputs: Stage2Inputs | None = None) -> Stage2Result:
    """Run Stage II on a scene with a person, given its observations and Stage-I result
    (``inputs``: from :func:`prepare_human`, to share them between runs)."""
    cfg = config or Config()
    t0 = time.perf_counter()
    inputs = inputs or prepare_human(scene, obs, stage1, cfg, body)
    motion = refine_human(inputs.body, obs.motion, obs.keypoints, obs.human_masks,
                          inputs.view.mask(), scene.camera,
                          (scene.floor_normal, scene.floor_offset), inputs.sdf, inputs.poses,
                          inputs.contacts, cfg.stage2, cfg.body_fit)
    timings = {**inputs.timings, **motion.timings,
               "total": time.perf_counter() - t0 + sum(inputs.timings.values())}
    return Stage2Result(motion, inputs.body, inputs.contacts, obs.motion.joints,
                        list(inputs.notes), timings)
