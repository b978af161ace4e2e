"""Dense masks from point prompts (SAM's role in ArtHOI Stage I, SPEC §3.2.2) and mask folders.

Stage I prompts a dense segmenter per frame with the dynamic tracks (positive) and the static
ones (negative) to get the moving part's mask M^d(t). The default backend needs no weights:
GrabCut seeded by the prompts. A Gaussian kernel density of positives against negatives sets
GrabCut's probable labels, small disks at the prompts its sure labels, and the colour models
and image edges then place the boundary between them. An optional SAM / SAM2 backend answers
the same call from a user-supplied checkpoint.

Two facts of Stage I's prompts shape the video functions. The static tracks include the part's
points near its hinge (they move less than τ_f), so :func:`segment_tracks` keeps only tracks
that never moved as negatives and :func:`segment_video` drops, per frame, negatives whose
neighbourhood changed since frame 0. And MediaPipe's person mask often swallows the held part,
so the human is best passed as an ``occluder`` (colour decides there) rather than cut out of
the region.

Conventions: images [H, W, 3] uint8 RGB; prompts [N, 2] pixel (x, y) = (column, row) with
pixel centres at integers; masks [H, W] bool. OpenCV (cv2) and the SAM packages are imported
inside the functions that use them.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from arthoi.config import MaskConfig
from arthoi.errors import ArthoiError, SceneError, ShapeError

_NUMBERED_PNG = re.compile(r"^(\d+)\.png$", re.IGNORECASE)


class PointSegmenter(Protocol):
    """Anything that turns point prompts on one image into a mask (GrabCut, SAM)."""

    def segment_from_points(self, image: np.ndarray, positive: np.ndarray,
                            negative: np.ndarray, *, prior: np.ndarray | None = None,
                            region: np.ndarray | None = None,
                            occluder: np.ndarray | None = None) -> np.ndarray: ...


def grow_masks(masks: np.ndarray, radius_px: int) -> np.ndarray:
    """Masks [..., H, W] bool, each grown by a disk of ``radius_px`` pixels (0: a copy)."""
    import cv2

    m = np.asarray(masks, bool)
    if radius_px <= 0:
        return m.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1,) * 2)
    flat = m.reshape(-1, *m.shape[-2:])
    return np.stack([cv2.dilate(x.astype(np.uint8), k) > 0 for x in flat]).reshape(m.shape)


# --------------------------------------------------------------------------- input checks


def _image(image: np.ndarray, name: str = "image") -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ShapeError(name, "[H, W, 3]", image.shape)
    if image.dtype != np.uint8:
        raise ArthoiError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    return image


def _points(points: np.ndarray | None, name: str) -> np.ndarray:
    if points is None:
        return np.zeros((0, 2))
    pts = np.asarray(points, np.float64)
    if pts.size == 0:
        return np.zeros((0, 2))
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ShapeError(name, "[N, 2] pixel (x, y)", pts.shape)
    return pts[np.isfinite(pts).all(1)]


def _plane(array: np.ndarray | None, shape: tuple[int, int], name: str) -> np.ndarray | None:
    if array is None:
        return None
    array = np.asarray(array)
    if array.shape != shape:
        raise ShapeError(name, f"[{shape[0]}, {shape[1]}] (the image's H, W)", array.shape)
    return array


def _pixels(points: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixel (row, col) of each (x, y) point inside the image."""
    ij = np.rint(points[:, ::-1]).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    return ij[inside, 0], ij[inside, 1]


# --------------------------------------------------------------------------- GrabCut backend


def prompt_density_prior(shape: tuple[int, int], positive: np.ndarray, negative: np.ndarray,
                         region: np.ndarray | None = None,
                         config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Soft foreground prior [H, W] in [0, 1] from point prompts: a Gaussian kernel density of
    the positives against the negatives plus a constant background density, so pixels
    farther than ``config.kde_reach`` kernel widths from every positive fall below 0.5.

    It is a smooth nearest-prompt (Voronoi) labelling that outvotes an isolated wrong prompt.
    The kernel width follows the prompts' mean spacing (region area / prompt count).
    """
    import cv2

    H, W = shape
    pos_r, pos_c = _pixels(positive, shape)
    neg_r, neg_c = _pixels(negative, shape)
    if len(pos_r) == 0:
        return np.zeros(shape, np.float32)
    area = float(region.sum()) if region is not None and region.any() else float(H * W)
    spacing = math.sqrt(area / (len(pos_r) + len(neg_r)))
    sigma = float(np.clip(config.kde_sigma_scale * spacing, config.kde_sigma_min_px,
                          config.kde_sigma_max * math.hypot(H, W)))
    ksize = 2 * int(math.ceil(3.5 * sigma)) + 1

    def density(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        counts = np.zeros(shape, np.float32)
        np.add.at(counts, (rows, cols), 1.0)
        return cv2.GaussianBlur(counts, (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)

    d_pos, d_neg = density(pos_r, pos_c), density(neg_r, neg_c)
    # One positive at kde_reach·σ balances this constant: beyond it, background wins.
    g0 = 1.0 / (2.0 * math.pi * sigma**2)
    background = g0 * math.exp(-0.5 * config.kde_reach**2)
    return d_pos / (d_pos + d_neg + background)


def _disk_labels(labels: np.ndarray, rows: np.ndarray, cols: np.ndarray, value: int,
                 radius: int, allowed: np.ndarray) -> None:
    """Set ``labels`` to ``value`` in disks at (rows, cols), only where ``allowed``."""
    import cv2

    stamp = np.zeros(labels.shape, np.uint8)
    for r, c in zip(rows.tolist(), cols.tolist()):
        cv2.circle(stamp, (c, r), radius, 1, thickness=-1)
    labels[(stamp > 0) & allowed] = value


def clean_mask(mask: np.ndarray, keep_rows: np.ndarray, keep_cols: np.ndarray,
               region: np.ndarray | None = None, fill_holes: bool = True) -> np.ndarray:
    """Keep the connected components (8-connected) of ``mask`` [H, W] bool that contain one of
    the pixels (keep_rows, keep_cols), fill their enclosed holes, clip to ``region``."""
    from scipy import ndimage

    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if n == 0:
        return mask.copy()
    hit = np.unique(labels[keep_rows, keep_cols])
    out = np.isin(labels, hit[hit > 0])
    if fill_holes:
        out = ndimage.binary_fill_holes(out)
    return out & region if region is not None else out


def _bbox(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    rows, cols = np.nonzero(mask)
    H, W = mask.shape
    return (slice(max(rows.min() - margin, 0), min(rows.max() + margin + 1, H)),
            slice(max(cols.min() - margin, 0), min(cols.max() + margin + 1, W)))


def segment_from_points(image: np.ndarray, positive: np.ndarray, negative: np.ndarray, *,
                        prior: np.ndarray | None = None, region: np.ndarray | None = None,
                        occluder: np.ndarray | None = None,
                        config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Segment the object the positive prompts lie on, against the negative prompts.

    Args:
        image: [H, W, 3] uint8 RGB.
        positive: [P, 2] pixel (x, y) prompts on the wanted segment (e.g. the moving part).
        negative: [Q, 2] pixel (x, y) prompts off it (static object, background).
        prior: optional [H, W] soft (float in [0, 1]) or bool mask, e.g. the previous frame's
            mask warped to this frame or a rendered silhouette; blended with the prompts'
            density prior by ``config.prior_weight``.
        region: optional [H, W] bool: where the answer may lie (e.g. the object region).
            Everything outside is sure background.
        occluder: optional [H, W] bool: an uncertain occluder inside the region (e.g. the
            human mask, when it is not subtracted from the region): its pixels start as
            probable background whatever the prompts around them say, prompts inside it
            still count (a visible track is evidence the occluder mask is wrong there), and
            the colour models decide. MediaPipe's person masks often swallow the held part.
        config: ``backend`` "grabcut" (default) or "sam" (``sam_checkpoint``, loaded once and
            cached).

    Returns:
        [H, W] bool: the connected components that hold a positive prompt, holes filled,
        inside ``region``. All false when no positive prompt lies in the region.
    """
    if config.backend == "sam":
        return _cached_sam(config.sam_checkpoint, config.sam_model_type, config.sam_device,
                           config.sam_max_points).segment_from_points(
            image, positive, negative, prior=prior, region=region, occluder=occluder)
    if config.backend != "grabcut":
        raise ArthoiError(f"masks.backend {config.backend!r} has no per-image segmentation "
                          f"(use 'grabcut' or 'sam'; 'folder' masks come from load_mask_folder)")
    return _grabcut(image, positive, negative, prior, region, occluder, config)


def _grabcut(image, positive, negative, prior, region, occluder,
             config: MaskConfig) -> np.ndarray:
    import cv2

    image = _image(image)
    shape = image.shape[:2]
    positive, negative = _points(positive, "positive"), _points(negative, "negative")
    prior = _plane(prior, shape, "prior")
    region = _plane(region, shape, "region")
    region = np.ones(shape, bool) if region is None else region.astype(bool)
    occluder = _plane(occluder, shape, "occluder")
    occluder = None if occluder is None else occluder.astype(bool) & region

    pos_r, pos_c = _pixels(positive, shape)
    in_region = region[pos_r, pos_c]
    pos_r, pos_c = pos_r[in_region], pos_c[in_region]
    if len(pos_r) == 0:
        return np.zeros(shape, bool)
    neg_r, neg_c = _pixels(negative, shape)

    p_points = prompt_density_prior(shape, np.stack([pos_c, pos_r], 1).astype(float),
                                    np.stack([neg_c, neg_r], 1).astype(float), region, config)
    p = p_points
    if prior is not None:
        p = (1.0 - config.prior_weight) * p_points + config.prior_weight * np.clip(
            prior.astype(np.float32), 0.0, 1.0)

    labels = np.where(p >= 0.5, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    if occluder is not None:
        # Under an uncertain occluder (the human mask), prompts around it say nothing about
        # the hidden pixels: they start as background and the colour models decide.
        labels[occluder] = cv2.GC_PR_BGD
    labels[~region] = cv2.GC_BGD
    radius = max(1, int(round(config.seed_radius * math.hypot(*shape))))
    # Sure labels only where the prompts' own density agrees: a stray track is outvoted.
    _disk_labels(labels, neg_r, neg_c, cv2.GC_BGD, radius, p_points < 0.5)
    _disk_labels(labels, pos_r, pos_c, cv2.GC_FGD, radius, region & (p_points >= 0.5))

    rows, cols = _bbox(region, int(round(config.crop_margin * math.hypot(*shape))))
    lab = np.ascontiguousarray(labels[rows, cols])
    is_fg = (lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)
    if is_fg.all() or not is_fg.any():
        fg = is_fg  # GrabCut needs samples of both labels; the prior alone decides.
    else:
        bgr = np.ascontiguousarray(image[rows, cols, ::-1])
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(0)  # GrabCut seeds its colour models by k-means: same input, same mask
        cv2.grabCut(bgr, lab, None, bgd, fgd, config.grabcut_iterations,
                    cv2.GC_INIT_WITH_MASK)
        fg = (lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)
    out = np.zeros(shape, bool)
    out[rows, cols] = fg
    out &= region
    keep = p_points[pos_r, pos_c] >= 0.5
    cleaned = clean_mask(out, pos_r[keep], pos_c[keep], region, config.fill_holes)
    # Filled holes never claim occluder pixels that GrabCut left as background (a hand).
    return cleaned if occluder is None else cleaned & (out | ~occluder)


# --------------------------------------------------------------------------- video


def _flow_warp(mask: np.ndarray, prev_gray: np.ndarray, gray: np.ndarray) -> np.ndarray:
    """Carry a soft mask [H, W] from the previous frame to this one with dense optical flow
    (DIS, this frame → previous, so every pixel of this frame samples the previous mask)."""
    import cv2

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flow = dis.calc(gray, prev_gray, None)
    H, W = mask.shape
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(mask.astype(np.float32), jj + flow[..., 0], ii + flow[..., 1],
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def segment_video(frames: np.ndarray, positives: Sequence[np.ndarray],
                  negatives: Sequence[np.ndarray], regions: np.ndarray | None = None,
                  config: MaskConfig = MaskConfig(), *, occluders: np.ndarray | None = None,
                  segmenter: PointSegmenter | None = None) -> np.ndarray:
    """Segment every frame from its prompts, each frame using the previous one's result.

    Args:
        frames: [T, H, W, 3] uint8 RGB.
        positives: T arrays [P_t, 2] pixel (x, y): prompts on the moving part at frame t
            (e.g. the visible dynamic tracks located at frame t).
        negatives: T arrays [Q_t, 2] pixel (x, y): static prompts at frame t.
        regions: optional [T, H, W] bool: where frame t's mask may lie.
        occluders: optional [T, H, W] bool: uncertain occluders (the human masks) inside the
            regions, see :func:`segment_from_points`.
        config: the backend and its settings. With ``temporal_prior`` the previous frame's
            mask, carried to frame t by optical flow, is the prior of frame t, and on a frame
            without any positive prompt its confident pixels prompt instead.
        segmenter: a ready backend (e.g. a :class:`SamSegmenter`); default from ``config``.

    Returns:
        [T, H, W] bool. Backend "folder" returns ``config.part_mask_folder`` (clipped to
        ``regions``) instead.
    """
    import cv2

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[3] != 3:
        raise ShapeError("frames", "[T, H, W, 3]", frames.shape)
    T, H, W = frames.shape[:3]
    if len(positives) != T or len(negatives) != T:
        raise ArthoiError(f"segment_video needs one prompt array per frame: {T} frames, "
                          f"{len(positives)} positive and {len(negatives)} negative arrays")
    if regions is not None:
        regions = np.asarray(regions, bool)
        if regions.shape != (T, H, W):
            raise ShapeError("regions", f"[{T}, {H}, {W}]", regions.shape)
    if occluders is not None:
        occluders = np.asarray(occluders, bool)
        if occluders.shape != (T, H, W):
            raise ShapeError("occluders", f"[{T}, {H}, {W}]", occluders.shape)
    if config.backend == "folder" and segmenter is None:
        masks = load_mask_folder(config.part_mask_folder, num_frames=T, size=(H, W))
        return masks & regions if regions is not None else masks
    if segmenter is None:
        segmenter = make_segmenter(config)

    out = np.zeros((T, H, W), bool)
    prev_gray = None
    for t in range(T):
        gray = cv2.cvtColor(np.ascontiguousarray(frames[t]), cv2.COLOR_RGB2GRAY)
        prior = None
        if config.temporal_prior and t > 0 and out[t - 1].any():
            prior = _flow_warp(out[t - 1], prev_gray, gray)
        positive = _points(positives[t], f"positives[{t}]")
        negative = _points(negatives[t], f"negatives[{t}]")
        if config.negative_change_threshold > 0 and t > 0:
            negative = negative[unchanged_points(frames[t], frames[0], negative, config)]
        if prior is not None and not _any_inside(positive, H, W, regions, t):
            # Every dynamic track hidden (by the person, or the part turned away from the
            # camera): the part carried over from the previous frame prompts instead.
            positive = _confident_points(prior, config.prior_prompt_step)
        out[t] = segmenter.segment_from_points(
            frames[t], positive, negative, prior=prior,
            region=None if regions is None else regions[t],
            occluder=None if occluders is None else occluders[t])
        prev_gray = gray
    return out


def _any_inside(points: np.ndarray, H: int, W: int, regions: np.ndarray | None,
                t: int) -> bool:
    r, c = _pixels(points, (H, W))
    return bool(len(r)) if regions is None else bool(regions[t][r, c].any())


def _confident_points(prior: np.ndarray, step: int, level: float = 0.9) -> np.ndarray:
    """(x, y) [N, 2] grid points, ``step`` px apart, where the soft ``prior`` ≥ ``level``."""
    H, W = prior.shape
    ii, jj = np.mgrid[step // 2:H:step, step // 2:W:step]
    keep = prior[ii, jj] >= level
    return np.stack([jj[keep], ii[keep]], 1).astype(np.float64)


def segment_tracks(frames: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                   dynamic: np.ndarray, regions: np.ndarray | None = None,
                   config: MaskConfig = MaskConfig(), *, occluders: np.ndarray | None = None,
                   segmenter: PointSegmenter | None = None) -> np.ndarray:
    """Stage I's call (SPEC §3.2.2): the visible dynamic tracks of each frame prompt positive,
    the visible static ones negative, through :func:`segment_video`.

    "Static" is the tracks that moved less than τ_f; the part's points near a hinge are among
    them, and as negatives they would carve the hinge side out of the part. A negative prompt
    claims the point does not move, so only tracks whose largest displacement from their
    first visible position is within ``config.static_max_motion`` (tracking noise) are
    negatives; the ones between that and τ_f prompt nothing and the image decides there.

    Args:
        frames: [T, H, W, 3] uint8 RGB.
        tracks: [T, N, 2] pixel (x, y) of every track at every frame.
        visible: [T, N] bool.
        dynamic: [N] bool: the tracks that moved more than the threshold τ_f.
        regions, occluders, segmenter: as in :func:`segment_video`.

    Returns:
        [T, H, W] bool moving-part masks.
    """
    frames = np.asarray(frames)
    tracks = np.asarray(tracks, np.float64)
    visible = np.asarray(visible, bool)
    dynamic = np.asarray(dynamic, bool)
    T = len(frames)
    if tracks.ndim != 3 or tracks.shape[0] != T or tracks.shape[2] != 2:
        raise ShapeError("tracks", f"[{T}, N, 2]", tracks.shape)
    N = tracks.shape[1]
    if visible.shape != (T, N):
        raise ShapeError("visible", f"[{T}, {N}]", visible.shape)
    if dynamic.shape != (N,):
        raise ShapeError("dynamic", f"[{N}]", dynamic.shape)
    visible = visible & np.isfinite(tracks).all(2)
    first = np.argmax(visible, axis=0)                        # first visible frame per track
    start = tracks[first, np.arange(N)]
    motion = np.where(visible, np.linalg.norm(tracks - start, axis=2), 0.0).max(0)
    diag = math.hypot(*frames.shape[1:3])
    static = ~dynamic & visible.any(0) & (motion <= config.static_max_motion * diag)
    positives = [tracks[t][visible[t] & dynamic] for t in range(T)]
    negatives = [tracks[t][visible[t] & static] for t in range(T)]
    return segment_video(frames, positives, negatives, regions, config, occluders=occluders,
                         segmenter=segmenter)


def unchanged_points(image: np.ndarray, reference: np.ndarray, points: np.ndarray,
                     config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Which (x, y) points [N, 2] look the same in ``image`` as in ``reference`` (both
    [H, W, 3] uint8, e.g. frame t and frame 0): mean absolute colour difference over a
    (2·``change_radius`` + 1)² window below ``negative_change_threshold`` grey levels, or
    below ``negative_change_noise`` times the points' median difference if that is larger.

    Static prompts of Stage I are the tracks that moved less than a threshold, so the part's
    points near a hinge are among them; their neighbourhood changes as the part turns, while
    a truly static point's does not. Returns [N] bool (points outside the image: False).
    """
    import cv2

    diff = np.abs(image.astype(np.int16) - reference.astype(np.int16)).max(axis=2)
    k = 2 * config.change_radius + 1
    diff = cv2.blur(diff.astype(np.float32), (k, k))
    points = _points(points, "points")
    ij = np.rint(points[:, ::-1]).astype(np.int64)
    H, W = diff.shape
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < H) & (ij[:, 1] >= 0) & (ij[:, 1] < W)
    out = np.zeros(len(points), bool)
    if inside.any():
        d = diff[ij[inside, 0], ij[inside, 1]]
        out[inside] = d < max(config.negative_change_threshold,
                              config.negative_change_noise * float(np.median(d)))
    return out


class GrabCutSegmenter:
    """The weight-free backend as an object with the :class:`PointSegmenter` call."""

    def __init__(self, config: MaskConfig = MaskConfig()):
        self.config = config

    def segment_from_points(self, image, positive, negative, *, prior=None, region=None,
                            occluder=None):
        return _grabcut(image, positive, negative, prior, region, occluder, self.config)


def make_segmenter(config: MaskConfig = MaskConfig()) -> PointSegmenter:
    """The backend ``config.backend`` names ("grabcut" or "sam")."""
    if config.backend == "grabcut":
        return GrabCutSegmenter(config)
    if config.backend == "sam":
        if not config.sam_checkpoint:
            raise ArthoiError("masks.backend 'sam' needs masks.sam_checkpoint (a local path)")
        return _cached_sam(config.sam_checkpoint, config.sam_model_type, config.sam_device,
                           config.sam_max_points)
    raise ArthoiError(f"masks.backend {config.backend!r} is not a point-prompt segmenter")


# --------------------------------------------------------------------------- SAM backend


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Up to ``k`` of ``points`` [N, 2], greedily spread out (first = the one nearest the
    centroid, then each next one farthest from those taken). Deterministic."""
    points = np.asarray(points, np.float64)
    if len(points) <= k:
        return points
    taken = [int(np.argmin(((points - points.mean(0)) ** 2).sum(1)))]
    dist = ((points - points[taken[0]]) ** 2).sum(1)
    for _ in range(k - 1):
        taken.append(int(np.argmax(dist)))
        dist = np.minimum(dist, ((points - points[taken[-1]]) ** 2).sum(1))
    return points[taken]


class SamSegmenter:
    """Segment Anything (``segment_anything``) or SAM2 (``sam2``) from a local checkpoint.

    The package is imported and the weights loaded (``torch.load(weights_only=True)``) when the
    object is made; nothing is ever downloaded. Prompts are farthest-point subsampled to
    ``max_points`` per label. With a prior, of SAM's three candidates the one that best
    overlaps it is kept, otherwise SAM's own choice.

    Args:
        checkpoint_path: the ``.pth`` / ``.pt`` checkpoint.
        model_type: "vit_h", "vit_l", "vit_b" (SAM) or a SAM2 config name such as
            "sam2.1_hiera_l" (or a path to a SAM2 config .yaml).
        device: "auto", "cpu" or "cuda".
    """

    def __init__(self, checkpoint_path: str | Path, model_type: str = "vit_h",
                 device: str = "auto", max_points: int = 24):
        path = Path(checkpoint_path)
        if not path.is_file():
            raise ArthoiError(f"SAM checkpoint not found: {path}")
        import torch

        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.checkpoint_path, self.model_type, self.device = path, model_type, device
        self.max_points = max_points
        if model_type.startswith("sam2") or model_type.endswith(".yaml"):
            self.predictor = self._load_sam2(path, model_type, device)
        else:
            self.predictor = self._load_sam1(path, model_type, device)
        self._image_key: tuple | None = None

    @staticmethod
    def _state_dict(path: Path) -> dict:
        import torch

        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ArthoiError(f"cannot read SAM checkpoint {path}: {exc}") from None
        if isinstance(state, dict) and isinstance(state.get("model"), dict):
            state = state["model"]  # SAM2 checkpoints wrap the weights
        if not isinstance(state, dict):
            raise ArthoiError(f"SAM checkpoint {path} holds no state dict")
        return state

    def _load_sam1(self, path: Path, model_type: str, device: str):
        try:
            from segment_anything import SamPredictor, sam_model_registry
        except ImportError:
            raise ArthoiError("the SAM backend needs the 'segment_anything' package "
                              "(pip install segment-anything)") from None
        if model_type not in sam_model_registry:
            raise ArthoiError(f"unknown SAM model_type {model_type!r}; expected one of "
                              f"{sorted(sam_model_registry)}")
        model = sam_model_registry[model_type](checkpoint=None)
        try:
            model.load_state_dict(self._state_dict(path))
        except RuntimeError as exc:
            raise ArthoiError(f"SAM checkpoint {path} does not fit model_type "
                              f"{model_type!r}: {str(exc).splitlines()[0]}") from None
        return SamPredictor(model.to(device).eval())

    def _load_sam2(self, path: Path, model_type: str, device: str):
        try:
            from sam2.build_sam import build_sam2
            from sam2.sam2_image_predictor import SAM2ImagePredictor
        except ImportError:
            raise ArthoiError("the SAM2 backend needs the 'sam2' package "
                              "(pip install sam2)") from None
        if model_type.endswith(".yaml"):
            config_file = model_type
        else:
            family = "sam2.1" if model_type.startswith("sam2.1") else "sam2"
            config_file = f"configs/{family}/{model_type}.yaml"
        try:
            model = build_sam2(config_file, ckpt_path=None, device=device)
            model.load_state_dict(self._state_dict(path))
        except ArthoiError:
            raise
        except Exception as exc:
            raise ArthoiError(f"cannot build SAM2 {model_type!r} from {path}: "
                              f"{str(exc).splitlines()[0]}") from None
        return SAM2ImagePredictor(model.eval())

    def segment_from_points(self, image: np.ndarray, positive: np.ndarray,
                            negative: np.ndarray, *, prior: np.ndarray | None = None,
                            region: np.ndarray | None = None,
                            occluder: np.ndarray | None = None) -> np.ndarray:
        """Same contract as :func:`segment_from_points`. SAM sees an occluder in the image
        itself and decides its pixels from appearance, so ``occluder`` is accepted for the
        common call and not used."""
        import torch

        image = _image(image)
        shape = image.shape[:2]
        positive, negative = _points(positive, "positive"), _points(negative, "negative")
        prior = _plane(prior, shape, "prior")
        region = _plane(region, shape, "region")
        if region is not None:
            region = region.astype(bool)
            r, c = _pixels(positive, shape)
            positive = np.stack([c, r], 1)[region[r, c]].astype(float)
        if len(positive) == 0:
            return np.zeros(shape, bool)
        pos = farthest_points(positive, self.max_points)
        neg = farthest_points(negative, self.max_points)
        coords = np.concatenate([pos, neg]).astype(np.float32)
        labels = np.concatenate([np.ones(len(pos)), np.zeros(len(neg))]).astype(np.int32)

        # Embedding the image is the expensive step; repeated calls on one image reuse it.
        key = (image.shape, hash(image.tobytes()))
        with torch.inference_mode():
            if key != self._image_key:
                self.predictor.set_image(np.ascontiguousarray(image))
                self._image_key = key
            # SAM's three candidates resolve a lone click's ambiguity; with several clicks
            # its authors advise one mask, unless a prior is there to choose among them.
            masks, scores, _ = self.predictor.predict(
                point_coords=coords, point_labels=labels,
                multimask_output=len(coords) == 1 or prior is not None)
        masks = np.asarray(masks) > 0.5
        if prior is not None:
            soft = np.asarray(prior, np.float32) >= 0.5
            iou = [(m & soft).sum() / max((m | soft).sum(), 1) for m in masks]
            best = int(np.argmax(iou))
        else:
            best = int(np.argmax(np.asarray(scores)))
        mask = masks[best] & region if region is not None else masks[best]
        r, c = _pixels(pos, shape)
        return clean_mask(mask, r, c, region)


@functools.lru_cache(maxsize=1)
def _cached_sam(checkpoint: str | None, model_type: str, device: str,
                max_points: int) -> SamSegmenter:
    if not checkpoint:
        raise ArthoiError("masks.backend 'sam' needs masks.sam_checkpoint (a local path)")
    return SamSegmenter(checkpoint, model_type, device, max_points)


# --------------------------------------------------------------------------- mask folders


def _mask_files(folder: Path) -> list[Path]:
    pngs = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".png"]
    numbered = [p for p in pngs if _NUMBERED_PNG.match(p.name)]
    if numbered:  # 00000.png, 00001.png, ...: in numeric order, other PNGs ignored
        return sorted(numbered, key=lambda p: int(_NUMBERED_PNG.match(p.name).group(1)))
    return sorted(pngs)


def load_mask_folder(folder: str | Path, num_frames: int | None = None,
                     size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a folder of per-frame mask PNGs as [T, H, W] bool.

    Frames are the numbered files (``%05d.png`` or any ``<digits>.png``) in numeric order, or,
    when there are none, every ``*.png`` in sorted name order. Any nonzero value is True (0/255
    masks, label images, RGB(A) masks: any colour channel).

    Args:
        folder: the folder.
        num_frames: the expected frame count T (checked).
        size: the expected (height, width) of every mask (checked).

    Raises:
        SceneError: naming the folder (missing, empty, wrong count) or the file (unreadable,
            wrong size).
    """
    import imageio.v2 as imageio

    if folder is None:
        raise ArthoiError("no mask folder given")
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(folder, "mask folder not found")
    files = _mask_files(folder)
    if not files:
        raise SceneError(folder, "mask folder holds no PNG files")
    if num_frames is not None and len(files) != num_frames:
        raise SceneError(folder, f"mask folder holds {len(files)} PNG files, expected "
                                 f"{num_frames} (one per frame)")
    masks = []
    for path in files:
        try:
            img = np.asarray(imageio.imread(path))
        except Exception as exc:
            raise SceneError(path, f"cannot read mask PNG ({exc})") from None
        if img.ndim == 3:
            img = img[..., :3] if img.shape[2] >= 3 else img[..., :1]
            img = img.any(axis=2)
        if img.ndim != 2:
            raise SceneError(path, f"mask has unexpected shape {list(img.shape)}")
        expected = size if size is not None else (masks[0].shape if masks else None)
        if expected is not None and tuple(img.shape) != tuple(expected):
            raise SceneError(path, f"mask is {img.shape[0]}x{img.shape[1]} (HxW), expected "
                                   f"{expected[0]}x{expected[1]}")
        masks.append(img != 0)
    return np.stack(masks)
