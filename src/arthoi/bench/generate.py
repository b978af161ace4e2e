"""``arthoi bench generate``: time the procedural generator and check its output per category.

Prints, per scene: generation time (after the body model's one-time cache build), the
MediaPipe Pose detection rate on the rendered video, and the ground-truth quality figures.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from arthoi.bench.suites import PROMPTS
from arthoi.config import GenerateConfig
from arthoi.priors.procedural.prompt import CATEGORIES


def run_generate_bench(frames: int = 48, size: int = 256, seeds=(0,), json_path=None,
                       categories=None, sheets_dir=None) -> int:
    from arthoi.perception.pose import pose_detection_rate
    from arthoi.priors.procedural.generator import _body_model, generate_scene
    from arthoi.scene.video import read_video
    from arthoi.validate import check_ground_truth

    t0 = time.perf_counter()
    _body_model("anny")  # one-time cache build, excluded from the per-scene timings
    print(f"body model ready in {time.perf_counter() - t0:.1f} s (one-time cache build)")
    rows = []
    cfg = GenerateConfig(frames=frames, size=size)
    header = (f"{'category':16s} {'seed':>4s} {'time s':>7s} {'pose det %':>10s} "
              f"{'part-mask %':>11s} {'hand-handle cm':>14s} {'undriven':>8s} {'penetr. cm':>10s} "
              f"{'achieved %':>10s} {'body m/s':>8s} {'hand m/s':>8s} {'ok':>3s}")
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        for cat in categories or CATEGORIES:
            for seed in seeds:
                out = Path(tmp) / f"{cat}_{seed}"
                t = time.perf_counter()
                res = generate_scene(PROMPTS[cat], out, seed=seed, config=cfg)
                dt = time.perf_counter() - t
                rate, _ = pose_detection_rate(read_video(out / "video.mp4"))
                gt = check_ground_truth(out)
                row = {"category": cat, "seed": seed, "seconds": dt, "pose_detection": rate,
                       **gt, "achieved_motion_fraction": res.quality["achieved_motion_fraction"],
                       "timings": res.timings}
                rows.append(row)
                if sheets_dir:
                    import shutil

                    Path(sheets_dir).mkdir(parents=True, exist_ok=True)
                    shutil.copy(out / "contact_sheet.png", Path(sheets_dir) / f"{cat}_{seed}.png")
                print(f"{cat:16s} {seed:4d} {dt:7.1f} {100 * rate:10.1f} "
                      f"{100 * gt['part_mask_inside']:11.1f} "
                      f"{100 * gt['max_hand_handle_distance_m']:14.2f} {gt['undriven_frames']:8d} "
                      f"{100 * gt['max_penetration_m']:10.2f} "
                      f"{100 * row['achieved_motion_fraction']:10.1f} "
                      f"{gt['max_body_speed_m_s']:8.2f} {gt['max_hand_speed_m_s']:8.2f} "
                      f"{'yes' if gt['ok'] else 'no':>3s}",
                      flush=True)
    secs = np.array([r["seconds"] for r in rows])
    det = np.array([r["pose_detection"] for r in rows])
    print(f"summary: {len(rows)} scenes, time median {np.median(secs):.1f} s max {secs.max():.1f} s;"
          f" pose detection min {100 * det.min():.1f} %")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=2, default=float))
    return 0
