"""``arthoi bench perception --suite NAME``: the observation step against ground truth.

For every scene of the suite (generated once, see :mod:`arthoi.bench.suites`) it runs the whole
observation step from scratch (no cache) plus Stage I's prompted moving-part masks, and prints:

- tracks: median end-point error (px) over truly visible (frame, track) pairs, and the
  fraction of tracks seeded on the moving part that end the clip right (visible within 4 px,
  or marked hidden where hidden) — :func:`arthoi.bench.perception_gt.evaluate_tracks`;
- part IoU: mean IoU of the dense moving-part mask (prompted by the stage's own dynamic/static
  tracks) with gt/masks/part over frames where the part has moved (state beyond 10 % of its
  range from the first frame);
- human IoU: mean IoU of the human masks with gt/masks/human over all frames;
- MPJPE (cm): the initial motion's limb joints vs gt in the world frame, no alignment; 2D
  keypoint error (px): the fitted body's landmarks projected vs the detected keypoints (and vs
  the gt body's projected landmarks);
- time (s): the observation step plus the part masks, and their split.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = (a | b).sum()
    return float((a & b).sum() / u) if u else 1.0


def _gt_masks(scene_dir: Path, kind: str, T: int) -> np.ndarray:
    from arthoi.scene.video import read_mask_png

    return np.stack([read_mask_png(scene_dir / "gt" / "masks" / kind / f"{t:05d}.png") > 0
                     for t in range(T)])


def evaluate_scene(scene_dir: Path, config=None, body=None) -> dict:
    """Run observations + part masks on one generated scene and measure them against gt/."""
    import torch

    from arthoi.bench.body_fit import gt_landmarks
    from arthoi.bench.perception_gt import evaluate_tracks
    from arthoi.body import BodyParams
    from arthoi.config import Config
    from arthoi.perception.body_fit import _BODY, fit_rig, project_landmarks
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene
    from arthoi.stage1.segment import classify_tracks, part_masks

    cfg = config or Config()
    scene = load_scene(scene_dir)
    t0 = time.perf_counter()
    obs = observe(scene, cfg, use_cache=False, body=body)
    t_obs = time.perf_counter() - t0
    t1 = time.perf_counter()
    classes = classify_tracks(obs.tracks, obs.object_mask, obs.human_masks[0], cfg.stage1)
    pm = part_masks(obs.frames, obs.tracks, classes, obs.object_mask, obs.human_masks, cfg.masks)
    t_part = time.perf_counter() - t1
    T = len(obs.frames)

    tm = evaluate_tracks(scene_dir, obs.tracks)
    art = json.loads((scene_dir / "gt" / "articulation.json").read_text())
    states = np.asarray(art["states"], float)
    span = np.abs(states - states[0])
    moved = span > 0.1 * max(span.max(), 1e-9)
    gt_part = _gt_masks(scene_dir, "part", T)
    gt_human = _gt_masks(scene_dir, "human", T)
    part_iou = [_iou(pm[t], gt_part[t]) for t in np.nonzero(moved)[0]]
    human_iou = [_iou(obs.human_masks[t], gt_human[t]) for t in range(T)]
    row = {
        "scene": scene_dir.name, "frames": T,
        "tracks": tm.tracks, "moving_tracks": tm.moving_tracks,
        "epe_median_px": tm.epe_median_px, "moving_survival": tm.moving_survival,
        "visibility_accuracy": tm.visibility_accuracy,
        "dynamic_tracks": int(classes.dynamic.sum()), "static_tracks": int((~classes.dynamic).sum()),
        "part_iou": float(np.mean(part_iou)) if part_iou else float("nan"),
        "part_iou_frames": len(part_iou),
        "human_iou": float(np.mean(human_iou)),
        "seconds": t_obs + t_part, "observe_s": t_obs, "part_masks_s": t_part,
        "timings": obs.timings,
    }
    if obs.motion is not None:
        motion = obs.motion
        gt = np.load(scene_dir / "gt" / "human.npz")
        if body is None:
            from arthoi.body import load_body_model

            body = load_body_model(str(gt["model"]))
        limb = [body.joint_index(n) for n in fit_rig(body).limb_joints]
        err = np.linalg.norm(motion.joints[:, limb] - gt["joints"][:, limb], axis=-1)
        gt_params = BodyParams(*(torch.as_tensor(gt[k]) for k in
                                 ("global_orient", "transl", "body_pose", "shape")))
        uv_fit = project_landmarks(motion, body, scene.camera)
        uv_gt, _ = scene.camera.project(gt_landmarks(body, gt_params))
        kp = obs.keypoints
        det = kp.detected
        e_det = np.linalg.norm(uv_fit[det][:, _BODY] - kp.uv[det][:, _BODY], axis=-1)
        w = kp.confidence[det][:, _BODY] > 0.5
        row.update({
            "pose_detected": float(det.mean()),
            "mpjpe_cm": 100 * float(err.mean()), "mpjpe_joints": len(limb),
            "kp2d_px": float(e_det[w].mean()) if w.any() else float("nan"),
            "kp2d_vs_gt_px": float(np.linalg.norm(uv_fit[:, _BODY] - uv_gt[:, _BODY],
                                                  axis=-1).mean()),
        })
    return row


def run_perception_bench(suite: str = "smoke", json_path: str | None = None,
                         scenes_dir: str | None = None) -> int:
    from arthoi.bench.suites import ensure_scenes, get_suite
    from arthoi.body import load_body_model

    s = get_suite(suite)
    scenes = ensure_scenes(s, scenes_dir)
    body = load_body_model("anny")
    cols = [("scene", "{:18s}", 18), ("EPE px", "{:6.2f}", 6), ("surv %", "{:6.1f}", 6),
            ("part IoU", "{:8.3f}", 8), ("human IoU", "{:9.3f}", 9), ("MPJPE cm", "{:8.1f}", 8),
            ("2D px", "{:6.1f}", 6), ("2D gt px", "{:8.1f}", 8), ("time s", "{:6.1f}", 6),
            ("tracks s", "{:8.1f}", 8), ("masks s", "{:7.1f}", 7), ("body s", "{:6.1f}", 6),
            ("part s", "{:6.1f}", 6)]
    head = " ".join(f"{name:>{w}s}" if i else f"{name:{w}s}" for i, (name, _, w) in enumerate(cols))
    print(f"arthoi bench perception --suite {suite}: {len(scenes)} scenes, "
          f"{s.frames} frames, {s.size}x{s.size}, no cache")
    print(head)
    print("-" * len(head))
    rows = []
    for category, seed, path in scenes:
        r = evaluate_scene(path, body=body)
        tim = r["timings"]
        vals = [r["scene"], r["epe_median_px"], 100 * r["moving_survival"], r["part_iou"],
                r["human_iou"], r.get("mpjpe_cm", float("nan")), r.get("kp2d_px", float("nan")),
                r.get("kp2d_vs_gt_px", float("nan")), r["seconds"], tim.get("tracks", 0.0),
                tim.get("human_masks", 0.0),
                tim.get("keypoints", 0.0) + tim.get("initial_motion", 0.0), r["part_masks_s"]]
        print(" ".join(f.format(v) for (_, f, _), v in zip(cols, vals)), flush=True)
        rows.append({"category": category, "seed": seed, **r})

    def stat(key):
        v = np.array([r.get(key, np.nan) for r in rows], float)
        return np.nanmean(v), np.nanmin(v), np.nanmax(v)

    print("-" * len(head))
    for key, label, scale in (("epe_median_px", "EPE px", 1), ("moving_survival", "survival %", 100),
                              ("part_iou", "part IoU", 1), ("human_iou", "human IoU", 1),
                              ("mpjpe_cm", "MPJPE cm", 1), ("kp2d_px", "2D px", 1),
                              ("seconds", "time s", 1)):
        m, lo, hi = (scale * x for x in stat(key))
        print(f"{label:12s} mean {m:8.3f}  min {lo:8.3f}  max {hi:8.3f}")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=2, default=float))
    return 0
