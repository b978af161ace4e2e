"""Self-consistency checks of a generated scene's ground truth (used by tests and benchmarks).

Reads ``gt/`` on purpose: this is the measuring side, never the reconstruction.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from arthoi.scene.format import load_scene
from arthoi.scene.gaussians import read_gaussians_ply
from arthoi.scene.video import read_depth_png, read_mask_png


def part_mask_consistency(scene_dir: Path, depth_tol: float = 0.006) -> float:
    """Fraction of (frame, visible moving-part Gaussian) pairs whose centre, moved by the gt
    part pose and projected, lands inside the gt part mask. A Gaussian counts as visible where
    its camera depth is within ``depth_tol`` of the rendered depth (nothing in front of it)."""
    scene = load_scene(scene_dir, check_files=False)
    g = read_gaussians_ply(scene.object_gaussians)
    labels = np.load(scene.root / "gt" / "part_labels.npy")
    poses = np.load(scene.root / "gt" / "part_poses.npy")
    x0 = g.means[labels].astype(np.float64)
    inside = total = 0
    for t in range(len(poses)):
        xt = x0 @ poses[t, :3, :3].T + poses[t, :3, 3]
        uv, z = scene.camera.project(xt)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)  # OpenCV pixels
        ok = (u >= 0) & (v >= 0) & (u < scene.camera.width) & (v < scene.camera.height) & (z > 0)
        depth = read_depth_png(scene.root / "gt" / "depth" / f"{t:05d}.png")
        mask = read_mask_png(scene.root / "gt" / "masks" / "part" / f"{t:05d}.png")
        u, v, z = u[ok], v[ok], z[ok]
        visible = np.abs(depth[v, u] - z) < depth_tol
        inside += int(mask[v[visible], u[visible]].sum())
        total += int(visible.sum())
    return inside / max(total, 1)


def _primitives(scene_dir: Path):
    from arthoi.priors.procedural.primitives import Primitive

    raw = json.loads((scene_dir / "gt" / "object_primitives.json").read_text())
    return [Primitive(r["kind"], np.asarray(r["size"]), np.asarray(r["pose"]), "", r["moving"],
                      r["role"]) for r in raw]


def contact_and_penetration(scene_dir: str | Path) -> tuple[float, float, int]:
    """Measured from gt/human.npz, gt/contacts.npy, gt/part_poses.npy and the exact solid:
    (largest distance (m) from the closest vertex of a holding hand to the handle over the
    labelled contact frames, deepest body vertex inside the object (m, >= 0) over all frames,
    number of frames where the part moves with no hand labelled in contact)."""
    from arthoi.priors.procedural.primitives import sdf_numpy

    scene_dir = Path(scene_dir)
    prims = _primitives(scene_dir)
    handles = [p for p in prims if p.role == "handle"]
    human = np.load(scene_dir / "gt" / "human.npz")
    verts = human["vertices"].astype(np.float64)
    contacts = np.load(scene_dir / "gt" / "contacts.npy")
    poses = np.load(scene_dir / "gt" / "part_poses.npy")
    from arthoi.priors.procedural.generator import _body_model

    body = _body_model(str(human["model"]))
    art = json.loads((scene_dir / "gt" / "articulation.json").read_text())
    states = np.asarray(art["states"])
    step = np.abs(np.diff(states)) > 1e-3
    moving = np.zeros(len(states), bool)
    moving[1:] |= step
    moving[:-1] |= step
    undriven = int((moving & ~contacts.any(1)).sum())
    worst_contact, worst_pen = 0.0, 0.0
    for t in range(len(verts)):
        worst_pen = max(worst_pen, float(-sdf_numpy(prims, verts[t], poses[t]).min()))
        for k, side in enumerate(("left", "right")):
            if contacts[t, k]:
                d = sdf_numpy(handles, verts[t, body.hand_vertex_ids(side)], poses[t]).min()
                worst_contact = max(worst_contact, float(d))
    return worst_contact, max(worst_pen, 0.0), undriven


def check_ground_truth(scene_dir: str | Path) -> dict:
    """Measured consistency figures of a generated scene (see docs/formats.md)."""
    scene_dir = Path(scene_dir)
    frac = part_mask_consistency(scene_dir)
    contact, pen, undriven = contact_and_penetration(scene_dir)
    body_v, hand_v = joint_speeds(scene_dir)
    return {
        "part_mask_inside": frac,
        "max_hand_handle_distance_m": contact,
        "max_penetration_m": pen,
        "undriven_frames": undriven,
        "max_body_speed_m_s": body_v,
        "max_hand_speed_m_s": hand_v,
        "ok": bool(frac >= 0.95 and contact <= 0.02 and pen <= 0.01 and undriven == 0),
    }


def joint_speeds(scene_dir: str | Path) -> tuple[float, float]:
    """Fastest body and hand joint speed (m/s) of the true motion (gt/human.npz at the
    scene's fps); 0 without a person."""
    from arthoi.priors.procedural.choreography import max_speeds

    scene_dir = Path(scene_dir)
    path = scene_dir / "gt" / "human.npz"
    if not path.exists():
        return 0.0, 0.0
    gt = np.load(path)
    fps = json.loads((scene_dir / "scene.json").read_text())["fps"]
    return max_speeds(gt["joints"], [str(n) for n in gt["joint_names"]], fps)
