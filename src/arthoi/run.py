"""``arthoi run``: the reconstruction of one scene folder into a run folder (SPEC §2.2).

The run folder is built under a temporary name and swapped into place only when complete, so
a failed run never leaves a half-written folder nor destroys a previous good one. It records
the config it used (``config.json``) and what each step took (``run.json``).
"""

from __future__ import annotations

import time
from pathlib import Path

from arthoi.config import Config
from arthoi.io import atomic_dir, write_json


def run_scene(scene_dir: str | Path, out: str | Path, config: Config | None = None,
              use_cache: bool = True, log=print) -> dict:
    """Observations, Stage I, then Stage II when a person is in the video; writes the run
    folder and returns its summary."""
    from arthoi import __version__
    from arthoi.export.articulated import write_articulated
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene
    from arthoi.scene.gaussians import read_gaussians_ply
    from arthoi.stage1.pipeline import _load_mesh, reconstruct_object

    cfg = config or Config()
    t0 = time.perf_counter()
    scene = load_scene(scene_dir)
    obs = observe(scene, cfg, use_cache=use_cache)
    t_obs = time.perf_counter() - t0
    log(f"observations: {t_obs:.1f} s")
    t1 = time.perf_counter()
    result = reconstruct_object(scene, obs, cfg)
    t_s1 = time.perf_counter() - t1
    j = result.joint
    log(f"stage I: {j.type}, {int(result.labels.sum())} of {len(result.labels)} Gaussians "
        f"move, limits [{j.limits[0]:.3f}, {j.limits[1]:.3f}] "
        f"{'rad' if j.type == 'revolute' else 'm' if j.type == 'prismatic' else ''}, "
        f"{t_s1:.1f} s")
    g = read_gaussians_ply(scene.object_gaussians)
    notes: list[str] = []
    timings = {"observations": t_obs, "stage1": t_s1,
               **{f"stage1.{k}": v for k, v in result.timings.items()}}
    human = None
    if obs.motion is None:
        notes.append("no person in the video: stage II skipped")
    else:
        from arthoi.stage2.pipeline import reconstruct_human

        t2 = time.perf_counter()
        human = reconstruct_human(scene, obs, result, cfg)
        timings["stage2"] = time.perf_counter() - t2
        timings |= {f"stage2.{k}": v for k, v in human.timings.items()}
        notes += human.notes
        c = human.motion.contacts
        log(f"stage II: hands in contact on {int(c[:, 0].sum())} (left) and "
            f"{int(c[:, 1].sum())} (right) of {len(c)} frames, {timings['stage2']:.1f} s")
    summary = {
        "format": "arthoi.run/1", "version": __version__, "scene": str(Path(scene_dir)),
        "prompt": scene.prompt, "joint_type": j.type, "notes": notes,
        "timings_s": timings, "stage1_stats": result.stats,
    }
    mesh = _load_mesh(scene)
    with atomic_dir(out) as tmp:
        static, moving = write_articulated(
            tmp, j, result.labels, g.means, mesh, scene.camera, result.evidence,
            result.label_confidence,
            extra={"frame_motion_poses": result.frame_motion.poses.tolist()})
        write_outputs(tmp, scene, obs, j.poses, static, moving, human)
        write_json(tmp / "config.json", cfg.to_dict())
        write_json(tmp / "run.json", summary)
    log(f"run written to {out}")
    return summary


def write_outputs(folder: Path, scene, obs, poses, static, moving, human) -> None:
    """human.npz (with a person), scene.glb, overlay.mp4 and orbit.mp4 into ``folder``."""
    from arthoi.export.gltf import write_scene_glb
    from arthoi.export.video import write_videos

    verts = faces = hands = contacts = None
    if human is not None:
        m = human.motion
        body = human.body
        faces = body.faces
        verts, contacts = m.vertices, m.contacts
        hands = {s: body.hand_vertex_ids(s) for s in ("left", "right")}
        write_human_npz(folder / "human.npz", human, body, scene.fps)
    write_scene_glb(folder / "scene.glb", scene.fps, poses, static, moving, verts, faces)
    write_videos(folder, obs.frames, scene.fps, scene.camera, poses, static, moving, verts,
                 faces, hands, contacts)


def write_human_npz(path: Path, human, body, fps: float) -> None:
    """The refined human (format "arthoi.human/1", see docs/formats.md)."""
    import numpy as np

    from arthoi.io import write_npz

    m = human.motion
    c = human.contacts
    write_npz(path, format=np.array("arthoi.human/1"), model=np.array(body.name),
              fps=np.array(float(fps)), **m.params.to_numpy(),
              shape_names=np.array(body.shape_names), joints=m.joints,
              joint_names=np.array(m.joint_names), vertices=m.vertices,
              faces=body.faces.astype(np.int32), contacts=m.contacts, grasp=m.grasp.astype(
                  np.float32), contact_targets=c.targets.astype(np.float32),
              interaction=c.interaction, initial_joints=human.initial_joints.astype(np.float32))
