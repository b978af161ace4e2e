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
    """Observations, then Stage I; writes the run folder and returns its summary."""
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
    notes = []
    if scene.has_human:
        notes.append("stage II (human motion) is not part of this release yet")
    else:
        notes.append("no person in the video: stage II skipped")
    summary = {
        "format": "arthoi.run/1", "version": __version__, "scene": str(Path(scene_dir)),
        "prompt": scene.prompt, "joint_type": j.type, "notes": notes,
        "timings_s": {"observations": t_obs, "stage1": t_s1, **{
            f"stage1.{k}": v for k, v in result.timings.items()}},
        "stage1_stats": result.stats,
    }
    with atomic_dir(out) as tmp:
        write_articulated(tmp, j, result.labels, g.means, _load_mesh(scene), scene.camera,
                          result.evidence, result.label_confidence,
                          extra={"frame_motion_poses": result.frame_motion.poses.tolist()})
        write_json(tmp / "config.json", cfg.to_dict())
        write_json(tmp / "run.json", summary)
    log(f"run written to {out}")
    return summary
