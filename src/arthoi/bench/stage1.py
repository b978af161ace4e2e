"""``arthoi bench stage1 --suite NAME [--ablations]``: Stage I against ground truth.

For every scene of the suite (generated once, see :mod:`arthoi.bench.suites`): the
observations (cached in the scene's priors/), then Stage I, and the metrics of SPEC §4
(:mod:`arthoi.metrics.articulation`); with ``--ablations`` the same scenes also run without
the binding loss, without the tracking loss, without the rendering loss, and as the
single-stage joint optimisation of object and human (scenes without a person skip it), in the
same run.
A scene where Stage I refuses (no motion, not one joint) counts as a wrong joint type. The
first column, how far the part travels in the image under the gt motion (median over its
pixels), says how much the video shows.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from arthoi.errors import ArthoiError

VARIANTS = {
    "full": {},
    "no_binding": {"use_binding": False},
    "no_tracking": {"use_tracking": False},
    "no_rendering": {"use_rendering": False},
    "joint_optimisation": {"joint_optimisation": True},
}

_COLS = [("gt_motion_px", "gt mot px", "{:.1f}"), ("type_correct", "type ok", "{}"), ("rotation_error_deg", "rot deg", "{:.2f}"),
         ("rotation_error_max_deg", "rot max", "{:.2f}"),
         ("axis_direction_error_deg", "axis deg", "{:.2f}"),
         ("axis_position_error_cm", "pivot cm", "{:.2f}"), ("state_error_deg", "state deg", "{:.2f}"),
         ("state_error_cm", "state cm", "{:.2f}"), ("part_iou", "part IoU", "{:.3f}"),
         ("time_s", "time s", "{:.1f}"), ("peak_mb", "peak MB", "{:.0f}")]


def gt_articulation(scene_dir: Path) -> tuple[dict, np.ndarray]:
    gt = json.loads((scene_dir / "gt" / "articulation.json").read_text())
    gt["part_poses"] = np.load(scene_dir / "gt" / "part_poses.npy", allow_pickle=False)
    return gt, np.load(scene_dir / "gt" / "part_labels.npy", allow_pickle=False)


def gt_image_motion_px(scene_dir: Path, scene) -> float:
    """How far the moving part travels in the image: the median over the part's frame-0 pixels
    (gt mask and depth) of their largest displacement over the clip under the gt motion."""
    from arthoi.scene.video import read_depth_png, read_mask_png

    gt = scene_dir / "gt"
    poses = np.load(gt / "part_poses.npy", allow_pickle=False)
    mask = read_mask_png(gt / "masks" / "part" / "00000.png") > 0
    depth = read_depth_png(gt / "depth" / "00000.png")
    ys, xs = np.nonzero(mask & (depth > 0))
    if len(xs) == 0:
        return float("nan")
    step = max(len(xs) // 2000, 1)
    px = np.stack([xs[::step], ys[::step]], 1).astype(np.float64)
    cam = scene.camera
    ray = np.linalg.solve(cam.K, np.concatenate([px, np.ones((len(px), 1))], 1).T).T
    X = (ray * depth[ys[::step], xs[::step], None]) @ cam.T_wc[:3, :3].T + cam.T_wc[:3, 3]
    uv = np.stack([cam.project(X @ P[:3, :3].T + P[:3, 3])[0] for P in poses])
    return float(np.median(np.linalg.norm(uv - px[None], axis=-1).max(0)))


def evaluate(scene_dir: Path, obs, config, scene=None) -> dict:
    """Stage I on one scene with ``config``; its metrics, time and peak memory."""
    from arthoi.bench.memory import peak_memory
    from arthoi.scene.format import load_scene
    from arthoi.stage1.pipeline import ArticulationError, reconstruct_object

    scene = scene or load_scene(scene_dir)
    gt, _ = gt_articulation(scene_dir)
    motion_px = gt_image_motion_px(scene_dir, scene)
    t0 = time.perf_counter()
    with peak_memory() as mem:
        try:
            r = reconstruct_object(scene, obs, config)
        except ArticulationError as exc:
            return {"type": None, "gt_type": gt["type"], "type_correct": False,
                    "error": str(exc), "time_s": time.perf_counter() - t0,
                    "gt_motion_px": motion_px}
    dt = time.perf_counter() - t0
    m = result_metrics(r, scene_dir)
    m.update(time_s=dt, peak_mb=mem["peak_mb"], evidence=r.evidence, stats=r.stats,
             timings=r.timings, gt_motion_px=motion_px)
    return m


def result_metrics(r, scene_dir: Path) -> dict:
    """SPEC §4 object metrics of a Stage-I result against the scene's gt (also those of the
    per-frame motion before the joint fit, of the joint before its state search and of the
    first, label-free motion)."""
    from arthoi.metrics.articulation import articulation_metrics

    gt, gt_labels = gt_articulation(scene_dir)
    pred = {"type": r.joint.type, "axis": r.joint.axis, "pivot": r.joint.pivot,
            "states": r.joint.states, "part_poses": r.joint.poses}
    m = articulation_metrics(pred, gt, r.labels, gt_labels)
    per_frame = articulation_metrics({**pred, "part_poses": r.frame_motion.poses}, gt)
    m["per_frame_rotation_error_deg"] = per_frame["rotation_error_deg"]
    searched = r.joint.extra.get("state_search")
    if searched:
        from arthoi.stage1.joint import with_states

        before = with_states(r.joint, np.asarray(searched["before"]))
        m["unsearched_rotation_error_deg"] = articulation_metrics(
            {**pred, "states": before.states, "part_poses": before.poses},
            gt)["rotation_error_deg"]
    if r.first_poses is not None:
        m["first_rotation_error_deg"] = articulation_metrics(
            {**pred, "part_poses": r.first_poses}, gt)["rotation_error_deg"]
    return m


def _table(name: str, rows: list[tuple[str, dict]], cols=None) -> list[str]:
    """Per-scene rows of ``cols`` (key, label, format), then mean / min / max of each."""
    cols = cols or _COLS
    head = f"{'scene':18s}" + "".join(f"{c[1]:>11s}" for c in cols)
    lines = [f"== {name}", head, "-" * len(head)]
    for scene, m in rows:
        cells = []
        for key, _, fmt in cols:
            v = m.get(key)
            cells.append(f"{'-' if v is None else fmt.format(v):>11s}")
        lines.append(f"{scene:18s}" + "".join(cells) + (f"  ({m['error'][:60]})"
                                                        if m.get("error") else ""))
    lines.append("-" * len(head))
    for key, label, fmt in cols:
        vals = [m[key] for _, m in rows if m.get(key) is not None]
        if not vals:
            continue
        if key == "type_correct":
            lines.append(f"{label:12s} {sum(bool(v) for v in vals)} of {len(rows)}")
            continue
        lines.append(f"{label:12s} mean {fmt.format(np.mean(vals)):>9s}  min "
                     f"{fmt.format(np.min(vals)):>9s}  max {fmt.format(np.max(vals)):>9s}")
    return lines


def summarise(rows: list[tuple[str, dict]], cols=None) -> dict:
    out = {"type_correct": int(sum(bool(m.get("type_correct")) for _, m in rows)),
           "scenes": len(rows)}
    for key, _, _ in cols or _COLS:
        if key == "type_correct":
            continue
        vals = [m[key] for _, m in rows if m.get(key) is not None]
        if vals:
            out[key] = {"mean": float(np.mean(vals)), "min": float(np.min(vals)),
                        "max": float(np.max(vals))}
    return out


def run_stage1_bench(suite_name: str, ablations: bool = False, json_path: str | None = None,
                     scenes_dir: str | None = None, categories: list[str] | None = None,
                     config=None, log=print, variants: list[str] | None = None) -> int:
    from arthoi.bench.suites import ensure_scenes, get_suite, scene_name
    from arthoi.config import Config
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene

    suite = get_suite(suite_name)
    scenes = ensure_scenes(suite, scenes_dir, log=log)
    if variants and not ablations:
        raise ArthoiError("bench stage1: --variants needs --ablations")
    unknown = sorted(set(variants or []) - set(VARIANTS))
    if unknown:
        raise ArthoiError(f"bench stage1: unknown variants {unknown}; choose from "
                          f"{list(VARIANTS)}")
    variants = ({v: VARIANTS[v] for v in VARIANTS if v in variants} if variants
                else VARIANTS) if ablations else {"full": {}}
    results: dict[str, list] = {v: [] for v in variants}
    for category, seed, path in scenes:
        if categories and category not in categories:
            continue
        name = scene_name(category, seed)
        scene = load_scene(path)
        base = copy.deepcopy(config) if config is not None else Config()
        obs = observe(scene, base)
        for v, changes in variants.items():
            if changes.get("joint_optimisation") and obs.motion is None:
                continue
            cfg = copy.deepcopy(base)
            for k, val in changes.items():
                setattr(cfg.stage1, k, val)
            m = evaluate(path, obs, cfg, scene)
            results[v].append((name, m))
            log(f"{name:18s} {v:13s} type {m.get('type')} rot {m.get('rotation_error_deg', float('nan')):.2f} deg "
                f"IoU {m.get('part_iou', float('nan')):.3f} {m['time_s']:.1f} s")
    lines = []
    for v in variants:
        lines += _table(v, results[v]) + [""]
    log("\n".join(lines))
    if json_path:
        from arthoi.io import write_json

        write_json(json_path, {"suite": suite_name,
                               "config": (config or Config()).to_dict(), "variants": {
            v: {"scenes": {n: m for n, m in rows}, "summary": summarise(rows)}
            for v, rows in results.items()}})
    return 0
