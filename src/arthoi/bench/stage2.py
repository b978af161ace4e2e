"""``arthoi bench stage2 --suite NAME [--ablations]``: Stage II against ground truth.

For every scene of the suite: the observations, Stage I (full model), then Stage II, and the
human metrics of SPEC §4 (:mod:`arthoi.metrics.human`) for the refined motion and, in the
"initial" rows, for the initial motion it started from. The object geometry the metrics use
is the exact ground-truth solid (gt/object_primitives.json at the gt state of each frame).
With ``--ablations`` the same Stage-I result is refined without the contact loss, without the
collision loss and without the foot-sliding loss, and the single-stage joint optimisation
(Stage I's ``joint_optimisation``: object and a per-frame body offset solved together, no
Stage II) is measured too, with its Stage-I rotation error beside the decoupled one. A scene
where Stage I refuses has no Stage II row (its error is shown). The "initial" rows of the JSON
also hold each scene's full Stage-I metrics (``stage1``).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np

VARIANTS = {
    "full": {},
    "no_contact": {"use_contact": False},
    "no_collision": {"use_collision": False},
    "no_foot_sliding": {"use_foot_sliding": False},
}

_COLS = [("contact_pct", "contact%", "{:.1f}"), ("contact5_pct", "CHOIS5%", "{:.1f}"),
         ("penetration_pct", "pen %v", "{:.2f}"), ("penetration_frames_pct", "pen %f", "{:.1f}"),
         ("foot_sliding_cm", "slide cm", "{:.3f}"), ("jerk_ratio", "jerk/gt", "{:.2f}"),
         ("mpjpe_cm", "MPJPE", "{:.1f}"), ("initial_mpjpe_cm", "init MPJPE", "{:.1f}"),
         ("rotation_error_deg", "s1 rot", "{:.2f}"), ("time_s", "time s", "{:.1f}"),
         ("peak_mb", "peak MB", "{:.0f}")]


class GroundTruth:
    """A generated scene's exact solid, part motion, contacts and body (read from gt/)."""

    def __init__(self, scene_dir: Path):
        from arthoi.priors.procedural.primitives import sdf_numpy
        from arthoi.validate import _primitives

        gt = Path(scene_dir) / "gt"
        self._sdf = sdf_numpy
        self.prims = _primitives(Path(scene_dir))
        self.part = [p for p in self.prims if p.moving]
        self.poses = np.load(gt / "part_poses.npy", allow_pickle=False)
        self.contacts = np.load(gt / "contacts.npy", allow_pickle=False)
        with np.load(gt / "human.npz", allow_pickle=False) as h:
            self.joints = h["joints"].astype(np.float64)
            self.joint_names = [str(n) for n in h["joint_names"]]

    def object_sdf(self, t: int, X: np.ndarray) -> np.ndarray:
        return self._sdf(self.prims, np.asarray(X, np.float64), self.poses[t])

    def part_sdf(self, t: int, X: np.ndarray) -> np.ndarray:
        return self._sdf(self.part, np.asarray(X, np.float64), self.poses[t])


def human_metrics(gt: GroundTruth, body, vertices: np.ndarray, joints: np.ndarray,
                  fps: float, floor=((0.0, 0.0, 1.0), 0.0)) -> dict:
    """SPEC §4 human metrics of a motion (vertices [T, V, 3], joints [T, J, 3], world)."""
    from arthoi.metrics import human as hm
    from arthoi.perception.body_fit import fit_rig

    idx = {n: i for i, n in enumerate(body.joint_names)}
    hands = np.concatenate([body.hand_vertex_ids(s) for s in ("left", "right")])
    hand_joints = [idx[n] for s in ("left", "right") for n in body.hand_joint_names(s)]
    feet = [idx[n] for s in ("left", "right") for n in body.foot_joint_names(s)]
    frames = gt.contacts.any(1)
    pen_v, pen_f = hm.penetration(vertices, gt.object_sdf)
    limbs = [idx[n] for n in fit_rig(body).limb_joints]
    gt_idx = [gt.joint_names.index(body.joint_names[i]) for i in limbs]
    j_pred, j_gt = hm.jerk(joints[:, limbs], fps), hm.jerk(gt.joints[:, gt_idx], fps)
    return {
        "contact_pct": hm.contact_percent(vertices[:, hands], gt.part_sdf, frames, 0.02),
        "contact5_pct": hm.contact_percent(joints[:, hand_joints], gt.object_sdf, frames, 0.05),
        "penetration_pct": pen_v, "penetration_frames_pct": pen_f,
        "foot_sliding_cm": hm.foot_sliding_cm(joints[:, feet], np.array([0.08, 0.04] * 2),
                                              *floor),
        "jerk": j_pred, "jerk_ratio": j_pred / j_gt if j_gt > 0 else float("nan"),
        "mpjpe_cm": hm.mpjpe_cm(joints[:, limbs], gt.joints[:, gt_idx]),
    }


class Reference:
    """What a scene's Stage II rows are measured against, computed once per scene: the
    ground truth, and the initial motion's vertices, joints and metrics."""

    def __init__(self, scene_dir: Path, scene, obs, body):
        import torch

        self.gt = GroundTruth(scene_dir)
        self.floor = (scene.floor_normal, scene.floor_offset)
        self.fps = scene.fps
        with torch.no_grad():
            out = body.forward(obs.motion.params)
        self.vertices, self.joints = out.vertices.numpy(), out.joints.numpy()
        self.initial = self.metrics(body, self.vertices, self.joints)

    def metrics(self, body, vertices: np.ndarray, joints: np.ndarray) -> dict:
        return human_metrics(self.gt, body, vertices, joints, self.fps, self.floor)


def evaluate(ref: Reference, scene, obs, stage1, config, body, inputs=None) -> dict:
    """Stage II on one scene; the refined and the initial motions' metrics, time, memory.
    ``inputs`` (``prepare_human``'s, shared by the ablations) are timed into the first use."""
    from arthoi.bench.memory import peak_memory
    from arthoi.stage2.pipeline import reconstruct_human

    with peak_memory() as mem:
        r = reconstruct_human(scene, obs, stage1, config, body=body, inputs=inputs)
    m = ref.metrics(body, r.motion.vertices, r.motion.joints)
    m.update({f"initial_{k}": v for k, v in ref.initial.items()})
    m.update(time_s=r.timings["total"], peak_mb=mem["peak_mb"], timings=r.timings,
             losses=r.motion.losses, contact_frames=int(r.contacts.active.any(1).sum()),
             gt_contact_frames=int(ref.gt.contacts.any(1).sum()))
    return m


def mpjpe_better(rows: list[tuple[str, dict]]) -> dict:
    """Whether the refinement improved on its start, scene by scene, over a variant's rows
    (name, metrics): the scenes whose MPJPE is below the initial motion's (``better``) and
    those that are not (``worse``, a tie included); rows without both figures (Stage I
    refused) count in neither."""
    both = [(n, m) for n, m in rows
            if m.get("mpjpe_cm") is not None and m.get("initial_mpjpe_cm") is not None]
    worse = [n for n, m in both if not m["mpjpe_cm"] < m["initial_mpjpe_cm"]]
    return {"better": len(both) - len(worse), "scenes": len(both), "worse": worse}


def joint_optimisation_result(scene_dir: Path, scene, obs, config) -> dict:
    """The single-stage baseline: Stage I with the human coupled in. Returns the per-frame
    offsets [T, 3] (world) it moved the initial motion by (None: none), its Stage I rotation
    error and time, or its refusal (``error``)."""
    from arthoi.bench.stage1 import result_metrics
    from arthoi.stage1.pipeline import ArticulationError, reconstruct_object

    cfg = copy.deepcopy(config)
    cfg.stage1.joint_optimisation = True
    t0 = time.perf_counter()
    try:
        r = reconstruct_object(scene, obs, cfg)
    except ArticulationError as exc:
        return {"error": str(exc), "time_s": time.perf_counter() - t0}
    dt = time.perf_counter() - t0
    return {"offsets": None if r.human_offsets is None else np.asarray(r.human_offsets),
            "rotation_error_deg": result_metrics(r, scene_dir)["rotation_error_deg"],
            "time_s": dt}


def joint_optimisation_metrics(ref: Reference, body, result: dict) -> dict:
    """The baseline's human metrics: the initial motion moved by its offsets."""
    if "error" in result:
        return dict(result)
    off = (np.zeros((len(ref.joints), 3)) if result["offsets"] is None
           else np.asarray(result["offsets"], np.float64))
    m = ref.metrics(body, ref.vertices + off[:, None], ref.joints + off[:, None])
    m.update(rotation_error_deg=result["rotation_error_deg"], time_s=result["time_s"])
    return m


def gt_object(scene_dir: Path):
    """The ground-truth articulation in the shape of a Stage-I result (labels, joint type and
    motion): Stage II measured on the true object, apart from Stage I's errors."""
    from types import SimpleNamespace

    from arthoi.bench.stage1 import gt_articulation

    gt, labels = gt_articulation(scene_dir)
    joint = SimpleNamespace(type=gt["type"], poses=np.asarray(gt["part_poses"], np.float64))
    return SimpleNamespace(labels=np.asarray(labels, bool), joint=joint)


def run_stage2_bench(suite_name: str, ablations: bool = False, json_path: str | None = None,
                     scenes_dir: str | None = None, categories: list[str] | None = None,
                     object_source: str = "stage1", config=None, log=print,
                     cache_dir: str | None = None) -> int:
    """``object_source`` "stage1": Stage II on Stage I's reconstruction (the pipeline);
    "gt": on the ground-truth articulation (a diagnostic of Stage II alone; no single-stage
    baseline, which needs Stage I). ``cache_dir``: keep Stage I's and the joint
    optimisation's results there and reuse those whose inputs, settings and code are
    unchanged (``bench.stage1_cache``)."""
    from arthoi.bench.stage1_cache import Stage1Cache
    from arthoi.bench.memory import peak_memory
    from arthoi.bench.stage1 import _table, result_metrics, summarise
    from arthoi.bench.suites import ensure_scenes, get_suite, scene_name
    from arthoi.body import load_body_model
    from arthoi.config import Config
    from arthoi.perception.observe import observe
    from arthoi.scene.format import load_scene
    from arthoi.stage1.pipeline import ArticulationError, reconstruct_object
    from arthoi.stage2.pipeline import prepare_human

    suite = get_suite(suite_name)
    scenes = ensure_scenes(suite, scenes_dir, log=log)
    variants = list(VARIANTS) if ablations else ["full"]
    with_jo = ablations and object_source != "gt"
    names = ["initial"] + variants + (["joint_optimisation"] if with_jo else [])
    results: dict[str, list] = {v: [] for v in names}
    better: dict[str, dict] = {}

    def save(complete: bool) -> None:
        """The JSON so far (after each scene: a run cut short keeps its finished scenes)."""
        if not json_path:
            return
        from arthoi.io import write_json

        write_json(json_path, {"suite": suite_name, "object": object_source,
                               "complete": complete,
                               "config": (config or Config()).to_dict(), "variants": {
            v: {"scenes": {n: m for n, m in rows}, "summary": summarise(rows, _COLS)
                | ({"mpjpe_better": better[v]} if v in better else {})}
            for v, rows in results.items()}})

    body = None
    cache = Stage1Cache(cache_dir)
    for category, seed, path in scenes:
        if categories and category not in categories:
            continue
        name = scene_name(category, seed)
        scene = load_scene(path)
        base = copy.deepcopy(config) if config is not None else Config()
        obs = observe(scene, base)
        if obs.motion is None:
            log(f"{name:18s} no person: skipped")
            continue
        body = body or load_body_model(obs.motion.model)
        if object_source == "gt":
            s1, s1_metrics, rot = gt_object(path), {}, None
        else:
            kept = cache.load_stage1(path, base)
            refusal = None if kept is None or kept[0] is not None else kept[1]
            if kept is not None and refusal is None:
                s1, s1_metrics = kept
                log(f"{name:18s} stage I: the kept result ({cache.folder})")
            elif refusal is None:
                try:
                    s1 = reconstruct_object(scene, obs, base)
                except ArticulationError as exc:
                    refusal = str(exc)
                    cache.save_stage1(path, base, error=refusal)
                else:
                    s1_metrics = result_metrics(s1, path)
                    cache.save_stage1(path, base, s1, s1_metrics)
            if refusal is not None:
                for v in names:
                    results[v].append((name, {"error": f"stage I: {refusal}"}))
                log(f"{name:18s} stage I refused: {refusal[:80]}")
                continue
            rot = s1_metrics["rotation_error_deg"]
        ref = Reference(path, scene, obs, body)
        with peak_memory() as mem:
            inputs = prepare_human(scene, obs, s1, base, body)
        for v in variants:
            cfg = copy.deepcopy(base)
            for k, val in VARIANTS[v].items():
                setattr(cfg.stage2, k, val)
            m = evaluate(ref, scene, obs, s1, cfg, body, inputs)
            m["peak_mb"] = max(m["peak_mb"], mem["peak_mb"])
            m["rotation_error_deg"] = rot
            results[v].append((name, m))
            if v == "full":
                results["initial"].append((name, {
                    k[len("initial_"):]: val for k, val in m.items()
                    if k.startswith("initial_")} | {"rotation_error_deg": rot,
                                                    "stage1": s1_metrics}))
            log(f"{name:18s} {v:16s} contact {m['contact_pct']:.1f}% pen "
                f"{m['penetration_pct']:.2f}% slide {m['foot_sliding_cm']:.3f} cm MPJPE "
                f"{m['mpjpe_cm']:.1f} (init {m['initial_mpjpe_cm']:.1f}) {m['time_s']:.1f} s")
        if with_jo:
            jo = cache.load_joint_optimisation(path, base)
            if jo is None:
                jo = joint_optimisation_result(path, scene, obs, base)
                cache.save_joint_optimisation(path, base, jo)
            m = joint_optimisation_metrics(ref, body, jo)
            results["joint_optimisation"].append((name, m))
            rot_jo = m.get("rotation_error_deg")  # 0.0 for a prismatic joint: not "missing"
            log(f"{name:18s} joint_optimisation contact {m.get('contact_pct', float('nan')):.1f}%"
                f" s1 rot {float('nan') if rot_jo is None else rot_jo:.2f}")
        save(complete=False)
    better.update({v: mpjpe_better(results[v]) for v in variants})
    lines = []
    for v in names:
        lines += _table(v, results[v], _COLS)
        if v in better:
            b = better[v]
            lines.append(f"MPJPE below the initial motion's in {b['better']} of {b['scenes']}"
                         + (f" (not: {', '.join(b['worse'])})" if b["worse"] else ""))
        lines.append("")
    log("\n".join(lines))
    save(complete=True)
    return 0
