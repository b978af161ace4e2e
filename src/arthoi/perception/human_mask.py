"""Per-frame human masks M^h(t) (SPEC §3.1) from MediaPipe 0.10.21's bundled models.

Two weight-free sources, both inside the mediapipe wheel (nothing is downloaded):
- "pose": ``mp.solutions.pose`` with ``enable_segmentation=True``. It segments inside the
  tracked person's region of interest at the landmark model's resolution, so its boundary
  is the sharper of the two, and it returns nothing when no person is detected.
- "selfie": ``mp.solutions.selfie_segmentation`` (general model) on the whole frame.
"both" averages the two soft masks. The result is thresholded, components much smaller than
the largest are dropped and holes are filled. Precomputed masks import with
:func:`load_human_masks` (any folder of per-frame PNGs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arthoi.config import MaskConfig
from arthoi.errors import ArthoiError, ShapeError
from arthoi.perception.masks import load_mask_folder


def _frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[3] != 3:
        raise ShapeError("frames", "[T, H, W, 3]", frames.shape)
    if frames.dtype != np.uint8:
        raise ArthoiError(f"frames must be uint8 RGB, got dtype {frames.dtype}")
    return frames


def pose_soft_masks(frames: np.ndarray, min_confidence: float = 0.5) -> np.ndarray:
    """MediaPipe Pose segmentation [T, H, W] float32 in [0, 1] of frames [T, H, W, 3] uint8
    RGB, run as a video (tracking and temporal smoothing on); zeros where nobody is found."""
    import mediapipe as mp

    frames = _frames(frames)
    out = np.zeros(frames.shape[:3], np.float32)
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1,
                                enable_segmentation=True, smooth_segmentation=True,
                                min_detection_confidence=min_confidence,
                                min_tracking_confidence=min_confidence) as pose:
        for t, frame in enumerate(frames):
            res = pose.process(np.ascontiguousarray(frame))
            if res.segmentation_mask is not None:
                out[t] = res.segmentation_mask
    return out


def selfie_soft_masks(frames: np.ndarray) -> np.ndarray:
    """MediaPipe selfie segmentation (general model) [T, H, W] float32 in [0, 1]."""
    import mediapipe as mp

    frames = _frames(frames)
    out = np.zeros(frames.shape[:3], np.float32)
    with mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0) as seg:
        for t, frame in enumerate(frames):
            res = seg.process(np.ascontiguousarray(frame))
            if res.segmentation_mask is not None:
                out[t] = res.segmentation_mask
    return out


def clean_human_mask(mask: np.ndarray, min_area: float = 0.1) -> np.ndarray:
    """Drop the 8-connected components of ``mask`` [H, W] bool smaller than ``min_area`` times
    the largest one (stray blobs), and fill enclosed holes."""
    from scipy import ndimage

    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros_like(mask, bool)
    areas = np.bincount(labels.ravel())[1:]
    keep = np.flatnonzero(areas >= min_area * areas.max()) + 1
    return ndimage.binary_fill_holes(np.isin(labels, keep))


def human_masks(frames: np.ndarray, config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Human mask of every frame.

    Args:
        frames: [T, H, W, 3] uint8 RGB video.
        config: ``human_backend`` ("pose", "selfie", "both" or "folder"), the threshold of the
            soft masks and the cleaning (``human_min_area``).

    Returns:
        [T, H, W] bool, true on the person. All false on frames where no person is found.
    """
    frames = _frames(frames)
    T, H, W = frames.shape[:3]
    backend = config.human_backend
    if backend == "folder":
        return load_human_masks(config.human_mask_folder, num_frames=T, size=(H, W))
    if backend == "pose":
        soft = pose_soft_masks(frames, config.human_min_confidence)
    elif backend == "selfie":
        soft = selfie_soft_masks(frames)
    elif backend == "both":
        soft = 0.5 * (pose_soft_masks(frames, config.human_min_confidence)
                      + selfie_soft_masks(frames))
    else:
        raise ArthoiError(f"masks.human_backend must be 'pose', 'selfie', 'both' or 'folder', "
                          f"got {backend!r}")
    return np.stack([clean_human_mask(s >= config.human_threshold, config.human_min_area)
                     for s in soft]) if T else np.zeros((0, H, W), bool)


def load_human_masks(folder: str | Path | None, num_frames: int | None = None,
                     size: tuple[int, int] | None = None) -> np.ndarray:
    """Import precomputed human masks (a folder of per-frame PNGs, see
    :func:`arthoi.perception.masks.load_mask_folder`) as [T, H, W] bool."""
    if folder is None:
        raise ArthoiError("masks.human_backend 'folder' needs masks.human_mask_folder")
    return load_mask_folder(folder, num_frames=num_frames, size=size)
