"""Stage I, steps 1-2 (SPEC §3.2): which object tracks move, and the dense moving-part masks
prompted by them.

Frames: image pixels, OpenCV convention. Inputs come from the observations (tracks, human
masks, the object's rendered silhouette in frame 0); nothing here reads ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthoi.config import MaskConfig, Stage1Config
from arthoi.perception.masks import grow_masks
from arthoi.perception.tracks import Tracks


@dataclass
class TrackClasses:
    """Object tracks split by motion.

    Attributes:
        object_ids: [M] indices into the clip's tracks of those seeded on the object in frame 0
            (inside its silhouette, off the person), visible long enough to judge.
        dynamic: [M] bool, the track moves more than tau_f (the moving part's prompts P^d).
        displacement: [M] float32, largest image displacement (pixels) from the seeding
            position over the visible frames.
        threshold_px: tau_f in pixels.
    """

    object_ids: np.ndarray
    dynamic: np.ndarray
    displacement: np.ndarray
    threshold_px: float

    @property
    def dynamic_ids(self) -> np.ndarray:
        return self.object_ids[self.dynamic]

    @property
    def static_ids(self) -> np.ndarray:
        return self.object_ids[~self.dynamic]


def hide_behind_person(tracks: Tracks, human_masks: np.ndarray, margin_px: int) -> Tracks:
    """The tracks with ``visible`` cleared on the frames where a point lies on the person's
    mask, grown by ``margin_px`` (human_masks [T, H, W] bool; negative margin: unchanged).
    The person occludes the object there; a tracker window that holds the arm follows the arm
    and its positions are not the object's."""
    hm = np.asarray(human_masks, bool)
    if margin_px < 0 or not hm.any():
        return tracks
    hm = grow_masks(hm, margin_px)
    T, H, W = hm.shape
    c = np.clip(np.round(tracks.xy).astype(int), 0, [W - 1, H - 1])
    on_person = hm[np.arange(T)[:, None], c[..., 1], c[..., 0]]
    visible = tracks.visible & ~on_person
    conf = None if tracks.confidence is None else np.where(visible, tracks.confidence, 0.0)
    return Tracks(tracks.xy, visible, tracks.query_frame, conf, tracks.source)


def classify_tracks(tracks: Tracks, object_mask: np.ndarray, human_mask: np.ndarray | None,
                    config: Stage1Config = Stage1Config()) -> TrackClasses:
    """Split the tracks seeded in frame 0 on the object into dynamic and static (SPEC §3.2.1).

    Args:
        tracks: the clip's tracks, xy [T, N, 2], visible [T, N].
        object_mask: [H, W] bool, the object's silhouette in frame 0.
        human_mask: [H, W] bool, the person in frame 0 (tracks there are not the object's).
    """
    config.validate()
    H, W = object_mask.shape
    q = tracks.xy[0]
    c = np.clip(np.round(q).astype(int), 0, [W - 1, H - 1])
    on = (tracks.query_frame == 0) & tracks.visible[0] & object_mask[c[:, 1], c[:, 0]]
    if human_mask is not None:
        on &= ~human_mask[c[:, 1], c[:, 0]]
    on &= tracks.visible.sum(0) >= config.min_visible_frames
    ids = np.nonzero(on)[0]
    d = np.linalg.norm(tracks.xy[:, ids] - q[None, ids], axis=-1)
    disp = np.where(tracks.visible[:, ids], d, 0.0).max(0).astype(np.float32)
    thr = config.tau_f * float(np.hypot(H, W))
    return TrackClasses(ids, disp > thr, disp, thr)


def whole_object_moves(tracks: Tracks, classes: TrackClasses, object_mask: np.ndarray,
                       config: Stage1Config = Stage1Config()) -> bool:
    """Whether the whole object moves (a free rigid body): fewer than
    ``free_static_fraction`` of the object's tracks stay static, counting only those at least
    ``free_interior_px`` inside its frame-0 outline (object_mask [H, W] bool) when there are
    enough of them."""
    import cv2

    dist = cv2.distanceTransform(object_mask.astype(np.uint8), cv2.DIST_L2, 3)
    H, W = object_mask.shape
    c = np.clip(np.round(tracks.xy[0, classes.object_ids]).astype(int), 0, [W - 1, H - 1])
    inner = dist[c[:, 1], c[:, 0]] >= config.free_interior_px
    if inner.sum() < config.min_dynamic_tracks:
        inner[:] = True
    static = int((~classes.dynamic & inner).sum())
    return static < config.free_static_fraction * int(inner.sum())


def moved_frames(tracks: Tracks, classes: TrackClasses,
                 config: Stage1Config = Stage1Config()) -> np.ndarray:
    """[T] bool: frames where the dynamic tracks have travelled at least
    ``moving_state_frac`` of their largest displacement (the part has moved). A frame where
    none of them is seen keeps the last frame's state: the part hidden by the person while
    it moves has still moved."""
    ids = classes.dynamic_ids
    T = tracks.num_frames
    if len(ids) == 0:
        return np.zeros(T, bool)
    d = np.linalg.norm(tracks.xy[:, ids] - tracks.xy[0, ids][None], axis=-1)
    seen = tracks.visible[:, ids]
    some = seen.any(1)
    med = np.zeros(T)
    med[some] = np.nanmedian(np.where(seen, d, np.nan)[some], axis=1)
    ref = float(med.max())
    moved = med >= max(config.moving_state_frac * ref, 1e-6) * (ref > 0)
    held = np.maximum.accumulate(np.where(some, np.arange(T), 0))
    return moved[held]


def part_prompts(tracks: Tracks, classes: TrackClasses) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-frame prompts: positives = visible dynamic tracks, negatives = visible static tracks,
    each [P_t, 2] pixel (x, y) at frame t."""
    pos, neg = [], []
    for t in range(tracks.num_frames):
        dv = classes.dynamic_ids[tracks.visible[t, classes.dynamic_ids]]
        sv = classes.static_ids[tracks.visible[t, classes.static_ids]]
        pos.append(tracks.xy[t, dv].astype(np.float64))
        neg.append(tracks.xy[t, sv].astype(np.float64))
    return pos, neg


def part_regions(object_mask: np.ndarray, positives: list[np.ndarray], margin_px: int) -> np.ndarray:
    """[T, H, W] bool: where the moving part can be at frame t: the frame-0 silhouette joined
    with the convex hull of that frame's positive prompts, grown by ``margin_px`` (a door
    swinging open leaves the closed object's silhouette)."""
    import cv2

    H, W = object_mask.shape
    hulls = np.zeros((len(positives), H, W), np.uint8)
    for t, p in enumerate(positives):
        if len(p) >= 3:
            pts = cv2.convexHull(np.round(p).astype(np.int32).reshape(-1, 1, 2))
            cv2.fillConvexPoly(hulls[t], pts, 1)
    return grow_masks(hulls, margin_px) | object_mask


def part_masks(frames: np.ndarray, tracks: Tracks, classes: TrackClasses,
               object_mask: np.ndarray, human_masks: np.ndarray,
               config: MaskConfig = MaskConfig(), margin_px: int | None = None) -> np.ndarray:
    """Dense moving-part masks M^d(t) [T, H, W] bool from the tracks' prompts (SPEC §3.2.2),
    the person's pixels treated as occluders (the held part is often inside them)."""
    from arthoi.perception.masks import segment_tracks

    pos, _ = part_prompts(tracks, classes)
    H, W = object_mask.shape
    margin = margin_px if margin_px is not None else max(4, int(round(0.03 * max(H, W))))
    ids = classes.object_ids
    return segment_tracks(frames, tracks.xy[:, ids], tracks.visible[:, ids], classes.dynamic,
                          regions=part_regions(object_mask, pos, margin), config=config,
                          occluders=np.asarray(human_masks, bool))
