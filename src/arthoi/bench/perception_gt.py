"""Ground truth for the perception stage, from a generated scene's ``gt/`` folder.

Benchmarks and tests only: the reconstruction (``arthoi.perception``) never reads ``gt/``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arthoi.errors import SceneError


@dataclass
class _GroundTruth:
    depth: np.ndarray
    """[T, H, W] float32 camera z-depth in metres (0 = no surface)."""
    part: np.ndarray
    """[T, H, W] bool moving-part mask."""
    human: np.ndarray
    """[T, H, W] bool person mask."""
    part_poses: np.ndarray
    """[T, 4, 4] x(t) = P(t) x(0), world frame."""


def _load_gt(scene_dir: Path) -> tuple[object, _GroundTruth]:
    from arthoi.scene.format import load_scene
    from arthoi.scene.video import read_depth_png, read_mask_png

    scene = load_scene(scene_dir, check_files=False)
    gt = scene_dir / "gt"
    poses_path = gt / "part_poses.npy"
    if not poses_path.is_file():
        raise SceneError(poses_path, "ground-truth part poses not found (not a generated scene?)")
    poses = np.load(poses_path, allow_pickle=False)
    T = len(poses)
    if poses.shape != (T, 4, 4):
        raise SceneError(poses_path, f"expected [T, 4, 4], got {list(poses.shape)}")
    name = [f"{t:05d}.png" for t in range(T)]
    depth = np.stack([read_depth_png(gt / "depth" / n) for n in name])
    part = np.stack([read_mask_png(gt / "masks" / "part" / n) for n in name])
    human = np.stack([read_mask_png(gt / "masks" / "human" / n) for n in name])
    return scene, _GroundTruth(depth, part, human, poses)


def _bilinear_depth(depth: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] at xy [N, 2]: (bilinear value [N], the four neighbour depths [N, 4]);
    NaN outside the image."""
    H, W = depth.shape
    x, y = xy[:, 0], xy[:, 1]
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x0 = np.clip(np.floor(x), 0, W - 2).astype(int)
    y0 = np.clip(np.floor(y), 0, H - 2).astype(int)
    fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    d4 = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1)
    w4 = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    d = (d4 * w4).sum(1)
    valid = inside & (d4 > 0).all(1)
    return np.where(valid, d, np.nan), np.where(inside[:, None] & (d4 > 0), d4, np.nan)


def gt_tracks(scene_dir: str | Path, queries: np.ndarray,
              depth_tolerance_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """True 2D tracks of query pixels in a generated scene.

    A query pixel (t, x, y) is lifted with the true depth of frame t to a world point; inside
    the moving-part mask of frame t it moves with the part (x(s) = P(s) P(t)^-1 x(t)), else it
    is static. It is projected to every frame s and is visible there when it lies inside the
    image, its projected depth matches the true depth of frame s within ``depth_tolerance_m``
    (bilinear depth, or any of the four neighbouring pixels, so slanted surfaces pass), and
    the person does not cover it.

    Queries on the person or on pixels without depth have no ground truth: NaN positions,
    never visible.

    Args:
        scene_dir: a generated scene folder (with gt/).
        queries: [N, 3] (t, x, y), pixel coordinates in the OpenCV convention.
        depth_tolerance_m: largest depth mismatch of a visible point (metres).

    Returns:
        xy [T, N, 2] float32 projected positions, visible [T, N] bool.
    """
    scene_dir = Path(scene_dir)
    scene, gt = _load_gt(scene_dir)
    cam = scene.camera
    q = np.asarray(queries, np.float64).reshape(-1, 3)
    T, H, W = gt.depth.shape
    N = len(q)
    xy = np.full((T, N, 2), np.nan)
    visible = np.zeros((T, N), bool)
    K_inv, T_wc = np.linalg.inv(cam.K), cam.T_wc

    x0 = np.full((N, 3), np.nan)  # world point at frame 0
    moving = np.zeros(N, bool)
    for t in np.unique(q[:, 0]).astype(int):
        sel = np.flatnonzero(q[:, 0] == t)
        pix = q[sel, 1:]
        d, d4 = _bilinear_depth(gt.depth[t], pix)
        d = np.where(np.isnan(d), np.nanmin(np.where(np.isnan(d4), np.inf, d4), 1), d)
        d = np.where(np.isfinite(d), d, np.nan)
        ij = np.round(pix).astype(int)
        ij[:, 0] = np.clip(ij[:, 0], 0, W - 1)
        ij[:, 1] = np.clip(ij[:, 1], 0, H - 1)
        on_human = gt.human[t, ij[:, 1], ij[:, 0]]
        d[on_human] = np.nan
        rays = np.concatenate([pix, np.ones((len(sel), 1))], 1) @ K_inv.T
        xw = (rays * d[:, None]) @ T_wc[:3, :3].T + T_wc[:3, 3]
        mv = gt.part[t, ij[:, 1], ij[:, 0]]
        back = np.linalg.inv(gt.part_poses[t])
        xw[mv] = xw[mv] @ back[:3, :3].T + back[:3, 3]
        x0[sel], moving[sel] = xw, mv

    ok = np.isfinite(x0).all(1)
    for s in range(T):
        P = gt.part_poses[s]
        xs = np.where(moving[:, None], x0 @ P[:3, :3].T + P[:3, 3], x0)
        uv, z = cam.project(np.where(ok[:, None], xs, 0.0))
        uv[~ok] = np.nan
        xy[s] = uv
        d, d4 = _bilinear_depth(gt.depth[s], np.nan_to_num(uv, nan=-1.0))
        close = np.abs(d - z) < depth_tolerance_m
        close |= (np.abs(d4 - z[:, None]) < depth_tolerance_m).any(1)
        ij = np.clip(np.round(np.nan_to_num(uv, nan=0.0)).astype(int), 0, [W - 1, H - 1])
        visible[s] = ok & (z > 0) & close & ~gt.human[s, ij[:, 1], ij[:, 0]]
    return xy.astype(np.float32), visible


@dataclass
class TrackMetrics:
    """Point-track accuracy on a generated scene (pixels; fractions in [0, 1])."""

    tracks: int
    """Tracks with ground truth (queries not on the person, with depth)."""
    moving_tracks: int
    """Of those, seeded on frame 0 on the moving part."""
    epe_median_px: float
    """Median end-point error over all (frame, track) where the point is truly visible."""
    epe_median_tracked_px: float
    """The same, only where the tracker also says visible."""
    moving_epe_median_px: float
    """Median end-point error of the moving-part tracks where truly visible."""
    moving_survival: float
    """Moving-part tracks that end the clip right: visible and within ``survive_px`` of the
    truth where the point is visible, or marked not visible where it is hidden."""
    visibility_accuracy: float
    """Agreement of the visible flags with the truth over all (frame, track)."""
    precision: float
    """(frame, track) pairs the tracker calls visible that are visible and within
    ``survive_px`` of the truth."""


def evaluate_tracks(scene_dir: str | Path, tracks, survive_px: float = 4.0) -> TrackMetrics:
    """Compare ``tracks`` (an :class:`arthoi.perception.tracks.Tracks` of the scene's video)
    with :func:`gt_tracks` of its queries."""
    from arthoi.scene.video import read_mask_png

    scene_dir = Path(scene_dir)
    q = tracks.queries
    gxy, gvis = gt_tracks(scene_dir, q)
    if gxy.shape != tracks.xy.shape:
        raise SceneError(scene_dir, f"tracks cover {tracks.num_frames} frames, the scene "
                                    f"{gxy.shape[0]}")
    defined = np.isfinite(gxy[0, :, 0])
    err = np.where(defined[None], np.linalg.norm(tracks.xy - np.nan_to_num(gxy), axis=-1), np.inf)
    part0 = read_mask_png(scene_dir / "gt" / "masks" / "part" / "00000.png")
    ij = np.round(q[:, 1:]).astype(int)
    ij[:, 0] = np.clip(ij[:, 0], 0, part0.shape[1] - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, part0.shape[0] - 1)
    moving = defined & (tracks.query_frame == 0) & part0[ij[:, 1], ij[:, 0]]
    vis = tracks.visible
    last = -1
    right = (vis[last] & gvis[last] & (err[last] < survive_px)) | (~vis[last] & ~gvis[last])

    def median(values):
        return float(np.median(values)) if values.size else float("nan")

    return TrackMetrics(
        tracks=int(defined.sum()), moving_tracks=int(moving.sum()),
        epe_median_px=median(err[gvis]),
        epe_median_tracked_px=median(err[gvis & vis]),
        moving_epe_median_px=median(err[:, moving][gvis[:, moving]]),
        moving_survival=float(right[moving].mean()) if moving.any() else float("nan"),
        visibility_accuracy=float((vis == gvis)[:, defined].mean()) if defined.any()
        else float("nan"),
        precision=float((vis & gvis & (err < survive_px)).sum()
                        / max(int(vis[:, defined].sum()), 1)),
    )
