"""The observation step (SPEC §3.1): everything the two stages learn from the video.

:func:`observe` turns a loaded scene into :class:`Observations` — the object's rendered
silhouette in frame 0, long point tracks seeded on it, human masks, MediaPipe keypoints and
the initial human motion — each cached in the scene folder's ``priors/`` under a key of its
inputs and settings (see :mod:`arthoi.perception.cache`). It never reads ``gt/``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from arthoi.config import Config
from arthoi.perception.cache import cache_key, cached, file_digest, read_arrays, write_arrays
from arthoi.perception.keypoints import Keypoints
from arthoi.perception.tracks import Tracks
from arthoi.scene.format import Scene

log = logging.getLogger(__name__)


@dataclass
class Observations:
    """What the video shows, in the scene camera's pixels (OpenCV) and the world frame.

    Attributes:
        frames: [T, H, W, 3] uint8 RGB video.
        object_alpha: [H, W] float32, the object's Gaussians rendered in frame 0 (initial state).
        object_depth: [H, W] float32, their expected depth (metres; inf off the object).
        tracks: point tracks seeded on the object region in frame 0 (plus re-seeds).
        human_masks: [T, H, W] bool (all False without a person).
        keypoints: MediaPipe keypoints, None without a person.
        motion: the initial human motion (``InitialMotion``), None without a person.
        timings: seconds per piece (0 where it came from the cache).
    """

    frames: np.ndarray
    object_alpha: np.ndarray
    object_depth: np.ndarray
    tracks: Tracks
    human_masks: np.ndarray
    keypoints: Keypoints | None
    motion: object | None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def object_mask(self) -> np.ndarray:
        """[H, W] bool silhouette of the object in frame 0."""
        return self.object_alpha > 0.5


def _keypoints_arrays(k: Keypoints) -> dict[str, np.ndarray]:
    return dict(uv=k.uv, confidence=k.confidence, world=k.world, detected=k.detected,
                image_size=np.array(k.image_size))


def _keypoints_from(a: dict[str, np.ndarray]) -> Keypoints:
    return Keypoints(a["uv"], a["confidence"], a["world"], a["detected"].astype(bool),
                     tuple(int(v) for v in a["image_size"]))


def observe(scene: Scene, config: Config | None = None, use_cache: bool = True,
            body=None) -> Observations:
    """Compute (or load from ``priors/``) the scene's observations.

    Args:
        scene: a loaded scene folder.
        config: the run configuration (its ``tracks``, ``masks`` and ``body_fit`` sections).
        use_cache: read and write ``scene.root/priors``.
        body: the body model to fit (default: the one scene.json names, Anny).
    """
    from arthoi.perception.human_mask import human_masks as segment_humans
    from arthoi.perception.object_view import render_object
    from arthoi.perception.tracks import run_tracker
    from arthoi.scene.gaussians import read_gaussians_ply
    from arthoi.scene.video import read_video

    cfg = config or Config()
    timings: dict[str, float] = {}
    root = scene.root
    video_key = file_digest(scene.video)
    camera = dataclasses.asdict(scene.camera)

    def timed(name, fn):
        def run():
            t0 = time.perf_counter()
            out = fn()
            timings[name] = time.perf_counter() - t0
            return out
        timings.setdefault(name, 0.0)
        return run

    t0 = time.perf_counter()
    frames = read_video(scene.video)
    timings["read_video"] = time.perf_counter() - t0
    T, H, W = frames.shape[:3]

    def render():
        g = read_gaussians_ply(scene.object_gaussians)
        v = render_object(g, scene.camera)
        return {"alpha": v.alpha[0], "depth": v.depth[0]}

    obj = cached(root, "object_view", cache_key(file_digest(scene.object_gaussians), camera),
                 timed("object_view", render), write_arrays, read_arrays, use_cache)
    object_mask = obj["alpha"] > 0.5

    if scene.has_human:
        hm = cached(root, "human_masks", cache_key(video_key, cfg.masks),
                    timed("human_masks", lambda: {"masks": segment_humans(frames, cfg.masks)}),
                    write_arrays, read_arrays, use_cache)["masks"].astype(bool)
    else:
        hm = np.zeros((T, H, W), bool)

    # Seed on the object, off the person; re-seeds too (the arm sweeps over the object).
    region = object_mask[None] & ~hm
    occluders = hm if cfg.tracks.person_occludes and hm.any() else None
    tracks = cached(root, "tracks", cache_key(video_key, cfg.tracks, region, occluders),
                    timed("tracks", lambda: run_tracker(frames, cfg.tracks, mask=region,
                                                        occluders=occluders)),
                    lambda r, p: r.save(p), Tracks.load, use_cache)

    keypoints = motion = None
    if scene.has_human:
        from arthoi.perception.body_fit import InitialMotion, fit_initial_motion
        from arthoi.perception.keypoints import detect_keypoints

        keypoints = cached(root, "keypoints", cache_key(video_key),
                           timed("keypoints", lambda: _keypoints_arrays(detect_keypoints(frames))),
                           write_arrays, read_arrays, use_cache)
        keypoints = _keypoints_from(keypoints)
        if body is None:
            from arthoi.body import load_body_model

            body = load_body_model(scene.human.get("model", "anny"))
        floor = (np.asarray(scene.floor_normal, float), float(scene.floor_offset))
        motion = cached(root, "initial_motion",
                        cache_key(video_key, cfg.body_fit, camera, floor, body.name),
                        timed("initial_motion", lambda: fit_initial_motion(
                            keypoints, scene.camera, body, floor, cfg.body_fit)),
                        lambda r, p: r.save(p), InitialMotion.load, use_cache)
    log.info("observations: %s", ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return Observations(frames, obj["alpha"], obj["depth"], tracks, hm, keypoints, motion,
                        timings)
