"""Long point tracks over a whole clip (SPEC §3.1): the weight-free default tracker and an
importer for precomputed CoTracker output.

Convention: pixel coordinates of the input frames, x right and y down, the centre of pixel
(row i, col j) at (x=j, y=i) (OpenCV). Frames are [T, H, W, 3] uint8 RGB.

The default tracker (:func:`track_points`) works per frame step t-1 -> t:

1. *Predict* with pyramidal Lucas–Kanade from the track's position at t-1 and check it
   forward–backward; a step whose FB error exceeds ``fb_threshold_px`` loses the track.
2. *Refine* the prediction by aligning the track's template (its appearance on the frame it
   was seeded on) to frame t with an affine, photometrically normalised inverse-compositional
   Lucas–Kanade. Every frame is aligned to the same template, so errors do not accumulate
   along the chain (no drift), and the affine warp follows a surface that turns or
   foreshortens (a door swinging open); it starts from the warp of the frame before with
   that step's change repeated (``affine_velocity``). The alignment is robust: pixels of
   the window whose residual is an outlier (another surface beside an edge, a finger at its
   side) are left out of each step and of the NCC (``robust_sigmas``), and so are the
   pixels of known occluders (the person's mask, when given). Once the warp has stretched
   past ``reanchor_stretch``, the template is re-taken where the track verifiably is.
3. *Verify*: the normalised cross-correlation (NCC) of the aligned template must reach
   ``ncc_min``, that of its centre ``centre_ncc_min`` (a flat occluder over the point barely
   lowers the whole-window NCC), the warp may not jump, and at least
   ``coherence_min_agree`` neighbour tracks must agree with the position (a track that slid
   onto the hand moves unlike its surface). A point on a known occluder, or whose window
   is mostly covered by one (``min_unoccluded``), is occluded. Otherwise the point is
   occluded, or lost.
4. *Re-acquire* lost tracks: their position is predicted from the visible neighbour tracks
   (each carries the offset to it with its own affine warp) and, separately, carried along
   the dense DIS optical flow; the warped template is refined from the first and searched
   for around both, and a match above ``reacquire_ncc_min`` is refined and verified as in
   2-3. A point covered by the arm for a few frames comes back when it reappears.
5. On grid runs, grid cells of the tracked region left without a visible track are *re-seeded*
   every ``reseed_every`` frames; those tracks are followed forward and backward in time.
6. *Bridge* the tracks lost at the end of the clip (``bridge_lost``): a fresh template where
   each is predicted a few frames after its loss is followed backward; where it meets the
   lost track at a point that had already moved, the lost track continues with that
   template to the end (in rounds: a bridged track lost again is bridged again; the last
   round seeds from the end of the clip).

Tracks seeded on a later frame (explicit queries or re-seeds) run forward to the end of the clip
and backward to frame 0 with the same steps. Where a track is not visible its ``xy`` holds the
prediction (an estimate, not a measurement).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arthoi.config import TrackConfig
from arthoi.errors import ArthoiError, SceneError, ShapeError
from arthoi.io import write_npz

_TRACK_KEYS = ("tracks", "pred_tracks")
_VISIBILITY_KEYS = ("visibility", "pred_visibility")


@dataclass
class Tracks:
    """Point tracks over a clip of T frames.

    Attributes:
        xy: [T, N, 2] float32 pixel coordinates (x, y) in the video frame (OpenCV convention);
            where a track is not visible, an estimate of where the point is.
        visible: [T, N] bool, the point is seen (not occluded, inside the image).
        query_frame: [N] int64, the frame each track was seeded on.
        confidence: [T, N] float32 in [0, 1]: the NCC of the point's appearance against its
            query-frame appearance (default tracker) or CoTracker's visibility probability;
            0 where not visible.
        source: "opencv" or "cotracker".
    """

    xy: np.ndarray
    visible: np.ndarray
    query_frame: np.ndarray
    confidence: np.ndarray | None = None
    source: str = "opencv"

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, np.float32)
        if self.xy.ndim != 3 or self.xy.shape[2] != 2:
            raise ShapeError("Tracks.xy", "[T, N, 2]", self.xy.shape)
        T, N = self.xy.shape[:2]
        self.visible = np.asarray(self.visible, bool)
        if self.visible.shape != (T, N):
            raise ShapeError("Tracks.visible", f"[{T}, {N}]", self.visible.shape)
        self.query_frame = np.asarray(self.query_frame, np.int64)
        if self.query_frame.shape != (N,):
            raise ShapeError("Tracks.query_frame", f"[{N}]", self.query_frame.shape)
        if N and not (0 <= self.query_frame.min() and self.query_frame.max() < T):
            raise ArthoiError(f"Tracks.query_frame must lie in [0, {T}), got "
                              f"[{self.query_frame.min()}, {self.query_frame.max()}]")
        if self.confidence is None:
            self.confidence = self.visible.astype(np.float32)
        self.confidence = np.asarray(self.confidence, np.float32)
        if self.confidence.shape != (T, N):
            raise ShapeError("Tracks.confidence", f"[{T}, {N}]", self.confidence.shape)

    @property
    def num_frames(self) -> int:
        return self.xy.shape[0]

    def __len__(self) -> int:
        """Number of tracks N."""
        return self.xy.shape[1]

    @property
    def queries(self) -> np.ndarray:
        """[N, 3] float32 (t, x, y): each track's query frame and its position there."""
        n = np.arange(len(self))
        return np.concatenate([self.query_frame[:, None].astype(np.float32),
                               self.xy[self.query_frame, n]], axis=1)

    def subset(self, index: np.ndarray) -> Tracks:
        """The tracks selected by ``index`` ([N] bool mask or integer indices)."""
        index = np.asarray(index)
        return Tracks(self.xy[:, index], self.visible[:, index], self.query_frame[index],
                      self.confidence[:, index], self.source)

    def save(self, path: str | Path) -> None:
        """Write the tracks to a .npz file (plain arrays; atomic)."""
        write_npz(path, xy=self.xy, visible=self.visible, query_frame=self.query_frame,
                  confidence=self.confidence, source=np.array(self.source))

    @classmethod
    def load(cls, path: str | Path) -> Tracks:
        """Read tracks written by :meth:`save`. Raises SceneError naming the file."""
        path = Path(path)
        data = _load_npz(path)
        missing = [k for k in ("xy", "visible", "query_frame") if k not in data]
        if missing:
            raise SceneError(path, f"not a tracks file: missing {missing}")
        try:
            return cls(data["xy"], data["visible"], data["query_frame"], data.get("confidence"),
                       str(data["source"]) if "source" in data else "opencv")
        except ArthoiError as exc:
            raise SceneError(path, str(exc)) from None


# --------------------------------------------------------------------------------------------
# CoTracker importer


def load_cotracker(path: str | Path, num_frames: int | None = None,
                   visibility_threshold: float = 0.5) -> Tracks:
    """Import precomputed CoTracker output.

    Accepted files:
      * ``.npz`` with ``tracks`` or ``pred_tracks`` [T, N, 2] (or [1, T, N, 2]) and
        ``visibility`` or ``pred_visibility`` [T, N] (or [1, T, N], [T, N, 1]); optional
        ``queries`` [N, 3] (t, x, y) as given to CoTracker;
      * ``.npy`` holding one plain [T, N, 3] (or [1, T, N, 3]) array of x, y, visibility
        (pickled objects, such as a dict saved with ``np.save``, are refused);
      * ``.pt``/``.pth`` holding a dict with the ``.npz`` keys, or a (tracks, visibility) pair,
        read with ``torch.load(weights_only=True)`` (no code is executed).

    Visibility may be bool, probabilities in [0, 1] or logits; probabilities above
    ``visibility_threshold`` count as visible. Coordinates must be in the video's pixel frame
    (CoTracker's predictor returns them so). Without ``queries`` a track's query frame is its
    first visible frame.

    Args:
        path: the file.
        num_frames: the clip's frame count, checked when given.
        visibility_threshold: probability above which a point is visible.

    Raises:
        SceneError: naming the file, for a missing file, unknown keys, wrong shapes or NaNs.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(path, "CoTracker file not found")
    suffix = path.suffix.lower()
    queries = None
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise SceneError(path, f"not a plain array ({exc}); save tracks and visibility as "
                                   "one [T, N, 3] array or use .npz") from None
        arr = _squeeze_batch(path, np.asarray(arr, np.float64), 4, "[T, N, 3]")
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise SceneError(path, f"expected a [T, N, 3] array of x, y, visibility, "
                                   f"got shape {list(arr.shape)}")
        xy, vis = arr[..., :2], arr[..., 2]
    elif suffix == ".npz":
        data = _load_npz(path)
        xy, vis = _pick(path, data, _TRACK_KEYS), _pick(path, data, _VISIBILITY_KEYS)
        queries = data.get("queries")
    elif suffix in (".pt", ".pth"):
        xy, vis, queries = _load_torch_tracks(path)
    else:
        raise SceneError(path, "unknown CoTracker file type (expected .npz, .npy or .pt)")

    xy = _squeeze_batch(path, np.asarray(xy, np.float64), 4, "[T, N, 2]")
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise SceneError(path, f"tracks must have shape [T, N, 2], got {list(xy.shape)}")
    vis = np.asarray(vis)
    # CoTracker writes [1, T, N] (or [1, T, N, 1]); accept any layout that is [T, N] up to
    # unit dimensions.
    if [d for d in vis.shape if d != 1] == [d for d in xy.shape[:2] if d != 1]:
        vis = vis.reshape(xy.shape[:2])
    if vis.shape != xy.shape[:2]:
        raise SceneError(path, f"visibility must have shape {list(xy.shape[:2])} to match the "
                               f"tracks, got {list(vis.shape)}")
    if not np.isfinite(xy).all():
        raise SceneError(path, "tracks contain NaN or infinite coordinates")
    prob = _visibility_probability(path, vis)
    T, N = vis.shape
    if num_frames is not None and T != num_frames:
        raise SceneError(path, f"has {T} frames but the video has {num_frames}")
    visible = prob > visibility_threshold

    if queries is not None:
        q = _squeeze_batch(path, np.asarray(queries, np.float64), 3, "[N, 3]")
        if q.shape != (N, 3) or not np.isfinite(q).all():
            raise SceneError(path, f"queries must be a finite [{N}, 3] array of (t, x, y), "
                                   f"got shape {list(q.shape)}")
        query_frame = np.clip(np.round(q[:, 0]), 0, T - 1).astype(np.int64)
    else:
        query_frame = np.where(visible.any(0), visible.argmax(0), 0)
    return Tracks(xy, visible, query_frame, np.where(visible, prob, 0.0), "cotracker")


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise SceneError(path, "file not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except ValueError as exc:
        raise SceneError(path, f"cannot read as plain .npz arrays ({exc})") from None
    except OSError as exc:
        raise SceneError(path, f"not a .npz file ({exc})") from None


def _pick(path: Path, data: dict, keys: tuple[str, ...]):
    for k in keys:
        if k in data:
            return data[k]
    raise SceneError(path, f"no {' or '.join(repr(k) for k in keys)} entry "
                           f"(found {sorted(data)})")


def _load_torch_tracks(path: Path):
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, ... for bad files
        raise SceneError(path, f"cannot load with torch.load(weights_only=True) "
                               f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    queries = None
    if isinstance(obj, dict):
        xy, vis = _pick(path, obj, _TRACK_KEYS), _pick(path, obj, _VISIBILITY_KEYS)
        queries = obj.get("queries")
    elif isinstance(obj, (tuple, list)) and len(obj) == 2:
        xy, vis = obj
    else:
        raise SceneError(path, f"expected a dict with 'pred_tracks'/'pred_visibility' or a "
                               f"(tracks, visibility) pair, got {type(obj).__name__}")

    def to_numpy(x, name):
        if isinstance(x, torch.Tensor):
            return x.detach().cpu().numpy() if x.dtype == torch.bool else \
                x.detach().cpu().double().numpy()
        raise SceneError(path, f"{name} is a {type(x).__name__}, not a tensor")

    return (to_numpy(xy, "tracks"), to_numpy(vis, "visibility"),
            None if queries is None else to_numpy(queries, "queries"))


def _squeeze_batch(path: Path, arr: np.ndarray, batched_ndim: int, shape: str) -> np.ndarray:
    if arr.ndim == batched_ndim:
        if arr.shape[0] != 1:
            raise SceneError(path, f"holds a batch of {arr.shape[0]} videos; expected one "
                                   f"({shape} or [1, ...])")
        return arr[0]
    return arr


def _visibility_probability(path: Path, vis: np.ndarray) -> np.ndarray:
    if vis.dtype == bool:
        return vis.astype(np.float32)
    v = vis.astype(np.float64)
    if not np.isfinite(v).all():
        raise SceneError(path, "visibility contains NaN or infinite values")
    if v.size and (v.min() < 0 or v.max() > 1):  # logits
        return (1.0 / (1.0 + np.exp(-np.clip(v, -60, 60)))).astype(np.float32)
    return v.astype(np.float32)


# --------------------------------------------------------------------------------------------
# The default tracker


def run_tracker(frames: np.ndarray, config: TrackConfig, mask: np.ndarray | None = None,
                occluders: np.ndarray | None = None) -> Tracks:
    """Tracks for a clip with the configured backend: the default tracker on a grid (restricted
    to ``mask``, aware of ``occluders``), or the CoTracker file ``config.cotracker_path``
    checked against the clip."""
    config.validate()
    if config.backend == "cotracker":
        return load_cotracker(config.cotracker_path, num_frames=len(frames))
    return track_points(frames, mask=mask, config=config, occluders=occluders)


def track_points(frames: np.ndarray, queries: np.ndarray | None = None,
                 grid_step: int | None = None, mask: np.ndarray | None = None,
                 config: TrackConfig | None = None,
                 occluders: np.ndarray | None = None) -> Tracks:
    """Track points through a whole clip (weight-free, OpenCV; see the module docstring).

    Args:
        frames: [T, H, W, 3] uint8 RGB.
        queries: [N, 3] (t, x, y): frame index and pixel position of each point to track. When
            None, points are seeded on frame 0 on a grid of ``grid_step`` pixels (inside
            ``mask``), flat patches skipped, and lost regions re-seeded later.
        grid_step: grid spacing in pixels (default ``config.grid_step``).
        mask: where grid seeds may go: [H, W] bool on frame 0 (re-seeds use the same image
            region), or [T, H, W] bool per frame (re-seeds on frame t use ``mask[t]``; pass
            the object region minus the person to keep re-seeds off the arm). Ignored with
            explicit queries.
        config: tracker settings (default ``TrackConfig()``).
        occluders: [T, H, W] bool, pixels of each frame known to be covered by something in
            front of the tracked surfaces (the person's mask); grown by
            ``config.occluder_margin_px``, they are left out of every template comparison,
            and a point on them is not visible.

    Returns:
        Tracks with xy [T, N, 2], visible [T, N], query_frame [N], confidence [T, N].
    """
    cfg = config or TrackConfig()
    cfg.validate()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
        raise ShapeError("frames", "[T, H, W, 3] uint8", frames.shape)
    T, H, W = frames.shape[:3]
    masks = _frame_masks(mask, T, H, W) if queries is None else None
    step = int(grid_step or cfg.grid_step)
    if step < 1:
        raise ShapeError("grid_step", ">= 1", (step,))
    if occluders is not None:
        occluders = np.asarray(occluders, bool)
        if occluders.shape != (T, H, W):
            raise ShapeError("occluders", f"[{T}, {H}, {W}] bool", occluders.shape)
    images = _Images.from_frames(frames, cfg, occluders)
    tracker = _Tracker(images, cfg)

    if queries is None:
        seeds = _grid_points(H, W, step, cfg.template_radius, masks[0])
        tracker.add(np.concatenate([np.zeros((len(seeds), 1)), seeds], 1), min_texture=True)
        tracker.run(tracker.new_ids)
        if cfg.reseed_every:
            grid = _grid_points(H, W, step, cfg.template_radius, None)
            for t in range(cfg.reseed_every, T, cfg.reseed_every):
                holes = tracker.holes(t, grid, masks[t], step)
                if len(holes):
                    tracker.add(np.concatenate([np.full((len(holes), 1), t), holes], 1),
                                min_texture=True)
                    tracker.run(tracker.new_ids)
    else:
        q = np.asarray(queries, np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ShapeError("queries", "[N, 3] (t, x, y)", q.shape)
        if not np.isfinite(q).all() or (q[:, 0] != np.round(q[:, 0])).any() \
                or (q[:, 0] < 0).any() or (q[:, 0] >= T).any():
            raise ShapeError("queries", f"[N, 3] with integer t in [0, {T}) and finite x, y",
                             q.shape)
        tracker.add(q, min_texture=False)
        tracker.run(tracker.new_ids)
    if cfg.bridge_lost:
        tracker.bridge()
    return tracker.result()


def _frame_masks(mask, T: int, H: int, W: int) -> list[np.ndarray | None]:
    if mask is None:
        return [None] * T
    m = np.asarray(mask, bool)
    if m.shape == (H, W):
        return [m] * T
    if m.shape == (T, H, W):
        return list(m)
    raise ShapeError("mask", f"[{H}, {W}] or [{T}, {H}, {W}]", m.shape)


def _grid_points(H: int, W: int, step: int, margin: int, mask: np.ndarray | None) -> np.ndarray:
    """[M, 2] (x, y) integer grid positions at least ``margin`` px inside the image."""
    ys, xs = np.mgrid[margin:H - margin:step, margin:W - margin:step]
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    if mask is not None:
        pts = pts[mask[pts[:, 1], pts[:, 0]]]
    return pts.astype(np.float64)


# Log intensity scaled to keep the slope of grey levels at mid-grey (128): texture and
# thresholds keep their units there, and a multiplicative shadow becomes additive.
_LOG_OFFSET = 16.0
_LOG_GAIN = 128.0 + _LOG_OFFSET


@dataclass
class _Images:
    gray: np.ndarray
    """[T, H, W] uint8, for the pyramidal LK and the dense flow: grey levels, or with
    ``shading_invariant`` the log image's band-pass around 128."""
    smooth: np.ndarray
    """[T, H, W] float32 blurred grey levels (or log intensity), for templates and
    refinement."""
    shading_invariant: bool = False
    """Whether patches are compared with a planar shading term removed."""
    occluder: np.ndarray | None = None
    """[T, H, W] float32, 1 on known occluders (grown), 0 elsewhere; None: none known."""

    @classmethod
    def from_frames(cls, frames: np.ndarray, cfg: TrackConfig,
                    occluders: np.ndarray | None = None) -> _Images:
        import cv2

        from arthoi.perception.masks import grow_masks

        gray = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
        level = gray.astype(np.float32)
        if cfg.shading_invariant:
            level = (_LOG_GAIN * np.log(level + _LOG_OFFSET)).astype(np.float32)
            shade = np.stack([cv2.GaussianBlur(g, (0, 0), cfg.shading_sigma) for g in level])
            gray = np.clip(np.round(128.0 + level - shade), 0, 255).astype(np.uint8)
        sigma = cfg.smooth_sigma
        smooth = np.stack([cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g
                           for g in level])
        occ = None
        if occluders is not None and occluders.any():
            occ = grow_masks(occluders, cfg.occluder_margin_px).astype(np.float32)
        return cls(gray, smooth, cfg.shading_invariant, occ)

    def unoccluded(self, t: int, pts: np.ndarray) -> np.ndarray:
        """[...] bool: points pts [..., 2] (x, y) of frame t off the known occluders."""
        if self.occluder is None:
            return np.ones(pts.shape[:-1], bool)
        return _sample(self.occluder[t], pts) < 0.5


def _sample(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of img [H, W] float32 at pts [..., 2] (x, y); borders replicated."""
    import cv2

    shape = pts.shape[:-1]
    flat = pts.reshape(-1, 2).astype(np.float32)
    if flat.shape[0] == 0:
        return np.zeros(shape, np.float32)
    # cv2.remap maps must stay below 32767 rows/cols: lay the samples out as rows of 1024.
    width = 1024
    rows = -(-flat.shape[0] // width)
    padded = np.zeros((rows * width, 2), np.float32)
    padded[: flat.shape[0]] = flat
    maps = padded.reshape(rows, width, 2)
    out = np.concatenate([cv2.remap(img, maps[i:i + 16384, :, 0], maps[i:i + 16384, :, 1],
                                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                          for i in range(0, rows, 16384)])
    return out.reshape(-1)[: flat.shape[0]].reshape(shape)


def _normalise(patch: np.ndarray, w: np.ndarray,
               residual: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Zero-mean, unit-variance patches [n, P] under weights w [P] (sum 1); returns (patch, std).
    With ``residual`` [P, P] (:func:`_shading_residual`) the patch's weighted least-squares
    shading term is removed instead of its mean."""
    w = w.astype(patch.dtype, copy=False)
    if residual is None:
        centred = patch - (patch @ w)[:, None]
    else:
        centred = patch @ residual.T.astype(patch.dtype, copy=False)
    std = np.sqrt(np.square(centred) @ w) + 1e-6
    return centred / std[:, None], std


def _shading_basis(offsets: np.ndarray, planar: bool) -> np.ndarray:
    """[k, P] what a comparison ignores over template offsets [P, 2]: a constant, or with
    ``planar`` a plane a + b x + c y."""
    B = np.ones((1, len(offsets)))
    if planar:
        B = np.concatenate([B, offsets.T / max(float(np.abs(offsets).max()), 1.0)])
    return B


def _normalise_rows(patch: np.ndarray, w: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Patches [n, P] less their least-squares fit by ``basis`` [k, P] and scaled to unit
    variance, each under its own weights w [n, P] (>= 0): :func:`_normalise` over the pixels
    a row counts."""
    BW = basis[None] * w[:, None]                                          # [n, k, P]
    G = BW @ basis.T + 1e-9 * np.eye(len(basis))                           # [n, k, k]
    coef = np.linalg.solve(G, (BW @ patch[:, :, None].astype(np.float64)))[..., 0]
    centred = patch - coef @ basis
    wn = w / np.maximum(w.sum(1, keepdims=True), 1e-12)
    std = np.sqrt((np.square(centred) * wn).sum(1)) + 1e-6
    return centred / std[:, None]


def _shading_residual(offsets: np.ndarray, w: np.ndarray, planar: bool) -> np.ndarray:
    """[P, P] matrix R: R p is patch p [P] less its weighted (w [P]) least-squares fit by a
    constant, or with ``planar`` by a plane a + b x + c y over the template offsets [P, 2]."""
    B = _shading_basis(offsets, planar)
    BW = B * w
    return np.eye(len(w)) - B.T @ np.linalg.solve(BW @ B.T, BW)


def _ncc_map(region: np.ndarray, templ: np.ndarray, planar: bool) -> np.ndarray:
    """Normalised cross-correlation of templ [k, k] at every position of region [R, R]
    ([R-k+1, R-k+1]; NaN where the region is flat), comparing the two after removing their
    mean (``cv2.TM_CCOEFF_NORMED``) or, with ``planar``, their least-squares plane."""
    import cv2

    if not planar:
        return cv2.matchTemplate(region, templ, cv2.TM_CCOEFF_NORMED)
    k = templ.shape[0]
    ramp = np.arange(k, dtype=np.float32) - (k - 1) / 2
    basis = [np.ones((k, k), np.float32), np.tile(ramp, (k, 1)), np.tile(ramp[:, None], (1, k))]
    t = templ.astype(np.float32)
    # The basis is orthogonal on a square window: each term's coefficient is its own projection.
    for b in basis:
        t = t - b * float((t * b).sum() / (b * b).sum())
    num = cv2.matchTemplate(region, t, cv2.TM_CCORR)
    energy = cv2.matchTemplate(np.square(region), basis[0], cv2.TM_CCORR)
    for b in basis:
        energy -= np.square(cv2.matchTemplate(region, b, cv2.TM_CCORR)) / float((b * b).sum())
    denom = np.sqrt(np.maximum(energy, 0.0) * float((t * t).sum()))
    with np.errstate(all="ignore"):
        return np.where(denom > 1e-3, num / denom, np.nan)


_TEMPLATE_FIELDS = ("patch", "sd", "hinv", "hinv_shift", "prior", "scale", "texture",
                    "support")


@dataclass
class _Templates:
    """Per-track appearance on its template frame, ready for inverse-compositional alignment
    (everything that depends only on the template is computed once, here)."""

    offsets: np.ndarray
    """[P, 2] (x, y) template offsets in template-frame pixels, a (2r+1)² square."""
    weights: np.ndarray
    """[P] Gaussian window, sums to 1."""
    damping: float
    shape_prior: float
    residual: np.ndarray
    """[P, P] what of a patch is compared (:func:`_shading_residual`)."""
    basis: np.ndarray
    """[k, P] what of a patch is ignored (:func:`_shading_basis`)."""
    patch: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    """[N, P] normalised template."""
    sd: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 0), np.float32))
    """[N, 6, P] window-weighted steepest-descent images of the affine warp (the four shape
    columns scaled by 1/r so that all six parameters are in pixels)."""
    hinv: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 6)))
    """[N, 6, 6] inverse of the damped Gauss–Newton Hessian with the shape prior."""
    hinv_shift: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    """[N, 2, 2] the same for translation-only steps."""
    prior: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """[N] weight of the shape prior."""
    scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """[N] the Hessian's scale (trace / 6) that damping and shape prior are relative to."""
    texture: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """[N] RMS grey-level gradient in the patch's weakest direction (grey levels / px)."""
    support: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    """[N, P] bool, the template's pixels off the known occluders on its frame (what of it
    is the tracked surface)."""

    @classmethod
    def empty(cls, radius: int, damping: float, shape_prior: float,
              planar: bool) -> _Templates:
        oy, ox = np.mgrid[-radius:radius + 1, -radius:radius + 1]
        offsets = np.stack([ox.ravel(), oy.ravel()], 1).astype(np.float64)
        w = np.exp(-(offsets ** 2).sum(1) / (2 * (0.55 * radius) ** 2))
        w = w / w.sum()
        return cls(offsets, w, damping, shape_prior, _shading_residual(offsets, w, planar),
                   _shading_basis(offsets, planar))

    def centre_weights(self, radius: int) -> np.ndarray:
        """[P] uniform weights (sum 1) on the template's central (2·radius+1)² pixels."""
        w = (np.abs(self.offsets) <= radius).all(1).astype(np.float64)
        return w / w.sum()

    def build(self, img: np.ndarray, xy: np.ndarray,
              support: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Template arrays (``_TEMPLATE_FIELDS``) for points xy [n, 2] of img [H, W];
        ``support`` [n, P] bool: its pixels off the occluders (default all)."""
        r = int(self.offsets[:, 0].max())
        n = len(xy)
        ey, ex = np.mgrid[-r - 1:r + 2, -r - 1:r + 2]
        ext = _sample(img, xy[:, None, None, :] + np.stack([ex, ey], -1)[None])
        inner = ext[:, 1:-1, 1:-1].reshape(n, -1)
        gx = 0.5 * (ext[:, 1:-1, 2:] - ext[:, 1:-1, :-2]).reshape(n, -1)
        gy = 0.5 * (ext[:, 2:, 1:-1] - ext[:, :-2, 1:-1]).reshape(n, -1)
        w = self.weights
        sxx, syy, sxy = (gx * gx) @ w, (gy * gy) @ w, (gx * gy) @ w
        lam_min = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
        patch, std = _normalise(inner, w, self.residual)
        gx, gy = gx / std[:, None], gy / std[:, None]
        ux, uy = self.offsets[:, 0] / r, self.offsets[:, 1] / r
        sd = np.stack([gx * ux, gx * uy, gy * ux, gy * uy, gx, gy], 1)  # [n, 6, P]
        # Project out what the comparison ignores (Baker & Matthews' linear appearance).
        sd = sd @ self.residual.T
        H = np.einsum("p,nip,njp->nij", w, sd, sd, dtype=np.float64)
        # Levenberg damping relative to the Hessian's scale (flat directions stay put) and the
        # shape prior on the four affine terms.
        scale = np.maximum(np.trace(H, axis1=1, axis2=2) / 6, 1e-6)  # > 0 for flat patches
        prior = self.shape_prior * scale
        H = H + (self.damping * scale)[:, None, None] * np.eye(6) \
            + prior[:, None, None] * np.diag([1.0, 1, 1, 1, 0, 0])
        if support is None:
            support = np.ones((n, len(w)), bool)
        return dict(patch=patch.astype(np.float32), sd=(sd * w).astype(np.float32),
                    hinv=np.linalg.inv(H), hinv_shift=_inv2(H[:, 4:, 4:]), prior=prior,
                    scale=scale, texture=np.sqrt(np.maximum(lam_min, 0.0)), support=support)

    def replace(self, ids: np.ndarray, parts: dict[str, np.ndarray]) -> None:
        for name in _TEMPLATE_FIELDS:
            getattr(self, name)[ids] = parts[name]

    def keep(self, n: int) -> None:
        """Drop every template after the first ``n``."""
        for name in _TEMPLATE_FIELDS:
            setattr(self, name, getattr(self, name)[:n])

    def extend(self, parts: dict[str, np.ndarray]) -> None:
        for name in _TEMPLATE_FIELDS:
            old = getattr(self, name)
            if name == "patch":
                old = old.reshape(-1, len(self.offsets))
            elif name == "sd":
                old = old.reshape(-1, 6, len(self.offsets))
            elif name == "support":
                old = old.reshape(-1, len(self.offsets))
            setattr(self, name, np.concatenate([old, parts[name]]))


class _Tracker:
    """State of one :func:`track_points` call: all tracks so far and their per-frame results."""

    def __init__(self, images: _Images, cfg: TrackConfig):
        self.images, self.cfg = images, cfg
        T, H, W = images.gray.shape
        self.T, self.H, self.W = T, H, W
        self.templates = _Templates.empty(cfg.template_radius, cfg.refine_damping,
                                          cfg.refine_shape_prior, images.shading_invariant)
        self.query = np.zeros((0, 3))
        self.xy = np.zeros((T, 0, 2))
        self.visible = np.zeros((T, 0), bool)
        self.conf = np.zeros((T, 0), np.float32)
        self.affine = np.zeros((T, 0, 2, 2))
        """[T, N, 2, 2] affine warp from each track's query-frame template to frame t."""
        # The template a track is aligned to: its appearance on its anchor frame (the query
        # frame until the surface has turned too far from it), and the affine G from
        # query-frame offsets to anchor-frame offsets.
        self.anchor = np.zeros(0, np.int64)
        self.anchor_xy = np.zeros((0, 2))
        self.anchor_G = np.zeros((0, 2, 2))
        self.new_ids = np.zeros(0, np.int64)
        self.new_from = np.zeros(0, np.int64)
        """Indices into the last :meth:`add`'s queries of the tracks it kept (``new_ids``)."""
        self.flow_xy = np.zeros((0, 2))
        """[N, 2] each lost track's position carried along the dense flow since it was lost."""
        self._dis = None
        self._flows: dict[tuple[int, int], np.ndarray] = {}

    # -- bookkeeping ---------------------------------------------------------------------------

    def add(self, queries: np.ndarray, min_texture: bool) -> None:
        """Append tracks for queries [n, 3] (t, x, y); with ``min_texture`` flat ones are
        dropped. Their ids are left in ``new_ids``."""
        built, keep = [], []
        self.new_from = np.zeros(0, np.int64)
        for t in np.unique(queries[:, 0]).astype(int):
            sel = np.flatnonzero(queries[:, 0] == t)
            parts = self._build(t, queries[sel, 1:])
            ok = parts["texture"] >= self.cfg.min_texture if min_texture \
                else np.ones(len(sel), bool)
            built.append({k: v[ok] for k, v in parts.items()})
            keep.append(sel[ok])
        if not built:
            self.new_ids = np.zeros(0, np.int64)
            return
        self.new_from = np.concatenate(keep)
        q = queries[self.new_from]
        self.templates.extend({k: np.concatenate([b[k] for b in built]) for k in built[0]})
        n0, n = len(self.query), len(q)
        self.query = np.concatenate([self.query, q])
        self.xy = np.concatenate([self.xy, np.zeros((self.T, n, 2))], 1)
        self.visible = np.concatenate([self.visible, np.zeros((self.T, n), bool)], 1)
        self.conf = np.concatenate([self.conf, np.zeros((self.T, n), np.float32)], 1)
        self.affine = np.concatenate([self.affine, np.tile(np.eye(2), (self.T, n, 1, 1))], 1)
        self.anchor = np.concatenate([self.anchor, q[:, 0].astype(np.int64)])
        self.anchor_xy = np.concatenate([self.anchor_xy, q[:, 1:]])
        self.anchor_G = np.concatenate([self.anchor_G, np.tile(np.eye(2), (n, 1, 1))])
        self.flow_xy = np.concatenate([self.flow_xy, q[:, 1:]])
        self.new_ids = np.arange(n0, n0 + n)

    def result(self) -> Tracks:
        return Tracks(self.xy.astype(np.float32), self.visible, self.query[:, 0].astype(np.int64),
                      self.conf, "opencv")

    def holes(self, t: int, grid: np.ndarray, region: np.ndarray | None, step: int) -> np.ndarray:
        """Grid points [M, 2] on frame t inside ``region`` with no visible track within
        ``step`` px."""
        from scipy.spatial import cKDTree

        if region is not None:
            grid = grid[region[grid[:, 1].astype(int), grid[:, 0].astype(int)]]
        vis = self.xy[t, self.visible[t]]
        if len(vis) == 0 or len(grid) == 0:
            return grid
        dist, _ = cKDTree(vis).query(grid, k=1)
        return grid[dist > step]

    def bridge(self) -> None:
        """Verify lost tracks again from a template taken where they are predicted (step 6).

        A surface that turns far (a door opening) stops matching the template a track was
        last verified with, and its prediction, carried by the neighbours, is never verified
        again. Each track lost at the end of the clip gets a fresh template where it is
        predicted a few frames after it was last verified (``bridge_gap``), followed backward
        with the usual steps to a few frames before that. Where that backward track meets
        the lost one (both verified, within ``bridge_px`` on the ``bridge_frames`` of their
        common frames nearest the loss), at a point that had by then moved at least
        ``bridge_motion_px`` from where it started, they are the same point: verified from
        each side of the gap, and the motion rules out another surface that lay there while
        both stood still (a drawer's front and the body beside it before it slides). The lost
        track then takes the backward track's positions after their last common frame, and
        continues with the fresh template to the end of the clip; lost again, it is bridged
        again in the next round. A backward track that keeps a steady offset from the lost
        one (the prediction was a few pixels off) has followed a neighbouring point of the
        same surface: the offset, carried to the seed's frame by its warp, places a second
        seed, judged the same way. A track that does not meet is tried again with the gap
        doubled (an arm may cover the point for a while); the last round tries every track
        still lost from the end of the clip. The backward tracks themselves are dropped.
        """
        cfg = self.cfg
        n, end = len(self.query), self.T - 1
        # Per track: failed tries since the loss it was last tried for, and the loss last
        # tried from the end of the clip (the last chance for that loss).
        tries = np.zeros(n, np.int64)
        tried_for = np.full(n, -1)
        tried_end = np.full(n, -1)
        for r in range(cfg.bridge_rounds):
            lost = np.flatnonzero((self.query[:n, 0] < end) & ~self.visible[end, :n]
                                  & self.visible[:, :n].any(0))
            last = np.array([np.flatnonzero(self.visible[:, k])[-1] for k in lost], np.int64)
            keep = tried_end[lost] != last
            lost, last = lost[keep], last[keep]
            if len(lost) == 0:
                break
            tries[lost] = np.where(tried_for[lost] == last, tries[lost] + 1, 0)
            tried_for[lost] = last
            gap = cfg.bridge_gap * 2 ** np.minimum(tries[lost], 16)
            start = np.full(len(lost), end) if r == cfg.bridge_rounds - 1 \
                else np.minimum(last + gap, end)
            tried_end[lost[start == end]] = last[start == end]
            self._bridge_from(lost, last, start)
        self.query, self.xy, self.visible = self.query[:n], self.xy[:, :n], self.visible[:, :n]
        self.conf, self.affine = self.conf[:, :n], self.affine[:, :n]
        for name in ("anchor", "anchor_xy", "anchor_G", "flow_xy"):
            setattr(self, name, getattr(self, name)[:n])
        self.templates.keep(n)

    def _bridge_from(self, lost: np.ndarray, last: np.ndarray, start: np.ndarray) -> None:
        """One round of :meth:`bridge`: seed lost tracks ``lost`` (last verified on frames
        ``last``) at their predictions on frames ``start``, follow the seeds back and link
        those that meet; the linked tracks are followed on to the end of the clip."""
        cfg = self.cfg
        seeds = self.xy[start, lost]
        links: list[tuple[int, int, int]] = []  # (lost track, backward track, last common frame)
        for _ in range(2):
            inside = self._inside(seeds)
            lost, last, start, seeds = lost[inside], last[inside], start[inside], seeds[inside]
            if len(lost) == 0:
                break
            self.add(np.concatenate([start[:, None], seeds], 1), min_texture=True)
            back = self.new_ids
            lost, last, start = lost[self.new_from], last[self.new_from], start[self.new_from]
            # Followed back only as far as the meeting needs (a few frames before each lost
            # track was last verified), in groups of tracks that need about as far: a track
            # on the person would otherwise be searched for on every frame.
            reach = np.maximum(last - 2 * cfg.bridge_frames - 2, 0) // 8 * 8
            for lo in np.unique(reach):
                sel = back[reach == lo]
                self._sweep(sel, list(range(int(start[reach == lo].max()), int(lo) - 1, -1)))
            retry, again, at, before = [], [], [], []
            for k, b, s, lk in zip(lost, back, start, last):
                common = np.flatnonzero(self.visible[:s + 1, k] & self.visible[:s + 1, b])
                common = common[-cfg.bridge_frames:]
                if len(common) < cfg.bridge_frames or np.linalg.norm(
                        self.xy[common[-1], k] - self.query[k, 1:]) < cfg.bridge_motion_px:
                    continue
                d = self.xy[common, k] - self.xy[common, b]
                if (np.linalg.norm(d, axis=1) <= cfg.bridge_px).all():
                    links.append((int(k), int(b), int(common[-1])))
                elif np.ptp(d, axis=0).max() <= cfg.bridge_px \
                        and np.linalg.norm(d[-1]) <= cfg.template_radius:
                    retry.append(k)
                    at.append(s)
                    before.append(lk)
                    again.append(self.xy[s, b] + _inv2(self.affine[common[-1], b][None])[0]
                                 @ d[-1])
            lost, start = np.asarray(retry, np.int64), np.asarray(at, np.int64)
            last = np.asarray(before, np.int64)
            seeds = np.asarray(again).reshape(-1, 2)
        if not links:
            return
        k, b, c = (np.array(v, np.int64) for v in zip(*links))
        # Continued forward from its seed frame with the fresh template.
        s = self.query[b, 0].astype(np.int64)
        on = s < self.T - 1
        if on.any():
            self._sweep(b[on], list(range(int(s[on].min()), self.T)))
        for kk, bb, cc in zip(k, b, c):
            after = slice(cc + 1, self.T)
            for arr in (self.xy, self.visible, self.conf, self.affine):
                arr[after, kk] = arr[after, bb]

    # -- sweeps --------------------------------------------------------------------------------

    def run(self, ids: np.ndarray) -> None:
        """Track ``ids`` forward from their query frames to the end, then backward to frame 0."""
        if len(ids) == 0:
            return
        qf = self.query[ids, 0].astype(int)
        self._sweep(ids, list(range(qf.min(), self.T)))
        back = ids[qf > 0]
        if len(back):
            self._sweep(back, list(range(int(qf.max()), -1, -1)))

    def _sweep(self, ids: np.ndarray, order: list[int]) -> None:
        """Follow tracks ``ids`` over frames ``order`` (consecutive, either direction); each
        track starts at its query frame."""
        qf = self.query[ids, 0].astype(int)
        rank = {t: i for i, t in enumerate(order)}
        start = np.array([rank[t] for t in qf])
        last_good = qf.copy()  # frame where each track was last seen
        self._set_anchor(ids[self.anchor[ids] != qf], qf[self.anchor[ids] != qf])
        for i, t in enumerate(order):
            new = ids[start == i]
            self.xy[t, new] = self.flow_xy[new] = self.query[new, 1:]
            self.visible[t, new] = True
            self.conf[t, new] = 1.0
            self.affine[t, new] = np.eye(2)
            if i == 0:
                continue
            tp = order[i - 1]
            active = start < i
            act = ids[active]
            seen = self.visible[tp, act]
            self._step_visible(act[seen], tp, t)
            lost = act[~self.visible[t, act]]
            if len(lost):
                lg = last_good[active][~self.visible[t, act]]
                self._step_lost(lost, lg, tp, t)
            last_good[active] = np.where(self.visible[t, act], t, last_good[active])

    def _build(self, t: int, xy: np.ndarray) -> dict[str, np.ndarray]:
        """Templates of points xy [n, 2] on frame t, their occluded pixels marked."""
        support = self.images.unoccluded(t, xy[:, None] + self.templates.offsets[None])
        return self.templates.build(self.images.smooth[t], xy, support)

    def _set_anchor(self, ids: np.ndarray, frames: np.ndarray) -> None:
        """Make frame ``frames[k]`` the template frame of track ``ids[k]``."""
        for t in np.unique(frames):
            sel = ids[frames == t]
            xy = self.xy[t, sel]
            self.templates.replace(sel, self._build(t, xy))
            self.anchor[sel] = t
            self.anchor_xy[sel] = xy
            self.anchor_G[sel] = self.affine[t, sel]

    def _step_visible(self, ids: np.ndarray, tp: int, t: int) -> None:
        """Frame-to-frame LK with FB check, then refinement against the query template."""
        import cv2

        if len(ids) == 0:
            return
        cfg = self.cfg
        p0 = self.xy[tp, ids].astype(np.float32).reshape(-1, 1, 2)
        lk = dict(winSize=(cfg.lk_window, cfg.lk_window), maxLevel=cfg.lk_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        g0, g1 = self.images.gray[tp], self.images.gray[t]
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, **lk)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **lk)
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.fb_threshold_px)
        ok &= self._inside(p1.reshape(-1, 2))
        ids = ids[ok]
        self._refine_and_accept(ids, t, p1.reshape(-1, 2)[ok].astype(np.float64),
                                self._predict_affine(ids, tp, t))

    def _predict_affine(self, ids: np.ndarray, tp: int, t: int) -> np.ndarray:
        """Affine warps [n, 2, 2] of tracks ``ids`` (visible at tp) predicted at t: the last
        step's change of warp repeated, A(tp) A(tpp)^-1 A(tp) with tpp one step before tp,
        where the track was seen there and ``affine_velocity`` is on (a door turning fast
        changes its image shape by a similar amount every frame), else A(tp)."""
        A = self.affine[tp, ids].copy()
        tpp = 2 * tp - t
        if not self.cfg.affine_velocity or not 0 <= tpp < self.T or len(ids) == 0:
            return A
        seen = self.visible[tpp, ids]
        D = A[seen] @ _inv2(self.affine[tpp, ids[seen]])
        # A step of change larger than the refinement may make is not a trend.
        calm = np.linalg.norm(D - np.eye(2), ord=2, axis=(1, 2)) <= self.cfg.max_shape_change
        k = np.flatnonzero(seen)[calm]
        A[k] = D[calm] @ A[k]
        return A

    def _flow(self, tp: int, t: int) -> np.ndarray:
        """[2, H, W] float32 dense DIS optical flow (x, y) from frame tp to frame t."""
        import cv2

        # Cached as float16 (re-seeding sweeps reuse it; predictions need no more precision).
        if (tp, t) not in self._flows:
            if self._dis is None:
                self._dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
            flow = self._dis.calc(self.images.gray[tp], self.images.gray[t], None)
            self._flows[(tp, t)] = np.moveaxis(flow, -1, 0).astype(np.float16)
        return self._flows[(tp, t)].astype(np.float32)

    def _step_lost(self, ids: np.ndarray, last_good: np.ndarray, tp: int, t: int) -> None:
        """Predict lost tracks and try to re-acquire them.

        Two hypotheses: the neighbours' votes (right for a point hidden by the arm while its
        surface is tracked around it), and the track's estimate carried along the dense flow
        since it was lost (right when its whole neighbourhood is hidden or flat, or when the
        nearest tracks belong to another part, as around a small drawer front).
        """
        cfg = self.cfg
        prev = self.flow_xy[ids]
        flow = self._flow(tp, t)
        by_flow = prev + np.stack([_sample(flow[c], prev) for c in range(2)], -1)
        self.flow_xy[ids] = by_flow
        by_votes, A, voted = self._predict_from_neighbours(ids, last_good, t)
        pred = np.where(voted[:, None], by_votes, by_flow)
        self.xy[t, ids] = pred
        self.affine[t, ids] = A
        # The votes are usually within a pixel: refine from them first, and search only for
        # the tracks that do not recover (a free search prefers look-alikes further along
        # one-dimensional texture such as wood grain).
        inside = self._inside(pred)
        self._refine_and_accept(ids[inside], t, pred[inside], A[inside])
        if not cfg.reacquire:
            return
        # The flow's error grows while a track is lost: search wider the longer it has been.
        wide = np.minimum(cfg.search_radius_px + np.ceil(cfg.search_growth_px *
                                                         np.abs(t - last_good)),
                          cfg.search_radius_max_px).astype(int)
        best = np.zeros_like(pred)
        score = np.full(len(ids), -np.inf)
        for centre, radius, use in ((by_votes, np.full(len(ids), cfg.search_radius_px), voted),
                                    (by_flow, wide, np.ones(len(ids), bool))):
            k = np.flatnonzero(use & ~self.visible[t, ids] & self._inside(centre))
            if len(k) == 0:
                continue
            cand, sc = self._search(ids[k], centre[k], A[k], t, radius[k])
            better = sc > score[k]
            best[k[better]], score[k[better]] = cand[better], sc[better]
        hit = score >= cfg.reacquire_ncc_min
        self._refine_and_accept(ids[hit], t, best[hit], A[hit])

    def _inside(self, xy: np.ndarray) -> np.ndarray:
        return (xy[:, 0] >= 0) & (xy[:, 0] <= self.W - 1) & (xy[:, 1] >= 0) & \
            (xy[:, 1] <= self.H - 1)

    def _neighbour_votes(self, ids: np.ndarray, t: int) -> tuple[np.ndarray, ...]:
        """Where each track's neighbours say it is at frame t.

        Neighbours are the nearest tracks (``neighbours``, within ``neighbour_radius_px`` on the
        query frame) seeded on the same frame and visible at t; neighbour j places track k at
        x_j(t) + A_j(t) (x_k(q) - x_j(q)), its own affine warp carrying the offset between them.

        Returns:
            votes [n, K, 2], their affines [n, K, 2, 2] and valid [n, K] bool.
        """
        from scipy.spatial import cKDTree

        K = self.cfg.neighbours
        votes = np.zeros((len(ids), K, 2))
        affines = np.tile(np.eye(2), (len(ids), K, 1, 1))
        valid = np.zeros((len(ids), K), bool)
        qf = self.query[ids, 0]
        for q in np.unique(qf):
            sel = np.flatnonzero(qf == q)
            nb = np.flatnonzero((self.query[:, 0] == q) & self.visible[t])
            if len(nb) == 0:
                continue
            kk = min(K + 1, len(nb))  # +1: a visible track finds itself first
            dist, j = cKDTree(self.query[nb, 1:]).query(
                self.query[ids[sel], 1:], k=kk, distance_upper_bound=self.cfg.neighbour_radius_px)
            dist, j = dist.reshape(len(sel), kk), j.reshape(len(sel), kk)
            ok = np.isfinite(dist)
            j = nb[np.where(ok, j, 0)]
            ok &= j != ids[sel][:, None]
            # Keep the K nearest valid ones (the track itself, if present, is dropped).
            order = np.argsort(~ok, axis=1, kind="stable")[:, :K]
            j, ok = np.take_along_axis(j, order, 1), np.take_along_axis(ok, order, 1)
            offset = self.query[ids[sel], 1:][:, None] - self.query[j, 1:]
            A = self.affine[t, j]
            m = j.shape[1]
            votes[sel, :m] = self.xy[t, j] + (A @ offset[..., None])[..., 0]
            affines[sel, :m] = A
            valid[sel, :m] = ok
        return votes, affines, valid

    def _predict_from_neighbours(self, ids, last_good, t):
        """Position [n, 2] and affine [n, 2, 2] of tracks at t: the median of their neighbours'
        votes (where they were last seen, when no neighbour is visible); and [n] bool, whether
        neighbours voted."""
        pred = self.xy[last_good, ids].copy()
        A = self.affine[last_good, ids].copy()
        votes, affines, valid = self._neighbour_votes(ids, t)
        has = valid.any(1)
        if has.any():
            v = np.where(valid[has, :, None], votes[has], np.nan)
            a = np.where(valid[has, :, None, None], affines[has], np.nan)
            pred[has] = np.nanmedian(v, axis=1)
            A[has] = np.nanmedian(a, axis=1)
        return pred, A, has

    def _search(self, ids, pred, A, t, radius):
        """NCC template search within radius [n] px of pred [n, 2], the nearest of similar
        matches preferred: (best position [n, 2], its NCC [n])."""
        r = self.cfg.template_radius
        n = len(ids)
        # The template as it should look in frame t: sample the anchor frame at
        # a + A^-1 y for y on frame t's pixel grid (A: anchor to frame t).
        oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
        y = np.stack([ox, oy], -1).reshape(-1, 2).astype(np.float64)
        Ainv = _inv2(A @ _inv2(self.anchor_G[ids]))
        templ = np.zeros((n, 2 * r + 1, 2 * r + 1), np.float32)
        af = self.anchor[ids]
        for a in np.unique(af):
            sel = np.flatnonzero(af == a)
            pts = self.anchor_xy[ids[sel]][:, None] + y @ Ainv[sel].transpose(0, 2, 1)
            templ[sel] = _sample(self.images.smooth[a], pts).reshape(-1, 2 * r + 1, 2 * r + 1)
        centre = np.round(pred)
        best = np.zeros((n, 2))
        score = np.full(n, -1.0)
        for S in np.unique(radius):
            sel = np.flatnonzero(radius == S)
            R = r + S
            gy, gx = np.mgrid[-R:R + 1, -R:R + 1]
            region = _sample(self.images.smooth[t],
                             centre[sel, None, None] + np.stack([gx, gy], -1)[None])
            sy, sx = np.mgrid[-S:S + 1, -S:S + 1]
            frac = (pred[sel] - centre[sel])[:, :, None, None]
            penalty = self.cfg.search_prior * ((sx - frac[:, 0]) ** 2 + (sy - frac[:, 1]) ** 2) \
                / S ** 2
            res = np.stack([_ncc_map(region[i], templ[k], self.images.shading_invariant)
                            for i, k in enumerate(sel)]).reshape(len(sel), -1)
            res = np.nan_to_num(res, nan=-1.0)  # a flat region has no defined NCC
            j = np.argmax(res - penalty.reshape(len(sel), -1), axis=1)
            score[sel] = res[np.arange(len(sel)), j]
            best[sel] = centre[sel] + np.stack([j % (2 * S + 1), j // (2 * S + 1)], 1) - S
        return best, score

    def _refine_and_accept(self, ids: np.ndarray, t: int, xy0: np.ndarray, A0: np.ndarray):
        """Align the templates of ``ids`` to frame t from (xy0, A0); record the tracks that
        pass the checks (module docstring, step 3) as visible."""
        if len(ids) == 0:
            return
        cfg = self.cfg
        G = self.anchor_G[ids]
        A_start = A0 @ _inv2(G)

        occ = None if self.images.occluder is None else self.images.occluder[t]
        xy, A, ncc, centre, seen = _align(self.images.smooth[t], self.templates, ids, xy0,
                                          A_start, cfg.refine_iterations, cfg.centre_radius,
                                          cfg.robust_sigmas, cfg.robust_floor, occ)
        sv = np.linalg.svd(A, compute_uv=False)
        stretch = np.maximum(sv[:, 0], 1.0 / np.maximum(sv[:, 1], 1e-9))
        # A surface turns gradually; a warp that jumps has bent the template to fit whatever
        # part of it is still visible.
        change = np.linalg.norm(A @ _inv2(A_start) - np.eye(2), ord=2, axis=(1, 2))
        ok = (ncc >= cfg.ncc_min) & (centre >= cfg.centre_ncc_min) & self._inside(xy) \
            & (stretch <= cfg.max_affine_stretch) & (change <= cfg.max_shape_change) \
            & (np.linalg.norm(xy - xy0, axis=1) <= cfg.max_refine_shift_px) \
            & (seen >= cfg.min_unoccluded) & self.images.unoccluded(t, xy)
        self.xy[t, ids[ok]] = xy[ok]
        self.affine[t, ids[ok]] = A[ok] @ G[ok]
        self.visible[t, ids[ok]] = True
        # Coherence: a point of a surface moves like its neighbours; one that agrees with too
        # few of them has slid onto something else (the hand, the background at an edge).
        votes, _, valid = self._neighbour_votes(ids[ok], t)
        agree = (np.linalg.norm(votes - xy[ok][:, None], axis=2) < cfg.coherence_px) & valid
        bad = (valid.sum(1) >= cfg.coherence_min_agree) & \
            (agree.sum(1) < cfg.coherence_min_agree)
        self.visible[t, ids[ok][bad]] = False
        ok[np.flatnonzero(ok)[bad]] = False
        self.conf[t, ids[ok]] = np.clip(ncc[ok], 0.0, 1.0)
        self.flow_xy[ids[ok]] = xy[ok]
        # A surface that has turned far from its template is matched better by a fresh one
        # taken where the track now verifiably is (one small error, instead of a growing one).
        renew = ok & (stretch > cfg.reanchor_stretch) & (ncc >= cfg.reanchor_ncc_min)
        self._set_anchor(ids[renew], np.full(renew.sum(), t))


def _inliers(err: np.ndarray, sigmas: float, floor: float,
             among: np.ndarray | None = None) -> np.ndarray:
    """[n, P] bool: pixels whose residual |err| (normalised patches [n, P]) is within
    ``sigmas`` robust standard deviations (1.4826 · median |err| of the row) or ``floor``;
    with ``among`` [n, P] bool the median is over those pixels only."""
    a = np.abs(err)
    if among is None:
        med = np.median(a, axis=1, keepdims=True)
    else:
        srt = np.sort(np.where(among, a, np.inf), axis=1)
        m = np.maximum(among.sum(1), 1)
        lo, hi = (m - 1) // 2, m // 2
        rows = np.arange(len(a))
        med = (0.5 * (srt[rows, lo] + srt[rows, hi]))[:, None]
        med = np.where(np.isfinite(med), med, 0.0)
    return a <= np.maximum(sigmas * 1.4826 * med, floor)


def _weighted_ncc(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """NCC [n] of the rows of a and b [n, P] under per-row weights w [n, P] (>= 0)."""
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-12)
    a = a - (a * w).sum(1, keepdims=True)
    b = b - (b * w).sum(1, keepdims=True)
    return (a * b * w).sum(1) / np.sqrt((a * a * w).sum(1) * (b * b * w).sum(1) + 1e-12)


def _align(img: np.ndarray, tpl: _Templates, ids: np.ndarray, xy0: np.ndarray, A0: np.ndarray,
           iterations: int, centre_radius: int, robust_sigmas: float = 0.0,
           robust_floor: float = 0.5, occluder: np.ndarray | None = None,
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-compositional affine Lucas–Kanade of templates ``ids`` onto img [H, W].

    The warp maps a template offset u (query-frame pixels) to c + A u in img. Patches are
    compared after zero-mean / unit-variance normalisation, which absorbs the gain and bias
    of shading changes. The linear part is held near its start A0 by the templates' quadratic
    shape prior: with one-dimensional texture (wood grain) the data alone leave the warp free
    to wander along the grain.
    With ``robust_sigmas`` > 0 every step and the final NCC count only the pixels whose
    residual is within that many robust standard deviations (or ``robust_floor``, in units of
    the normalised patch): the part of the window that holds another surface (the background
    beside a door's edge, a finger over the point's neighbourhood) no longer pulls the warp or
    sinks the NCC of the surface that is there (iteratively reweighted least squares with
    0/1 weights). The pixels on ``occluder`` [H, W] (float, 1 on an occluder) where the
    warp puts them, and those off the template's ``support``, never count.
    Returns (c [n, 2], A [n, 2, 2], ncc [n], centre [n], seen [n]): the NCC over the whole
    (Gaussian-weighted) template, the NCC over its central (2·centre_radius+1)² pixels
    scaled down by any loss of contrast there relative to the template, and the window's
    weight that counted, i.e. off the occluders (1: all of it).
    """
    u, w = tpl.offsets, tpl.weights
    r = u[:, 0].max()
    patch, sd_w, prior = tpl.patch[ids], tpl.sd[ids], tpl.prior[ids][:, None]
    Hinv, Hinv_t = tpl.hinv[ids], tpl.hinv_shift[ids]
    support = tpl.support[ids]
    masked = occluder is not None or not support.all()
    robust = robust_sigmas > 0
    if robust or masked:
        sd = (sd_w / w[None, None]).astype(np.float64)
        regular = (tpl.damping * tpl.scale[ids])[:, None, None] * np.eye(6) \
            + prior[:, :, None] * np.diag([1.0, 1, 1, 1, 0, 0])
    A0inv = _inv2(A0.astype(np.float64))
    c, A = xy0.astype(np.float64).copy(), A0.astype(np.float64).copy()
    # A few translation-only steps first (the start is within a pixel or two, the shape of
    # the warp is already close): the affine terms join once the patch overlaps its match.
    n_shift = max(1, iterations // 3)

    def unoccluded(pts):
        return support if occluder is None else support & (_sample(occluder, pts) < 0.5)

    def counted(err, keep):
        return keep & _inliers(err, robust_sigmas, robust_floor, keep) if robust else keep

    def compare(pts):
        """(current patch, template, unoccluded pixels), normalised over those pixels."""
        sample = _sample(img, pts)
        if not masked:
            return _normalise(sample, w, tpl.residual)[0], patch, support
        vis = unoccluded(pts)
        return (_normalise_rows(sample, w * vis, tpl.basis),
                _normalise_rows(patch, w * vis, tpl.basis), vis)

    for it in range(iterations):
        pts = c[:, None] + u @ A.transpose(0, 2, 1)
        cur, ref, vis = compare(pts)
        err = cur - ref
        if robust or masked:
            # The Hessian of the counted pixels only (the precomputed one holds all of them).
            sd_in = sd_w * counted(err, vis)[:, None, :]
            b = (sd_in @ err[:, :, None])[..., 0].astype(np.float64)
            H = np.einsum("nip,njp->nij", sd_in.astype(np.float64), sd) + regular
            if it < n_shift:
                Hinv_t = _inv2(H[:, 4:, 4:])
            else:
                Hinv = np.linalg.inv(H)
        else:
            b = (sd_w @ err[:, :, None])[..., 0].astype(np.float64)
        if it < n_shift:
            d = np.zeros((len(c), 6))
            d[:, 4:] = (Hinv_t @ b[:, 4:, None])[..., 0]
        else:
            dev = r * (A0inv @ A - np.eye(2)).reshape(-1, 4)  # in the units of d[:, :4]
            b[:, :4] += prior * dev
            d = (Hinv @ b[:, :, None])[..., 0]
        # Gauss–Newton steps are only trusted locally: at most 1 px and 10 % shape per step.
        d[:, :4] = np.clip(d[:, :4] / r, -0.1, 0.1)
        d[:, 4:] = np.clip(d[:, 4:], -1.0, 1.0)
        A = A @ _inv2(np.eye(2) + d[:, :4].reshape(-1, 2, 2))
        c = c - (A @ d[:, 4:, None])[..., 0]
        if it >= n_shift and np.abs(d).max() < 1e-3:
            break
    cur, ref, vis = compare(c[:, None] + u @ A.transpose(0, 2, 1))
    seen = vis @ w
    if robust or masked:
        ncc = _weighted_ncc(cur, ref, w[None] * counted(cur - ref, vis))
    else:
        ncc = (cur * patch) @ w
    # The whole-window NCC ignores a flat occluder over part of the window (it adds no
    # variance); the point's own neighbourhood must still look like the template.
    # Its contrast must survive too: normalising a nearly flat patch would otherwise amplify
    # whatever faint structure leaks into it. (The template is stored normalised, so its own
    # centre contrast is measured in units of its whole-window std, and so is the image's.)
    wc = tpl.centre_weights(centre_radius)
    cur_c, std_c = _normalise(cur, wc)
    tpl_c, tpl_std_c = _normalise(ref, wc)
    centre = (cur_c * tpl_c) @ wc * np.minimum(1.0, std_c / tpl_std_c)
    return c, A, ncc, centre, seen


def _inv2(M: np.ndarray) -> np.ndarray:
    """Inverse of a batch of 2x2 matrices [n, 2, 2] (closed form)."""
    a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
    det = a * d - b * c
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    return np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[:, None, None]
