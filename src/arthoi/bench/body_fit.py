"""The initial human motion against ground truth, and the landmark calibration.

``python -m arthoi.bench.body_fit evaluate SCENE...``: per scene, MediaPipe detection and the
body fit timings, MPJPE of the 12 limb joints (and 15 with head, neck, pelvis) in the world frame
with no alignment, and the 2D keypoint error of the fitted model (vs the detections it was fitted
to, and vs the ground-truth body's projected landmarks).

``python -m arthoi.bench.body_fit calibrate SCENE...``: per landmark, the mean 2D offset between
MediaPipe's detections and the ground-truth body's projected landmarks, and the 3D offset (in the
carrier joint's frame, printed in rest-pose body axes) that best explains them; these are the
numbers behind ``keypoints._ANNY_OFFSETS``. Calibrate on scenes other than those you evaluate on.

Reads each scene's gt/ (benchmarks may; the reconstruction never does).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from arthoi.body.base import BodyModel, BodyParams
from arthoi.config import BodyFitConfig
from arthoi.perception.keypoints import LANDMARK_NAMES, Keypoints, detect_keypoints, landmark_map
from arthoi.scene.format import load_scene

EXTRA_JOINTS = ("head", "neck01", "root")


def _gt(scene_dir: Path) -> tuple[dict, BodyParams]:
    with np.load(scene_dir / "gt" / "human.npz", allow_pickle=False) as z:
        gt = {k: z[k] for k in z.files}
    params = BodyParams(*(torch.tensor(gt[k]).float() for k in
                          ("global_orient", "transl", "body_pose", "shape")))
    return gt, params


def _keypoints(scene_dir: Path, cache: Path | None, cfg: BodyFitConfig) -> tuple[Keypoints, float]:
    """Detections (from a cache file when given and present) and the detection time."""
    if cache is not None and cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            return Keypoints(z["uv"], z["confidence"], z["world"], z["detected"],
                             tuple(int(v) for v in z["size"])), float(z["seconds"])
    from arthoi.scene.video import read_video

    scene = load_scene(scene_dir)
    frames = read_video(scene.video)
    t0 = time.perf_counter()
    kp = detect_keypoints(frames, cfg.min_detection_confidence)
    dt = time.perf_counter() - t0
    if cache is not None:
        np.savez(cache, uv=kp.uv, confidence=kp.confidence, world=kp.world, detected=kp.detected,
                 size=np.array(kp.image_size), seconds=dt)
    return kp, dt


def _cache_file(cache_dir: Path | None, scene_dir: Path) -> Path | None:
    if cache_dir is None:
        return None
    d = Path(scene_dir).resolve()
    return cache_dir / f"{d.parent.name}_{d.name}_keypoints.npz"


def gt_landmarks(body: BodyModel, params: BodyParams) -> np.ndarray:
    """[T, 33, 3] the ground-truth body's landmarks (world)."""
    lm = landmark_map(body)
    with torch.no_grad():
        out = body.forward(params, vertex_ids=lm.vertex_ids)
    return lm.from_output(out).double().numpy()


def evaluate_scene(scene_dir: str | Path, body: BodyModel, cfg: BodyFitConfig | None = None,
                   cache_dir: Path | None = None) -> dict:
    from arthoi.perception.body_fit import _BODY, fit_initial_motion, fit_rig, project_landmarks

    cfg = cfg or BodyFitConfig()
    scene_dir = Path(scene_dir)
    scene = load_scene(scene_dir)
    kp, t_detect = _keypoints(scene_dir, _cache_file(cache_dir, scene_dir), cfg)
    gt, gt_params = _gt(scene_dir)
    t0 = time.perf_counter()
    motion = fit_initial_motion(kp, scene.camera, body, (scene.floor_normal, scene.floor_offset),
                                cfg)
    t_fit = time.perf_counter() - t0
    limb = [body.joint_index(n) for n in fit_rig(body).limb_joints]
    more = limb + [body.joint_index(n) for n in EXTRA_JOINTS if n in body.joint_names]
    err = np.linalg.norm(motion.joints - gt["joints"], axis=-1)  # [T, J]
    uv_fit = project_landmarks(motion, body, scene.camera)
    uv_gt, _ = scene.camera.project(gt_landmarks(body, gt_params))
    e_gt = np.linalg.norm(uv_fit[:, _BODY] - uv_gt[:, _BODY], axis=-1)
    R_cw = scene.camera.T_cw[:3, :3]
    d_cam = (motion.joints[:, limb] - gt["joints"][:, limb]) @ R_cw.T
    return {
        "scene": scene_dir.name, "frames": motion.num_frames,
        "detected": float(kp.detected.mean()),
        "detect_s": t_detect, "fit_s": t_fit,
        "mpjpe12_cm": 100 * float(err[:, limb].mean()),
        "mpjpe15_cm": 100 * float(err[:, more].mean()),
        "per_joint_cm": {body.joint_names[j]: 100 * float(err[:, j].mean()) for j in limb},
        "depth_err_cm": 100 * float(np.abs(d_cam[..., 2]).mean()),
        "lateral_err_cm": 100 * float(np.linalg.norm(d_cam[..., :2], axis=-1).mean()),
        "kp2d_vs_detected_px": float(np.nanmean(motion.keypoints2d_error_px)),
        "kp2d_vs_gt_px": float(e_gt.mean()),
        "shape": motion.params.shape.tolist(), "gt_shape": gt["shape"].tolist(),
        "timings": motion.timings,
    }


def calibrate(scene_dirs: list[Path], body: BodyModel, cache_dir: Path | None = None,
              min_confidence: float = 0.8, noise_px: float = 3.0, prior_m: float = 0.03
              ) -> dict[str, dict]:
    """Per-landmark 2D offsets and the 3D offsets (carrier frame) that explain them.

    For each landmark, robust Gauss-Newton (Cauchy weights at ``noise_px``) on
    sum_t ||pi(B_t + R_t d) - uv_t||^2 + (noise_px / prior_m)^2 ||d||^2 over the confident
    detections of all scenes, with B_t the landmark of the map without its offset and R_t its
    carrier joint's rotation: the prior keeps d small along directions the views do not see.
    Returns {name: {"n", "dx", "dy", "err_before", "err_after", "carrier", "offset_body"}}.
    """
    lm = landmark_map(body)
    with torch.no_grad():
        rest_R = body.forward(body.zero_params(1)).joint_frames[0, :, :3, :3].double().numpy()
    rows = {n: {"B": [], "R": [], "uv": [], "K": [], "T": []} for n in LANDMARK_NAMES}
    # (printed per landmark; a left/right pair shares its pooled figures)
    for d in scene_dirs:
        scene = load_scene(d)
        kp, _ = _keypoints(Path(d), _cache_file(cache_dir, Path(d)), BodyFitConfig())
        gt, params = _gt(Path(d))
        with torch.no_grad():
            out = body.forward(params, vertex_ids=lm.vertex_ids)
            base = dataclasses.replace(lm, offsets=torch.zeros_like(lm.offsets)).apply(
                out.joints, out.vertices).double().numpy()  # the map without its offsets
            frames = out.joint_frames.double().numpy()
        for li, name in enumerate(LANDMARK_NAMES):
            ok = kp.detected & (kp.confidence[:, li] >= min_confidence)
            r = rows[name]
            r["B"].append(base[ok, li])
            r["R"].append(frames[ok][:, int(lm.carrier[li]), :3, :3])
            r["uv"].append(kp.uv[ok, li])
            r["K"] += [scene.camera.K] * int(ok.sum())
            r["T"] += [scene.camera.T_cw] * int(ok.sum())
    lam = (noise_px / prior_m) ** 2

    def project(X, K, Tcw):
        Y = np.einsum("nij,nj->ni", Tcw[:, :3, :3], X) + Tcw[:, :3, 3]
        p = np.einsum("nij,nj->ni", K, Y)
        return p[:, :2] / p[:, 2:], Y

    def mirror_name(name: str) -> str:
        for a, b in (("left", "right"), ("right", "left")):
            if a in name:
                return name.replace(a, b)
        return name

    M = np.diag([-1.0, 1.0, 1.0])  # mirror across the body's mid-plane (x = the left)
    result = {}
    done = set()
    for name in LANDMARK_NAMES:
        if name in done:
            continue
        # A left/right pair shares one offset, mirrored: it pools both sides' views.
        group = [name] if mirror_name(name) == name else [name, mirror_name(name)]
        done |= set(group)
        parts = []
        for g in group:
            r = rows[g]
            if not r["B"] or sum(len(b) for b in r["B"]) == 0:
                continue
            li = LANDMARK_NAMES.index(g)
            c = int(lm.carrier[li])
            mir = M if g.startswith("right") or g.endswith("right") else np.eye(3)
            B, R, uv = (np.concatenate(r[k]) for k in ("B", "R", "uv"))
            # World offset R_t R_rest^T (mir d): d is in rest-pose body axes.
            A = np.einsum("nij,jk,kl->nil", R, rest_R[c].T, mir)
            parts.append((B, A, uv, np.stack(r["K"]), np.stack(r["T"])))
        if not parts or sum(len(p[0]) for p in parts) < 10:
            continue
        B, A, uv, K, Tcw = (np.concatenate([p[i] for p in parts]) for i in range(5))
        delta = np.zeros(3)
        for _ in range(8):
            proj, Y = project(B + np.einsum("nij,j->ni", A, delta), K, Tcw)
            res = proj - uv  # [N, 2]
            w = 1.0 / (1.0 + (np.linalg.norm(res, axis=-1) / noise_px) ** 2)
            fx, fy, z = K[:, 0, 0], K[:, 1, 1], Y[:, 2]
            dP = np.zeros((len(B), 2, 3))
            dP[:, 0, 0], dP[:, 0, 2] = fx / z, -fx * Y[:, 0] / z ** 2
            dP[:, 1, 1], dP[:, 1, 2] = fy / z, -fy * Y[:, 1] / z ** 2
            Jac = np.einsum("nab,nbc,ncd->nad", dP, Tcw[:, :3, :3], A)  # [N, 2, 3]
            H = np.einsum("n,nai,naj->ij", w, Jac, Jac) + lam * np.eye(3)
            g = np.einsum("n,nai,na->i", w, Jac, res) + lam * delta
            delta = delta - np.linalg.solve(H, g)
        proj0, _ = project(B, K, Tcw)
        d2 = uv - proj0
        proj, _ = project(B + np.einsum("nij,j->ni", A, delta), K, Tcw)
        for g in group:
            mir = M if g.startswith("right") or g.endswith("right") else np.eye(3)
            result[g] = {"n": len(B), "dx": float(np.median(d2[:, 0])),
                         "dy": float(np.median(d2[:, 1])),
                         "err_before": float(np.median(np.linalg.norm(d2, axis=-1))),
                         "err_after": float(np.median(np.linalg.norm(proj - uv, axis=-1))),
                         "carrier": body.joint_names[int(lm.carrier[LANDMARK_NAMES.index(g)])],
                         "offset_body": (mir @ delta).tolist()}
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m arthoi.bench.body_fit", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("evaluate", "calibrate"))
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--cache", type=Path, help="folder for cached MediaPipe detections")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override BodyFitConfig fields (JSON values)")
    args = ap.parse_args(argv)
    from arthoi.body import load_body_model

    body = load_body_model("anny")
    if args.cache:
        args.cache.mkdir(parents=True, exist_ok=True)
    if args.what == "calibrate":
        res = calibrate(args.scenes, body, args.cache)
        print(f"{'landmark':18s} {'n':>5s} {'dx px':>6s} {'dy px':>6s} {'err':>5s} {'after':>5s}"
              f"  offset (body axes, m)  carrier")
        for name, r in res.items():
            o = r["offset_body"]
            print(f"{name:18s} {r['n']:5d} {r['dx']:6.2f} {r['dy']:6.2f} {r['err_before']:5.2f} "
                  f"{r['err_after']:5.2f}  ({o[0]:+.3f}, {o[1]:+.3f}, {o[2]:+.3f})  {r['carrier']}")
        print("\n# keypoints._ANNY_OFFSETS "
              "(landmark: (carrier joint, rest-pose body axes, metres))")
        for name, r in res.items():
            o = r["offset_body"]
            print(f'    "{name}": ("{r["carrier"]}", ({o[0]:+.3f}, {o[1]:+.3f}, {o[2]:+.3f})),')
        rows = res
    else:
        over = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
        cfg = BodyFitConfig(**over)
        rows = []
        print(f"{'scene':16s} {'det %':>5s} {'detect s':>8s} {'fit s':>6s} {'MPJPE12':>7s} "
              f"{'MPJPE15':>7s} {'depth':>6s} {'lateral':>7s} {'2D det':>6s} {'2D gt':>6s}")
        for d in args.scenes:
            r = evaluate_scene(d, body, cfg, args.cache)
            rows.append(r)
            print(f"{r['scene']:16s} {100 * r['detected']:5.0f} {r['detect_s']:8.1f} "
                  f"{r['fit_s']:6.1f} {r['mpjpe12_cm']:7.1f} {r['mpjpe15_cm']:7.1f} "
                  f"{r['depth_err_cm']:6.1f} {r['lateral_err_cm']:7.1f} "
                  f"{r['kp2d_vs_detected_px']:6.2f} {r['kp2d_vs_gt_px']:6.2f}")
        if rows:
            keys = ("fit_s", "mpjpe12_cm", "mpjpe15_cm", "depth_err_cm", "lateral_err_cm",
                    "kp2d_vs_detected_px", "kp2d_vs_gt_px")
            mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
            print(f"{'mean':16s} {'':5s} {'':8s} {mean['fit_s']:6.1f} {mean['mpjpe12_cm']:7.1f} "
                  f"{mean['mpjpe15_cm']:7.1f} {mean['depth_err_cm']:6.1f} "
                  f"{mean['lateral_err_cm']:7.1f} {mean['kp2d_vs_detected_px']:6.2f} "
                  f"{mean['kp2d_vs_gt_px']:6.2f}")
    if args.json:
        from arthoi.io import write_json

        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
