"""Every tunable number of the project, in one place (documented dataclasses).

Stages take their section of :class:`Config`; a run folder records the config it used as JSON.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from arthoi.errors import ArthoiError


@dataclass
class GenerateConfig:
    """The procedural video prior (``arthoi generate``)."""

    frames: int = 48
    """Number of video frames (32-96 recommended; tests use fewer)."""
    size: int = 256
    """Image width and height in pixels (256-512 recommended)."""
    fps: int = 24
    """Frame rate (24-30)."""
    object_gaussians: int = 30000
    """Gaussians sampled on the object's surface."""
    ik_iterations: int = 150
    """Gradient steps of the whole-clip inverse kinematics."""
    max_attempts: int = 2
    """Attempts (with a smaller joint range each time); the best one is kept."""
    max_reach_m: float = 0.52
    """Farthest shoulder-to-handle distance the script asks of a 1.7 m person (arm plus lean;
    scaled by stature). Joint ranges the person cannot follow with planted feet shrink."""
    strict: bool = False
    """Fail instead of writing a scene whose motion misses the contact/penetration tolerances
    (the scene's gt/meta.json records the measured quality either way)."""
    num_threads: int = 1
    """torch CPU threads while generating. Fixed, so a scene is the same on every machine
    (thread counts change float sums in the body-model IK, and so the motion and the chosen
    camera); one thread is also the fastest for these small tensors."""
    max_body_speed_m_s: float = 1.5
    """Fastest a body joint may move (m/s; the inverse kinematics pays for more): a person
    bending to look into a fridge moves the head at about 1 m/s."""
    max_hand_speed_m_s: float = 3.0
    """Fastest a forearm, hand or finger joint may move (m/s; a quick reach peaks near 2)."""
    contact_tolerance_m: float = 0.02
    """Largest distance from the holding hand to the handle on a contact frame (accepted)."""
    penetration_tolerance_m: float = 0.01
    """Deepest body vertex inside the object that the generator accepts."""
    video_crf: int = 12
    """x264 constant rate factor of video.mp4 (lower = closer to lossless)."""

    def validate(self) -> None:
        if not 8 <= self.frames <= 300:
            raise ArthoiError(f"frames must be between 8 and 300, got {self.frames}")
        if not 64 <= self.size <= 1024:
            raise ArthoiError(f"size must be between 64 and 1024 pixels, got {self.size}")
        if not 10 <= self.fps <= 60:
            raise ArthoiError(f"fps must be between 10 and 60, got {self.fps}")
        if self.object_gaussians < 1000:
            raise ArthoiError("object_gaussians must be at least 1000")
        if not (self.max_body_speed_m_s > 0 and self.max_hand_speed_m_s > 0):
            raise ArthoiError("max_body_speed_m_s and max_hand_speed_m_s must be > 0")


@dataclass
class TrackConfig:
    """Long point tracks (``arthoi.perception.tracks``)."""

    backend: str = "opencv"
    """"opencv" (weight-free default) or "cotracker" (import precomputed output)."""
    cotracker_path: str | None = None
    """Precomputed CoTracker output (.npz/.npy/.pt) used when ``backend`` is "cotracker"."""
    grid_step: int = 4
    """Pixels between grid seeds when no queries are given (a 256² frame holds 3600 grid
    points; an object covering a sixth of it gets ~600)."""
    min_texture: float = 0.3
    """Grid seeds whose template's RMS grey-level gradient in its weakest direction (grey
    levels per pixel, after ``smooth_sigma``) is below this are dropped: flat patches cannot
    be followed or verified."""
    smooth_sigma: float = 1.0
    """Gaussian blur (px) of the grey images before template refinement (stable gradients)."""
    shading_invariant: bool = True
    """Match templates in log intensity with a planar shading term removed from every patch,
    and predict with Lucas–Kanade on the log image's band-pass: a soft shadow (the person's,
    moving over the object) multiplies the image by a smooth factor, which becomes an additive
    plane in log intensity. Off: grey levels with gain and bias only."""
    shading_sigma: float = 4.0
    """Gaussian (px) whose blur of the log image is subtracted for the Lucas–Kanade and dense
    flow predictors when ``shading_invariant`` (the shading they ignore)."""
    lk_window: int = 15
    """Side (px, odd) of the frame-to-frame pyramidal Lucas–Kanade window."""
    lk_levels: int = 3
    """Pyramid levels of the frame-to-frame Lucas–Kanade (motion up to ~2^levels · window/2)."""
    fb_threshold_px: float = 1.0
    """Largest forward–backward error of a frame-to-frame step; beyond it the track is lost
    (occlusion or a tracking failure) until re-acquired."""
    template_radius: int = 5
    """Half side (px) of the appearance template (from the seeding frame, re-taken as the
    surface turns) every step is refined against."""
    refine_iterations: int = 8
    """Gauss–Newton iterations of the affine template refinement per frame."""
    refine_damping: float = 1e-2
    """Levenberg damping of the refinement, relative to the Hessian's trace (stabilises flat or
    one-dimensional texture)."""
    refine_shape_prior: float = 0.1
    """Weight (relative to the Hessian's scale) holding the template's affine shape near its
    prediction from the previous frame or the neighbours: one-dimensional texture (wood grain)
    leaves it otherwise free to wander."""
    max_refine_shift_px: float = 2.0
    """Largest move of the refinement away from its starting point; more means it locked on to
    something else, and the frame is rejected."""
    ncc_min: float = 0.85
    """Smallest normalised cross-correlation between the warped template and the frame for the
    point to count as visible (below: occluded, e.g. by the arm)."""
    robust_sigmas: float = 3.0
    """Refinement and NCC count only the window's pixels whose residual is within this many
    robust standard deviations (1.4826 · median absolute residual) of the template: pixels of
    another surface (the background beside an edge, a finger at the window's side) are
    ignored rather than pulling the warp off the point or sinking its NCC. 0: all pixels
    (plain least squares)."""
    robust_floor: float = 0.5
    """Residual (in units of the normalised patch's standard deviation) below which a pixel
    always counts: a near-perfect match keeps its whole window."""
    person_occludes: bool = False
    """Give the person's masks to the tracker as known occluders (``occluder_margin_px``,
    ``min_unoccluded``). Off by default: with the ground-truth masks it lifts precision
    (0.927 -> 0.935 on the standard suite) and leaves survival as it is, but MediaPipe's
    masks, which overlap the object beside the person, cost survival on three scenes
    (docs/bench_perception.md, session 12). For imported (accurate) person masks."""
    occluder_margin_px: int = 1
    """The known occluder masks given to the tracker (the person) are grown by this many
    pixels: their soft edge and the segmentation's error belong to them."""
    min_unoccluded: float = 0.5
    """Share of a template's (Gaussian-weighted) window that must be off the occluders for the
    point to be verified at all; its own pixel must be off them too (else it is occluded)."""
    centre_radius: int = 2
    """Half side (px) of the template's centre, which must match on its own too."""
    centre_ncc_min: float = 0.5
    """Smallest NCC of the template's centre: a flat occluder over the point itself adds no
    variance and barely lowers the whole-window NCC, but leaves the centre unmatched."""
    reacquire: bool = True
    """Search for lost tracks around their predicted position on every later frame."""
    search_radius_px: int = 8
    """Half side (px) of the re-acquisition search window around the predicted position."""
    search_growth_px: float = 0.5
    """For a lost track with no visible neighbour (predicted by dense flow), the search radius
    grows by this many pixels per frame since it was last seen..."""
    search_radius_max_px: int = 16
    """...up to this radius."""
    search_prior: float = 0.1
    """NCC handicap of a search position at ``search_radius_px`` from the prediction (growing
    with squared distance): among similar matches the nearest wins."""
    reacquire_ncc_min: float = 0.9
    """Smallest template-matching score that re-acquires a lost track (stricter than
    ``ncc_min``: a wrong match is worse than a missed one)."""
    neighbours: int = 8
    """Neighbour tracks (seeded on the same frame) that predict a lost track's position and
    check a visible one's coherence."""
    neighbour_radius_px: float = 16.0
    """Farthest neighbour on the query frame (pixels)."""
    coherence_px: float = 1.5
    """A neighbour agrees with a track when its prediction is within this many pixels."""
    coherence_min_agree: int = 2
    """A visible track with at least this many visible neighbours needs this many of them to
    agree; fewer, and it has slid off its surface (onto the hand, or the background at an
    edge) and is marked not visible."""
    max_affine_stretch: float = 3.0
    """Largest singular value ratio (and 1/smallest) of a template's affine warp; beyond it
    the patch is too foreshortened to verify and counts as not visible."""
    max_shape_change: float = 0.2
    """Largest change of the template's affine warp in one refinement (spectral norm of
    A_new A_start^-1 - I) that is accepted."""
    affine_velocity: bool = True
    """Predict each visible track's template warp on the next frame by repeating its last
    step's change (a surface turning fast); off: the last frame's warp."""
    reanchor_stretch: float = 1.3
    """When a track's template warp stretches beyond this (largest singular value or its
    inverse), the template is re-taken on the current frame (the surface has turned)."""
    reanchor_ncc_min: float = 0.9
    """Smallest NCC of the current match for re-taking the template there."""
    reseed_every: int = 8
    """On grid runs, every this many frames, seed new tracks (tracked forward and backward) in
    grid cells of the tracked region left without a visible track; 0 disables."""
    bridge_lost: bool = True
    """Follow each track lost at the end of the clip backward from where it is predicted a
    few frames after its loss, with a template taken there, and continue it with that
    template where the two meet (``perception.tracks``, step 6): a door turned far from the
    template a track was last verified with is verified again from a fresh one."""
    bridge_gap: int = 3
    """Frames after a track was last verified where its fresh template is taken; doubled at
    each try that does not meet."""
    bridge_rounds: int = 3
    """Rounds of bridging (a bridged track lost again is bridged again in the next); the
    last seeds every track still lost from the end of the clip."""
    bridge_px: float = 1.0
    """The backward track meets the lost one where both are verified and within this many
    pixels..."""
    bridge_frames: int = 2
    """... on this many of their common frames nearest the loss (none further apart)..."""
    bridge_motion_px: float = 2.0
    """... at a point that had by then moved at least this far from where it started (two
    surfaces that lay there while both stood still are not told apart)."""

    def validate(self) -> None:
        if self.backend not in ("opencv", "cotracker"):
            raise ArthoiError(f"tracks.backend must be 'opencv' or 'cotracker', "
                              f"got {self.backend!r}")
        if self.backend == "cotracker" and not self.cotracker_path:
            raise ArthoiError("tracks.backend 'cotracker' needs tracks.cotracker_path "
                              "(a local file)")
        if self.grid_step < 1:
            raise ArthoiError(f"tracks.grid_step must be >= 1 pixel, got {self.grid_step}")
        if self.lk_window < 5 or self.lk_window % 2 == 0:
            raise ArthoiError(f"tracks.lk_window must be odd and >= 5, got {self.lk_window}")
        if not 0 <= self.lk_levels <= 6:
            raise ArthoiError(f"tracks.lk_levels must be in 0..6, got {self.lk_levels}")
        if self.shading_sigma <= 0:
            raise ArthoiError(f"tracks.shading_sigma must be > 0 px, got {self.shading_sigma}")
        if self.template_radius < 2:
            raise ArthoiError(f"tracks.template_radius must be >= 2, got {self.template_radius}")
        if not 1 <= self.centre_radius <= self.template_radius:
            raise ArthoiError("tracks.centre_radius must be in 1..template_radius")
        if self.robust_sigmas < 0 or self.robust_floor < 0:
            raise ArthoiError("tracks.robust_sigmas and robust_floor must be >= 0")
        if self.occluder_margin_px < 0 or not 0 < self.min_unoccluded <= 1:
            raise ArthoiError("tracks.occluder_margin_px must be >= 0 and min_unoccluded "
                              "in (0, 1]")
        if self.refine_iterations < 1:
            raise ArthoiError("tracks.refine_iterations must be >= 1")
        if self.fb_threshold_px <= 0 or self.max_refine_shift_px <= 0:
            raise ArthoiError("tracks.fb_threshold_px and max_refine_shift_px must be > 0")
        if not all(-1 <= v <= 1 for v in (self.ncc_min, self.reacquire_ncc_min,
                                          self.centre_ncc_min, self.reanchor_ncc_min)):
            raise ArthoiError("tracks NCC thresholds must be in [-1, 1]")
        if self.search_radius_px < 1 or self.neighbours < 1 or self.coherence_min_agree < 1:
            raise ArthoiError("tracks.search_radius_px, neighbours and coherence_min_agree "
                              "must be >= 1")
        if self.search_growth_px < 0 or self.search_radius_max_px < self.search_radius_px:
            raise ArthoiError("tracks.search_growth_px must be >= 0 and search_radius_max_px "
                              ">= search_radius_px")
        if self.search_prior < 0:
            raise ArthoiError("tracks.search_prior must be >= 0")
        if self.neighbour_radius_px <= 0 or self.coherence_px <= 0:
            raise ArthoiError("tracks.neighbour_radius_px and coherence_px must be > 0")
        if self.max_shape_change <= 0:
            raise ArthoiError("tracks.max_shape_change must be > 0")
        if not 1 < self.reanchor_stretch <= self.max_affine_stretch:
            raise ArthoiError("tracks.reanchor_stretch must be in (1, max_affine_stretch]")
        if self.bridge_px <= 0 or self.bridge_frames < 1 or self.bridge_motion_px < 0 \
                or self.bridge_gap < 1 or self.bridge_rounds < 1:
            raise ArthoiError("tracks.bridge_px must be > 0, bridge_frames, bridge_gap and "
                              "bridge_rounds >= 1 and bridge_motion_px >= 0")
        if self.reseed_every < 0:
            raise ArthoiError("tracks.reseed_every must be >= 0 (0 disables re-seeding)")


@dataclass
class MaskConfig:
    """Dense masks from point prompts and human masks (``arthoi.perception.masks``)."""

    backend: str = "grabcut"
    """"grabcut" (weight-free default), "sam" (needs ``sam_checkpoint``) or "folder" (needs
    ``part_mask_folder``)."""
    sam_checkpoint: str | None = None
    """Path to a SAM/SAM2 checkpoint (never downloaded)."""
    sam_model_type: str = "vit_h"
    """SAM architecture ("vit_h", "vit_l", "vit_b": package ``segment_anything``) or a SAM2
    config name ("sam2.1_hiera_l", "sam2_hiera_b+", ...: package ``sam2``)."""
    sam_device: str = "auto"
    """Torch device of the SAM model: "auto" (CUDA when available), "cpu" or "cuda"."""
    sam_max_points: int = 24
    """Most prompts of each label given to SAM (farthest-point subsampled): SAM's decoder is
    trained on a handful of clicks and degrades with hundreds."""
    part_mask_folder: str | None = None
    """Folder of precomputed per-frame moving-part masks (backend "folder")."""

    kde_sigma_scale: float = 1.0
    """Width of the Gaussian kernel-density prior of positives vs negatives, in units of the
    prompts' mean spacing (sqrt(region area / prompt count))."""
    kde_sigma_min_px: float = 1.5
    """Smallest kernel width (px), for very dense prompts."""
    kde_sigma_max: float = 0.05
    """Largest kernel width, as a fraction of the image diagonal, for very sparse prompts."""
    kde_reach: float = 2.5
    """Beyond this many kernel widths from every positive a pixel is probable background."""
    seed_radius: float = 0.006
    """Radius of the sure-label disk drawn at each prompt, as a fraction of the image diagonal
    (~2 px at 256²); only prompts the density prior agrees with are drawn, so a stray track
    cannot force a wrong label."""
    grabcut_iterations: int = 4
    """GrabCut colour-model / graph-cut iterations."""
    crop_margin: float = 0.08
    """GrabCut runs on the region's bounding box grown by this fraction of the image diagonal
    (faster, and the background colour model sees the nearby background)."""
    prior_weight: float = 0.5
    """Weight of a given soft prior (previous mask, rendered silhouette) against the prompts'
    density prior when setting GrabCut's probable labels."""
    temporal_prior: bool = True
    """``segment_video``: warp the previous frame's mask with optical flow and use it as prior
    (and, on frames where no positive prompt is visible, as the prompts)."""
    prior_prompt_step: int = 4
    """Grid spacing (px) of the positive prompts taken from the carried-over mask."""
    fill_holes: bool = True
    """Fill holes enclosed by the mask (then clip to the region again)."""
    negative_change_threshold: float = 3.0
    """``segment_video`` keeps a negative prompt of frame t only where frame t still looks
    like frame 0 around it (mean absolute colour difference, grey levels, below the larger of
    this and ``negative_change_noise`` times the negatives' median difference): static tracks
    near a hinge sit on the part, which changes as it turns. 0 disables. On the generated
    (near-lossless) videos static points differ by < 3, hinge-side part points by 5-20."""
    negative_change_noise: float = 3.0
    """Noise-adaptive part of that threshold (most negatives are truly static, so their
    median difference is the video's noise level: compression, flicker)."""
    change_radius: int = 2
    """Half side (px) of the window of that comparison."""
    static_max_motion: float = 0.004
    """``segment_tracks``: a track below the dynamic threshold is a negative prompt only if it
    never moved more than this fraction of the image diagonal (~1.4 px at 256²: tracking
    noise); slower-moving tracks (the part near its hinge) prompt nothing."""

    human_backend: str = "pose"
    """"pose" (MediaPipe Pose segmentation), "selfie" (MediaPipe selfie segmentation), "both"
    (their mean) or "folder" (needs ``human_mask_folder``)."""
    human_mask_folder: str | None = None
    """Folder of precomputed per-frame human masks (human_backend "folder")."""
    human_threshold: float = 0.7
    """Threshold of MediaPipe's soft segmentation. Its masks run wide (they fill the gap
    between arm and body and swallow part of a held handle or drawer front): on the generated
    scenes 0.7 beats 0.5 by ~0.01 IoU, and 0.8 loses it again."""
    human_min_confidence: float = 0.5
    """MediaPipe Pose detection and tracking confidence."""
    human_min_area: float = 0.1
    """Connected components smaller than this fraction of the largest one are dropped."""

    def validate(self) -> None:
        if self.backend not in ("grabcut", "sam", "folder"):
            raise ArthoiError(f"masks.backend must be 'grabcut', 'sam' or 'folder', "
                              f"got {self.backend!r}")
        if self.backend == "sam" and not self.sam_checkpoint:
            raise ArthoiError("masks.backend 'sam' needs masks.sam_checkpoint (a local path)")
        if self.backend == "folder" and not self.part_mask_folder:
            raise ArthoiError("masks.backend 'folder' needs masks.part_mask_folder")
        if self.sam_device not in ("auto", "cpu", "cuda"):
            raise ArthoiError(f"masks.sam_device must be 'auto', 'cpu' or 'cuda', "
                              f"got {self.sam_device!r}")
        if self.sam_max_points < 1:
            raise ArthoiError("masks.sam_max_points must be at least 1")
        if self.kde_sigma_scale <= 0 or self.kde_sigma_min_px <= 0 or self.kde_sigma_max <= 0:
            raise ArthoiError("masks.kde_sigma_scale, kde_sigma_min_px and kde_sigma_max must "
                              "be positive")
        if self.kde_reach <= 0:
            raise ArthoiError(f"masks.kde_reach must be positive, got {self.kde_reach}")
        if not 0 <= self.seed_radius < 0.1:
            raise ArthoiError(f"masks.seed_radius must be in [0, 0.1), got {self.seed_radius}")
        if self.grabcut_iterations < 1:
            raise ArthoiError("masks.grabcut_iterations must be at least 1")
        if self.crop_margin < 0:
            raise ArthoiError(f"masks.crop_margin must be >= 0, got {self.crop_margin}")
        if self.prior_prompt_step < 1:
            raise ArthoiError("masks.prior_prompt_step must be at least 1 pixel")
        if not 0 <= self.prior_weight <= 1:
            raise ArthoiError(f"masks.prior_weight must be in [0, 1], got {self.prior_weight}")
        if min(self.negative_change_threshold, self.negative_change_noise,
               self.change_radius) < 0:
            raise ArthoiError("masks.negative_change_threshold, negative_change_noise and "
                              "change_radius must be >= 0")
        if not 0 <= self.static_max_motion < 0.05:
            raise ArthoiError(f"masks.static_max_motion must be in [0, 0.05), "
                              f"got {self.static_max_motion}")
        if self.human_backend not in ("pose", "selfie", "both", "folder"):
            raise ArthoiError(f"masks.human_backend must be 'pose', 'selfie', 'both' or "
                              f"'folder', got {self.human_backend!r}")
        if self.human_backend == "folder" and not self.human_mask_folder:
            raise ArthoiError("masks.human_backend 'folder' needs masks.human_mask_folder")
        if not 0 < self.human_threshold < 1:
            raise ArthoiError(f"masks.human_threshold must be in (0, 1), "
                              f"got {self.human_threshold}")
        if not 0 < self.human_min_confidence < 1:
            raise ArthoiError("masks.human_min_confidence must be in (0, 1)")
        if not 0 <= self.human_min_area <= 1:
            raise ArthoiError(f"masks.human_min_area must be in [0, 1], got {self.human_min_area}")


@dataclass
class BodyFitConfig:
    """The initial human motion: MediaPipe Pose fitted with the body model
    (``arthoi.perception.body_fit``)."""

    backend: str = "mediapipe"
    """"mediapipe" (default) or "gvhmr" (import hmr4d_results.pt; needs SMPL-X files)."""
    min_detection_confidence: float = 0.5
    """MediaPipe Pose detection and tracking thresholds."""
    min_landmark_confidence: float = 0.3
    """Landmarks below this visibility x presence are ignored by the fit."""
    confidence_power: float = 1.0
    """Keypoint weights are confidence ** this: above 1, MediaPipe's guesses for occluded
    limbs (confidence ~0.3-0.6) count for less against clearly visible ones."""
    outlier_neighbours: int = 9
    """False-detection check: each detection is compared with this many detections nearest in
    time (itself included)."""
    outlier_shift: float = 0.5
    """A detection whose centre lies farther than this many body heights from theirs is
    dropped (and the frame filled in)."""
    outlier_scale: float = 1.5
    """A detection whose 2D height differs from theirs by more than this factor is dropped."""
    interpolated_confidence: float = 0.2
    """Weight factor of keypoints interpolated over frames without a detection."""
    placement_window: int = 9
    """Frames of the running median that smooths the initial per-frame placement (odd)."""
    optimizer: str = "lbfgs"
    """"lbfgs" (strong-Wolfe line search; converges in far fewer steps on this smooth
    least-squares-like objective) or "adam"."""
    lbfgs_history: int = 100
    """Past steps L-BFGS keeps for its Hessian estimate."""
    iterations_global: int = 40
    """Optimiser steps on root rotation and position only, fitted to the leg keypoints (the
    body stays relaxed and upright)."""
    iterations: int = 160
    """Optimiser steps on everything (root, pose, shape), batched over the clip."""
    learning_rate: float = 0.03
    """Adam only: step size (radians / metres / shape logits), cosine-decayed to a tenth."""
    robust_sigma: float = 0.03
    """Scale of the Geman-McClure reprojection loss, as a fraction of the image height
    (7.7 px at 256 px): errors well beyond it stop pulling."""
    w_face: float = 0.3
    """2D weight of the face landmarks (nose, eyes, ears, mouth) relative to the limbs."""
    w_hand: float = 0.3
    """2D weight of the hand landmarks (pinky, index, thumb)."""
    w_bones: float = 0.3
    """Weight of the bone directions against MediaPipe's 3D world landmarks. They are off by
    5-20 deg, mostly about the vertical (a torso leaning in depth that the image cannot
    refute); chosen on the standard suite's seed-0 scenes (MPJPE mean 12.9 cm at 1.0, 11.8 at
    0.3, 11.8 without them) and checked on its seed-1 scenes (10.3 -> 9.7 cm)."""
    w_floor_penetration: float = 100.0
    """Weight of landmarks and sole points below the floor (squared metres)."""
    floor_contact: bool = True
    """The person stands: the lowest sole point of each frame is pulled onto the floor (also
    assumed by the initial placement)."""
    w_floor_contact: float = 20.0
    """Weight of that contact (squared metres)."""
    floor_softmin: float = 0.01
    """Temperature (metres) of the softmax weighting that picks the lowest sole points."""
    fit_shape: bool = True
    """Estimate one body shape for the clip (else the model's mean shape)."""
    w_shape: float = 0.01
    """Weight of the shape prior (Anny: phenotype values near 0.5; SMPL-X: betas near 0)."""
    shape_sigma: float = 0.2
    """Standard deviation of the Anny phenotype prior."""
    w_pose: float = 0.01
    """Weight of the relaxed-pose prior (per-joint stiffness is in body_fit's rig)."""
    w_limits: float = 1.0
    """Weight of the elbow/knee hinge limits (off-axis rotation, over- and back-bending)."""
    w_foot_skate: float = 100.0
    """Weight of the horizontal sole velocity on frames where the sole is on the floor
    (squared metres per frame): planted feet tie every frame's depth together."""
    foot_contact_height: float = 0.02
    """Height (metres) over which that weight fades (exp(-h / this))."""
    w_velocity: float = 0.0
    """Weight of landmark velocity (squared metres per frame)."""
    w_acceleration: float = 50.0
    """Weight of landmark acceleration (squared metres per frame squared)."""
    num_threads: int = 1
    """torch CPU threads during the fit (its tensors are small: one thread is fastest);
    0 leaves torch's setting."""

    def validate(self) -> None:
        if self.backend not in ("mediapipe", "gvhmr"):
            raise ArthoiError(f"body_fit.backend must be 'mediapipe' or 'gvhmr', "
                              f"got {self.backend!r}")
        if self.optimizer not in ("lbfgs", "adam"):
            raise ArthoiError(f"body_fit.optimizer must be 'lbfgs' or 'adam', "
                              f"got {self.optimizer!r}")
        if self.placement_window < 1 or self.placement_window % 2 == 0:
            raise ArthoiError(f"body_fit.placement_window must be a positive odd number, "
                              f"got {self.placement_window}")
        if self.iterations_global < 0 or self.iterations < 0:
            raise ArthoiError("body_fit iterations must be non-negative")
        if not 0.0 < self.robust_sigma < 1.0:
            raise ArthoiError(f"body_fit.robust_sigma must be in (0, 1), got {self.robust_sigma}")
        for name in ("min_detection_confidence", "min_landmark_confidence",
                     "interpolated_confidence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ArthoiError(f"body_fit.{name} must be in [0, 1]")
        if self.outlier_neighbours < 1 or self.outlier_shift <= 0 or self.outlier_scale <= 1:
            raise ArthoiError("body_fit.outlier_neighbours must be >= 1, outlier_shift > 0 and "
                              "outlier_scale > 1")
        if self.learning_rate <= 0 or self.floor_softmin <= 0 or self.shape_sigma <= 0:
            raise ArthoiError("body_fit.learning_rate, floor_softmin and shape_sigma must be > 0")


@dataclass
class Stage1Config:
    """Stage I, object articulation (SPEC §3.2). Defaults are SPEC's."""

    num_threads: int = 2
    """torch CPU threads during Stage I. Fixed, so the machine's core count does not change
    the result (float sums in the rasteriser and the solvers depend on the thread count); 0
    leaves torch's setting (faster on many cores). Two: the appearance check's batched
    renders run 1.3-1.5x faster than on one on a 2-core machine; with two processes sharing
    two cores, give each one."""

    tau_f: float = 0.02
    """A track is dynamic when its largest displacement from its first visible position,
    over its visible frames, exceeds this fraction of the image diagonal."""
    min_visible_frames: int = 4
    """Tracks visible on fewer frames are not classified (too little evidence)."""
    moving_state_frac: float = 0.1
    """Frames whose dynamic tracks have moved by at least this fraction of their largest
    displacement count as frames where the part has moved (dense masks are made there)."""
    min_dynamic_tracks: int = 6
    """Fewer dynamic tracks than this: the video shows no motion of the object (an error)."""
    min_tracks_on_part: float = 0.5
    """At least this share of the dynamic tracks must lie on the Gaussians labelled moving;
    fewer, and the tracks' motion and the part masks disagree (an error, not a part the
    tracks do not show moving)."""
    free_static_fraction: float = 0.15
    """When fewer than this fraction of the object's tracks stay static, the whole object
    moves: a free rigid body (no static part to hinge on)."""
    person_margin_px: int = 4
    """A track is taken as hidden on the frames where it lies within this many pixels of the
    person's mask (the person occludes the object there: a tracker window that holds the arm
    follows the arm, not the part); negative disables."""
    free_interior_px: float = 8.0
    """For that test only tracks at least this far inside the object's outline count: nearer,
    the tracker's window (``tracks.lk_window`` = 15 px, half of it plus a pixel) holds the
    background, which stays put while the object moves."""

    # Back-projection of the part masks onto the Gaussians (SPEC §3.2.3).
    visibility_tolerance_m: float = 0.015
    """A Gaussian is visible in a frame when its depth is within this of the rendered depth
    (thinner than a door panel, so a panel's back face does not vote)."""
    vote_frames: int = 12
    """Frames (evenly spread over those where the part has moved, plus frame 0) that vote."""
    vote_min_shift_px: float = 2.0
    """A moved frame votes on a Gaussian only where the part's motion shifts its image by at
    least this (near the hinge both hypotheses land on the same pixel)."""
    depth_scale_factor: float = 0.35
    """The depth maps of the visibility tests render the Gaussians shrunk by this factor
    (wide splats seen at a grazing angle pull the expected depth toward the camera)."""
    vote_rounds: int = 2
    """Rounds of voting on the moved frames, each with the depth rendered from the previous
    round's labels."""
    mask_vote_weight: float = 0.25
    """Weight of a moved frame's part-mask vote (the prompted masks are the weaker evidence:
    a track's vote weighs ``track_vote_weight``)."""
    frame0_vote_weight: float = 0.25
    """Weight of frame 0's mask votes against a moved frame's: before it moves, the part is hard
    to tell from the body it closes against, and its mask is the least reliable."""
    track_vote_px: float = 2.5
    """A motion hypothesis explains a frame-0 track when its median reprojection error over
    the informative frames is below this (pixels)..."""
    track_vote_margin_px: float = 1.5
    """...and beats the other hypothesis by this much."""
    track_vote_radius_px: float = 3.0
    """A track votes for the Gaussians seen in frame 0 within this radius (pixels) of it."""
    track_vote_weight: float = 4.0
    """Weight of a track's vote, against 1 per moved frame of the mask votes."""
    label_neighbours: int = 8
    """Gaussians no frame saw take the label of this many nearest voted Gaussians (3D)."""

    # Quasi-static binding (SPEC §3.2.4).
    quasi_static_quantile: float = 0.15
    """Dynamic tracks with the smallest displacement, this fraction, mark the hinge region
    (moving Gaussians near them in frame 0)..."""
    quasi_static_radius_px: float = 16.0
    """...within this many pixels of one in frame 0 (the slowest tracks are the nearest to the
    hinge, not on it)..."""
    quasi_static_max_m: float = 0.01
    """...and that the first motion estimate moves at most this much over the clip (a
    sliding part has no such region, and no pairs are bound)."""
    binding_radius: float = 0.02
    """Static partners within this fraction of the object's bounding-box diagonal."""
    max_binding_pairs: int = 2000
    """Pairs kept (evenly subsampled) to bound the cost."""

    # Per-frame rigid motion (SPEC §3.2.5). Each term is a mean of squared residuals over the
    # noise scale below, so 1 is "at noise level"; the lambdas weight them (SPEC's defaults).
    w_rec: float = 1.0
    """Weight of the rendering loss (RGB and silhouette)."""
    w_binding: float = 10.0
    """lambda_a, the quasi-static binding."""
    w_tracks: float = 1.0
    """lambda_tr, the dynamic tracks' reprojection."""
    w_smooth: float = 0.1
    """lambda_s, change of the motion parameters (and of the joint states) between frames.
    SPEC weighs it against a sum over the visible tracks; L_tr here is their mean, so it is
    divided by their number (``motion.smooth_weight``). Against the mean it outweighed ~150
    tracks on a fast door and the first motion lagged it by up to 78 deg (fridge_0; 1.6 deg
    divided); with a few tracks it still holds the part still."""
    smooth_order: int = 1
    """Which change L_s penalises: 1, the first difference xi(t) - xi(t-1) (SPEC's); 2, the
    second difference, the deviation from the constant-velocity prediction (SPEC's optional
    term: it follows a fast door as well, but coasts away where few tracks are seen)."""
    use_rendering: bool = True
    """Ablation switch: False drops L_rec."""
    use_binding: bool = True
    """Ablation switch: False drops L_a."""
    use_tracking: bool = True
    """Ablation switch: False drops L_tr (the first solve then starts from the previous
    frame and the rendering loss does all the work)."""
    joint_optimisation: bool = False
    """Ablation: the single-stage baseline, object and human optimised together (see
    arthoi.stage1.joint_opt) instead of the object first. Needs a person in the video."""
    w_coupling_body: float = 1.0
    """Joint optimisation: weight of the body keeping its image (its joints' reprojection
    against the initial motion's, noise scale track_sigma)."""
    w_coupling_prior: float = 1.0
    """Joint optimisation: weight of the body offset's prior..."""
    coupling_prior_sigma_m: float = 0.1
    """...of this scale (metres)."""
    w_coupling_contact: float = 1.0
    """Joint optimisation: weight of a hand seen on the part touching it..."""
    coupling_contact_sigma_m: float = 0.02
    """...noise scale (metres) of the hand centre's distance to the nearest moving Gaussian."""
    coupling_contact_margin_px: int = 3
    """A hand is seen on the part when its projection is within this of the part mask."""
    track_sigma: float = 0.003
    """Noise scale of a track's reprojection error, fraction of the image diagonal (~1 px)."""
    track_robust: float = 3.0
    """Scale (in sigmas) of the Cauchy-robust reprojection loss: errors well beyond it stop
    pulling."""
    rgb_sigma: float = 0.1
    """Noise scale of the L1 colour error (colour in [0, 1])."""
    silhouette_sigma: float = 0.1
    """Noise scale of the moving part's silhouette error."""
    binding_sigma_m: float = 0.005
    """Noise scale of a bound pair's change of length."""
    smooth_sigma_rad: float = 0.02
    """Noise scale of the part's rotation change between frames."""
    smooth_sigma_m: float = 0.01
    """Noise scale of its translation change between frames."""
    track_iterations: int = 25
    """L-BFGS steps per frame on the render-free terms (tracks, binding, smoothness)."""
    pnp_start: bool = True
    """Also start each frame's solve from the pose PnP finds for its tracks alone (RANSAC) and
    keep the lower loss: a part that turns fast leaves the warm start's basin."""
    pnp_min_tracks: int = 6
    """...with at least this many visible tracks and RANSAC inliers..."""
    pnp_reprojection_px: float = 2.0
    """...the inliers being within this reprojection error (pixels)."""
    later_tracks: bool = True
    """Also use tracks seeded after frame 0 that land on the moving part (lifted at their
    seed frame with the first motion): a part seen edge-on in frame 0 turns into view."""
    later_track_max_px: float = 3.0
    """...kept when the first motion reprojects them within this median error (pixels). The
    frame-0 dynamic tracks are held to it too: those the first motion leaves farther off
    moved for another reason (a door swung over a static point) and the first motion is
    refitted without them."""
    render_iterations: int = 8
    """Adam steps per frame on the whole loss, with the rasteriser."""
    render_lr: float = 0.004
    """Adam step (radians and metres) of those steps."""
    render_max_side: int = 256
    """The rendering loss is evaluated on the object's crop at most this many pixels wide."""
    human_margin_px: int = 2
    """Human mask dilation (pixels) excluded from the rendering loss."""
    piece_min_share: float = 0.6
    """A connected piece of the collision mesh takes one label for all its Gaussians when the
    winning label has at least this share of its votes..."""
    piece_min_observed: float = 0.25
    """...and at least this fraction of its Gaussians was seen by some frame (a carcass panel
    seen edge-on, a few of its Gaussians beside the door's edge, must not follow the door)."""
    silhouette_agreement_min: float = 0.5
    """The part masks enter the silhouette term only when frame 0's mask, where the part is
    known to be at rest, overlaps the labelled part's rendering there by at least this IoU
    (below it the masks contradict the labels, e.g. prompted by a handful of tracks, and
    only colour is compared)."""
    render_background: bool = True
    """Composite the rendered object over the background (each pixel's median over the frames
    where neither the object nor the person can be there) for the colour term, compared on
    every crop pixel off the person where that background was seen: a part rendered in the
    wrong place then costs where the video shows it. Off: only the rendered object's pixels
    inside the part's region are compared."""

    # Joint fit (SPEC §3.2.6).
    prismatic_max_rotation_deg: float = 4.0
    """A part whose largest rotation stays below this slides (prismatic) rather than turns."""
    revolute_margin_px: float = 0.3
    """A hinge must reproject the part's tracks better than a slide by this (median, px) to
    be chosen for a part that barely turns (a far-off pivot imitates a slide)."""
    max_track_error_px: float = 4.0
    """Fitted to every frame's tracks, the better joint must leave them within this median
    reprojection error (px); beyond it no one joint explains the motion (error)."""
    max_joint_residual: float = 0.05
    """Largest RMS distance between the per-frame motion and the best single joint, fraction
    of the part's bounding-box diagonal; beyond it no one joint explains the motion (error)."""
    joint_track_iterations: int = 200
    """L-BFGS steps fitting the joint's parameters to every frame's tracks at once (before the
    rendering steps)."""
    joint_iterations: int = 40
    """Adam steps re-optimising the joint's own parameters over the whole clip."""
    joint_render_frames: int = 4
    """Frames rendered per such step (a different spread each step)."""
    joint_lr: float = 0.003
    """Adam step of the joint parameters."""
    state_search_steps: int = 9
    """After the joint's refinement, each frame's state is searched along the joint on a grid
    of this many candidates (0: off), all frames chosen together with the smoothness term
    (``stage1.joint.search_states``)..."""
    state_search_deg: float = 8.0
    """...spanning this much either side of the refined state (hinges)..."""
    state_search_m: float = 0.03
    """...or this (slides, metres)."""
    appearance_check: bool = True
    """After the joint's refinement (before the state search), compare the fitted joint with
    the hinges along the moving part's box edges and the slides along its box axes by how
    well each, at its best state, renders the moved frames (shading-invariant local NCC;
    ``stage1.appearance``)."""
    appearance_frames: int = 6
    """Moved frames the check renders (evenly spread)."""
    appearance_steps: int = 25
    """States per candidate on the coarse grid of each checked frame (odd: the rest state is
    one of them)..."""
    appearance_range_deg: float = 120.0
    """...spanning this much either side of the rest state (hinges)..."""
    appearance_range_m: float = 0.5
    """...or this (slides, metres)."""
    appearance_max_side: int = 128
    """Longest side (px) of the crop the check decides on; every candidate's whole range is
    searched first on a crop of half that side."""
    appearance_merge_px: float = 0.5
    """On the coarse crop the moving part is rendered at a coarser level of detail: its
    Gaussians merged per voxel this many of that crop's pixels wide at the part's median
    depth (``render.lod``; 0: off). Sub-pixel splats barely change a 64-px image (laptop_1's
    lid: 14 505 Gaussians to 3 523, the coarse costs correlated >= 0.987 with the full set's,
    3.4x faster); the finer crop, which decides, keeps every Gaussian."""
    appearance_finalists: int = 3
    """Candidates searched again on the finer crop."""
    appearance_screen: int = 8
    """With more candidates than this, each is first searched on every other checked frame
    (coarse crop) and only this many best go on to the rest (a part's wrong hinges explain
    little on any frame; the coarse search is most of the check's time). 0: all on every
    frame."""
    appearance_blur: int = 3
    """Side (px) of the box blur on both crops' images before they are compared: a fine
    texture matches only within a few degrees, narrower than the grids' spacing."""
    appearance_smooth: float = 0.005
    """A replacing joint's states on every frame are chosen together, neighbours a coarse
    grid spacing apart costing this much (appearance loss units; its differences between
    states are ~0.01-0.1 where the part is seen)."""
    appearance_reach: float = 0.5
    """On the moved frames the check compares the object's silhouette grown by this
    fraction of its image size (where a swung door or a pulled drawer can be)."""
    ncc_window: int = 7
    """Side (px, on that crop) of the NCC's windows."""
    appearance_min_std: float = 0.01
    """Pixels whose frame neighbourhood varies less (RGB in [0, 1]) carry no NCC."""
    appearance_margin: float = 0.5
    """A candidate replaces the fitted joint when it explains this fraction more of the
    frames' change from the rest state (its loss below the rest state's)..."""
    appearance_min_explained: float = 0.03
    """...and explains at least this much (the mean local NCC over the compared pixels
    rises by this much from the rest state): a part the person hides, or seen edge-on,
    changes the picture too little for the appearance to overrule the tracks..."""
    appearance_track_margin_px: float = 0.3
    """...or more than the fitted joint, when the tracks' median error under it (states
    re-chosen on the tracks) is at most this much worse..."""
    appearance_same_axis_deg: float = 10.0
    """...and it is not the same joint: its axis more than this from the fitted one's..."""
    appearance_same_pivot_m: float = 0.05
    """...or (hinges) its axis line farther than this from the fitted one's."""
    appearance_search: bool = True
    """When the tracks cannot find the moving part (too few move, or the part they move
    disagrees with the masks), look for it in the frames' appearance: each rigid unit of
    the object's mesh with each of its box-edge hinges and box-axis slides
    (``stage1.part_search``); the best answers when it explains at least
    ``appearance_min_explained``."""
    search_parts: int = 4
    """Units tried, those whose frame-0 pixels change most first."""
    search_touch_m: float = 0.0005
    """Mesh units this close (metres) touch: a small or hidden unit (a handle, a drawer's
    box behind its front) that touches the part and no shown static unit moves with it."""
    search_glue: float = 0.15
    """Mesh pieces are one rigid unit where one lies on the other over this share of its
    surface (a screen on its lid); a door meets its carcass along an edge (~2 %)."""
    search_min_seen: int = 20
    """A unit with fewer Gaussians on frame 0's visible surface is not a hypothesis (it
    moves with the nearest one, or stays)."""
    relabel_pieces: bool = True
    """After the joint is found, make each mesh piece wholly moving or static as the frames
    prefer at the joint's states (``part_search.relabel_pieces``)..."""
    relabel_min_gain: float = 0.001
    """...flipping a piece when that lowers the appearance loss by more than this (a piece
    the frames hardly show moves it by ~1e-4 either way)."""
    state_bound: bool = True
    """At the end, keep the joint's states where the moving part does not pass into the
    static part (``stage1.limits``; needs the object's mesh)..."""
    bound_margin_m: float = 0.003
    """...a moving-part point counts as inside the static part deeper than this..."""
    bound_max_share: float = 0.01
    """...and a state is free while the share of such points exceeds that at rest by at most
    this..."""
    bound_outer: float = 0.5
    """...counting, of a hinged part, only the points farther from the axis than this fraction
    of the farthest (near the axis a pivot error buries points as deep as the state does)..."""
    bound_step_deg: float = 2.0
    """...searched from rest in steps of this (revolute)..."""
    bound_step_m: float = 0.005
    """...or of this (prismatic), then by bisection..."""
    bound_points: int = 2000
    """...on at most this many of the moving part's Gaussian centres."""
    search_min_tracks: int = 3
    """A unit holding this many of the tracks that moved (too few to go on with) is tried
    first..."""
    search_track_px: float = 2.0
    """...and where the frames alone explain too little, its candidate joint that reprojects
    those tracks within this median error (px)..."""
    search_track_ratio: float = 0.3
    """...and within this fraction of what staying put leaves (their median distance from
    the frame-0 pixel) answers."""
    search_onset: float = 0.25
    """The motion starts at the first frame whose object pixels differ from frame 0's by
    this fraction of the clip's largest difference."""

    def validate(self) -> None:
        if self.num_threads < 0:
            raise ArthoiError("stage1.num_threads must be >= 0")
        if not 0 < self.tau_f < 0.5:
            raise ArthoiError(f"stage1.tau_f must be in (0, 0.5), got {self.tau_f}")
        if self.free_interior_px < 0:
            raise ArthoiError("stage1.free_interior_px must be >= 0")
        if self.min_visible_frames < 2:
            raise ArthoiError("stage1.min_visible_frames must be >= 2")
        if self.min_dynamic_tracks < 3:
            raise ArthoiError("stage1.min_dynamic_tracks must be >= 3")
        for name in ("free_static_fraction", "quasi_static_quantile",
                     "binding_radius", "moving_state_frac", "max_joint_residual"):
            if not 0 < getattr(self, name) < 1:
                raise ArthoiError(f"stage1.{name} must be in (0, 1), got {getattr(self, name)}")
        for name in ("silhouette_agreement_min", "piece_min_share", "piece_min_observed",
                     "min_tracks_on_part"):
            if not 0 <= getattr(self, name) <= 1:
                raise ArthoiError(f"stage1.{name} must be in [0, 1]")
        for name in ("visibility_tolerance_m", "track_sigma", "track_robust", "rgb_sigma",
                     "coupling_prior_sigma_m", "coupling_contact_sigma_m",
                     "silhouette_sigma", "binding_sigma_m", "smooth_sigma_rad",
                     "smooth_sigma_m", "render_lr", "joint_lr", "prismatic_max_rotation_deg",
                     "pnp_reprojection_px"):
            if not getattr(self, name) > 0:
                raise ArthoiError(f"stage1.{name} must be > 0, got {getattr(self, name)}")
        for name in ("w_rec", "w_binding", "w_tracks", "w_smooth", "w_coupling_body",
                     "w_coupling_prior", "w_coupling_contact", "coupling_contact_margin_px",
                     "appearance_merge_px"):
            if getattr(self, name) < 0:
                raise ArthoiError(f"stage1.{name} must be >= 0, got {getattr(self, name)}")
        if self.pnp_min_tracks < 4:
            raise ArthoiError(f"stage1.pnp_min_tracks must be >= 4, got {self.pnp_min_tracks}")
        for name in ("vote_frames", "label_neighbours", "max_binding_pairs", "render_max_side",
                     "joint_render_frames"):
            if getattr(self, name) < 1:
                raise ArthoiError(f"stage1.{name} must be >= 1, got {getattr(self, name)}")
        if self.smooth_order not in (1, 2):
            raise ArthoiError(f"stage1.smooth_order must be 1 or 2, got {self.smooth_order}")
        if self.state_search_steps != 0 and self.state_search_steps < 3:
            raise ArthoiError("stage1.state_search_steps must be 0 (off) or >= 3, got "
                              f"{self.state_search_steps}")
        if not (self.state_search_deg > 0 and self.state_search_m > 0):
            raise ArthoiError("stage1.state_search_deg and state_search_m must be > 0")
        for name in ("appearance_steps", "ncc_window", "appearance_blur"):
            v = getattr(self, name)
            if v < 1 or v % 2 == 0 or (name == "appearance_steps" and v < 3):
                raise ArthoiError(f"stage1.{name} must be odd and >= "
                                  f"{3 if name == 'appearance_steps' else 1}, got {v}")
        for name in ("appearance_frames", "appearance_finalists", "appearance_max_side",
                     "search_parts"):
            if getattr(self, name) < 1:
                raise ArthoiError(f"stage1.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("appearance_range_deg", "appearance_range_m", "appearance_same_axis_deg",
                     "appearance_same_pivot_m"):
            if not getattr(self, name) > 0:
                raise ArthoiError(f"stage1.{name} must be > 0, got {getattr(self, name)}")
        if self.appearance_screen < 0:
            raise ArthoiError(f"stage1.appearance_screen must be >= 0, got "
                              f"{self.appearance_screen}")
        if self.search_min_tracks < 1 or not self.search_track_px > 0 \
                or not 0 < self.search_track_ratio < 1:
            raise ArthoiError("stage1.search_min_tracks must be >= 1, search_track_px > 0 "
                              "and search_track_ratio in (0, 1)")
        if self.search_touch_m < 0 or self.search_min_seen < 0 or self.relabel_min_gain < 0:
            raise ArthoiError("stage1.search_touch_m, search_min_seen and relabel_min_gain "
                              "must be >= 0")
        if not 0 < self.search_glue <= 1:
            raise ArthoiError(f"stage1.search_glue must be in (0, 1], got {self.search_glue}")
        if not 0 < self.search_onset < 1:
            raise ArthoiError(f"stage1.search_onset must be in (0, 1), got {self.search_onset}")
        if self.bound_margin_m < 0 or not 0 <= self.bound_max_share < 1 \
                or not 0 <= self.bound_outer < 1 \
                or not self.bound_step_deg > 0 or not self.bound_step_m > 0 \
                or self.bound_points < 1:
            raise ArthoiError("stage1.bound_margin_m must be >= 0, bound_max_share and "
                              "bound_outer in [0, 1), bound_step_deg and bound_step_m > 0 and "
                              "bound_points >= 1")
        for name in ("appearance_smooth", "appearance_reach", "appearance_min_std",
                     "appearance_margin", "appearance_min_explained",
                     "appearance_track_margin_px"):
            if getattr(self, name) < 0:
                raise ArthoiError(f"stage1.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("track_iterations", "render_iterations", "joint_iterations",
                     "human_margin_px"):
            if getattr(self, name) < 0:
                raise ArthoiError(f"stage1.{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class Stage2Config:
    """Stage II, human motion on the fixed object (SPEC §3.3). Defaults are SPEC's."""

    # Ablation switches.
    use_contact: bool = True
    """Hand-to-target contact loss L_k (off: the "without contact" ablation)."""
    use_collision: bool = True
    """Body-object collision loss L_c (off: "without collision")."""
    use_foot_sliding: bool = True
    """Foot-sliding loss L_fs (off: "without foot sliding")."""
    grasp: bool = True
    """Close the fingers of a hand in contact around the part (the body model's finger joints)."""

    # Contact frames and targets (SPEC §3.3.1-2).
    state_moving_fraction: float = 0.01
    """A frame is an interaction candidate when the median joint state over the next
    ``moving_window_frames`` frames differs from that over the previous ones by more than this
    fraction of its range per frame."""
    moving_window_frames: int = 3
    """Frames on each side of those medians: the solved state's jitter about a still part
    (Stage I's fridge_0: ±1.3 deg a frame after the door stops) leaves them alike."""
    hand_radius_scale: float = 1.4
    """The hand's image region: a disk around its keypoints (wrist, pinky, index, thumb) of
    this many times their spread, within the human mask."""
    hand_min_radius_px: float = 5.0
    """Smallest radius of that disk (pixels)."""
    part_dilate_px: int = 3
    """The rendered moving-part mask is grown by this much before it meets the hand region."""
    min_contact_pixels: int = 6
    """Fewest pixels of a hand's region on the part for the held point to be lifted from them
    (fewer: the hand is hidden, and the part pixels nearest it are lifted)."""
    hold_reach_px: float = 10.0
    """A hand hidden from view (no pixels of its region on the part) lifts the part pixels
    nearest its keypoints, if they are within this distance."""
    hold_noise_px: float = 2.0
    """The hand keypoints' own noise (pixels per frame), added to the held point's image
    motion in the denominator of a hand's following error; a second hand holds only when it
    stays within this (mean) of the path its held point's projection takes."""
    hold_error: float = 0.5
    """A second hand holds too when its following error (the share of the held point's image
    motion it did not follow; 0 follows, 1 stays still) is at most this; the hand that
    follows the most of its point's motion (pixels) holds..."""
    hold_max_error: float = 1.0
    """...when its following error is under this (1: no better than a hand that stays still
    would; on the standard suite's true objects the holding hands' errors are 0.10-0.69): a
    part's motion that no hand follows is Stage I's, not the person's."""
    hold_min_travel_px: float = 4.0
    """No hand holds in a grasp whose held point's projection moves less than this (pixels,
    over the grasp; twice ``hold_noise_px``): there the following error cannot tell a hand
    that holds from one that stays still (Stage I's drawer_0: a 1 cm jitter of the closed
    drawer, 0.7 px, "held" by the hand beside it). On the standard suite's true objects the
    holders' points move 8.7-30.6 px."""
    hold_gap_m: float = 0.25
    """A hand holds only if the initial motion's hand is within this of its held point
    (median over the grasp; across the line of sight when it is not clearly seen, its depth a
    guess): on the standard suite's true objects the holding hands are 0.04-0.20 m from
    theirs, the others 0.30-0.53 m (a hand hanging in front of the door)."""
    hold_travel_ratio: float = 3.0
    """A holding hand is refused when its held point travels (metres, over the grasp) more than
    this many times the initial motion's hand plus ``hold_travel_slack_m``: the object's
    motion is then not what the hand did (a wrong Stage-I joint would drag the body along).
    On the standard suite's true articulations the ratio is at most 1.6. For a hand whose
    keypoints are not clearly seen (median confidence below ``hand_clear_confidence``) only
    the travel across the line of sight counts: its depth in the initial motion is a guess."""
    hold_travel_slack_m: float = 0.15
    """...(the initial hand's own error)."""
    hand_clear_confidence: float = 0.5
    """Hand keypoints at least this confident (their mean) show the hand itself: only there
    does a hand away from the held point end a hold early (a hidden hand's keypoints are
    guesses)."""
    release_px: float = 6.0
    """A grasp extends to frames before and after the motion while the hand stays within this
    many pixels more than at the grasp's end of the held point's projection."""
    max_hold_frames: int = 8
    """...and by at most this many frames each way..."""
    hold_extend_m: float = 0.10
    """...while the initial motion's hand is within this much more of the held point than its
    median over the grasp (``hold_gap_m``'s distance; a grasp's ends farther than that are
    trimmed, the hand hidden or not): on Stage I's drawer_0 the right hand
    stays on the handle's image from frame 8 but reaches it at 13 (0.27 m away at 8, 0.06 m
    over the grasp). On the suite's true objects 0.10 m drops 12 of the 66 hand-frames held
    beyond the truth and 3 of its 394; 0.05 m, 31 and 32."""
    grasp_gap_frames: int = 6
    """Runs of moving frames separated by at most this many still frames are one grasp."""
    hand_surface_m: float = 0.03
    """A hand seen in front of the part lies within this of its surface: along the lines of
    sight through the hand, the held point is the part's surface nearest the first point
    this close to it (on a box's top seen from the side, the surface seen behind the hand
    is 15-20 cm beyond the grip)."""
    max_lift_pixels: int = 48
    """Contact pixels lifted onto the object per hand and frame (a spread subset)."""
    target_offset_m: float = 0.015
    """Targets sit this far off the part's surface on the hand's side (toward the camera for a
    hidden hand): the nearest palm vertex is drawn there, so the hand rests on the part
    rather than sinking into it."""

    # The optimisation (SPEC §3.3.3).
    iterations: int = 150
    """Adam steps over the whole clip."""
    learning_rate: float = 0.01
    """Adam step (radians / metres), cosine-decayed to a tenth."""
    w_fit: float = 100.0
    """Human reconstruction: the initial fit's own objective (``perception.body_fit``: robust
    2D keypoints, MediaPipe's bone directions, floor, planted soles, landmark smoothness,
    relaxed-pose prior, hinge limits) times this. The initial motion is its minimum, so the
    body moves only as far as the interaction terms ask: with a loss of its own (2D
    keypoints, joint smoothness) the whole clip was re-fitted and limbs the video does not
    show well drifted (on the standard suite's true objects MPJPE 8.13 -> 7.92 cm, below the
    initial motion's in 10 -> 12 of 14 scenes). Its kp2d term weighs 1 there; at 100 it is
    on a par with the other terms (~0.03 at the initial fit)."""
    w_silhouette: float = 0.05
    """Body vertices projecting outside the human mask (or the object that may hide the
    body): mean squared distance to the mask, in units of ``silhouette_sigma_px``."""
    silhouette_sigma_px: float = 8.0
    """Scale of that distance."""
    w_prior: float = 2.0
    """L_p: pose, root rotation and position near the initial motion."""
    prior_sigma_rad: float = 0.15
    """Scale of the pose prior (per-joint stiffness from the fitting rig)."""
    prior_sigma_m: float = 0.08
    """Scale of the root-position prior."""
    w_contact: float = 20.0
    """L_k: the nearest palm vertex to its target (squared, in units of ``contact_sigma_m``)."""
    contact_sigma_m: float = 0.02
    """Scale of the contact loss."""
    contact_palm: bool = True
    """The contact loss draws the nearest vertex of the palm side (wrist, metacarpals, the
    fingers' first segments) to the target; off: of the whole hand, fingertips included
    (box_0 on the true object: a fingertip 8-10 cm from the hand's centre on the target, the
    hand turned about it)."""
    w_collision: float = 20.0
    """L_c: sum of max(0, delta - sdf) over body vertices, per frame (metres)."""
    collision_margin_m: float = 0.005
    """delta: body vertices keep this far outside the object."""
    turn_hands_out: bool = True
    """Before the optimisation, turn each hand that is deep inside the object at the wrist
    to the rotation that leaves the least of it inside (``turn_hands_depth_m``,
    ``turn_hands_max_deg``): left to the collision term, the arm moves instead."""
    turn_hands_depth_m: float = 0.02
    """A hand is turned out on frames where a vertex of it is deeper than this inside."""
    turn_hands_max_deg: float = 60.0
    """Largest turn of the wrist: each component of the turn's rotation vector (degrees)."""
    turn_hands_coherence: float = 0.1
    """How far a frame's turn may leave its run's common turn: metres of summed depth per
    radian squared."""
    sdf_spacing_m: float = 0.01
    """Grid spacing of the object's precomputed signed distance."""
    w_foot_sliding: float = 100.0
    """L_fs: horizontal sole velocity while the sole is on the floor (squared metres)."""
    foot_contact_height_m: float = 0.05
    """Soles below this height (and slow) are on the floor."""
    w_floor: float = 100.0
    """Body below the floor (squared metres)."""
    collision_vertices: int = 3000
    """Body vertices the collision loss samples (plus every hand vertex)."""
    silhouette_vertices: int = 600
    """Body vertices the silhouette loss samples."""
    grasp_max_deg: float = 80.0
    """Largest finger curl of a grasp; the fingers close until they touch."""
    grasp_keep_contact_m: float = 0.003
    """...and only while the hand's nearest vertex stays within this of its distance to the
    object with the hand open (curling must not lift the hand off the part)."""
    num_threads: int = 1
    """torch CPU threads during Stage II (small tensors: one thread is fastest); 0 leaves
    torch's setting."""

    def validate(self) -> None:
        for name in ("state_moving_fraction", "hand_clear_confidence"):
            if not 0 < getattr(self, name) < 1:
                raise ArthoiError(f"stage2.{name} must be in (0, 1), got {getattr(self, name)}")
        for name in ("hand_radius_scale", "hand_min_radius_px", "hold_reach_px",
                     "hold_error", "hold_max_error", "release_px", "hold_travel_ratio",
                     "hold_gap_m", "hold_min_travel_px",
                     "learning_rate", "silhouette_sigma_px", "prior_sigma_rad", "prior_sigma_m",
                     "contact_sigma_m", "sdf_spacing_m", "foot_contact_height_m",
                     "grasp_max_deg", "grasp_keep_contact_m", "hand_surface_m",
                     "turn_hands_max_deg"):
            if not getattr(self, name) > 0:
                raise ArthoiError(f"stage2.{name} must be > 0, got {getattr(self, name)}")
        for name in ("w_fit", "w_silhouette", "w_prior", "w_contact", "w_collision",
                     "w_foot_sliding", "w_floor", "collision_margin_m",
                     "target_offset_m", "part_dilate_px", "iterations", "num_threads",
                     "hold_noise_px", "grasp_gap_frames", "hold_travel_slack_m",
                     "hold_extend_m", "turn_hands_coherence", "turn_hands_depth_m"):
            if getattr(self, name) < 0:
                raise ArthoiError(f"stage2.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("min_contact_pixels", "max_lift_pixels", "moving_window_frames",
                     "max_hold_frames", "collision_vertices", "silhouette_vertices"):
            if getattr(self, name) < 1:
                raise ArthoiError(f"stage2.{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class Config:
    """The whole run configuration."""

    generate: GenerateConfig = field(default_factory=GenerateConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    body_fit: BodyFitConfig = field(default_factory=BodyFitConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "Config":
        """Build a config from nested sections (as :meth:`to_dict` writes); unknown sections
        or keys, and values of the wrong kind, are errors naming them."""
        import dataclasses

        if not isinstance(data, dict):
            raise ArthoiError(f"{source}: expected a mapping of sections")
        out = cls()
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for name, values in data.items():
            if name not in fields:
                raise ArthoiError(f"{source}: unknown section {name!r}; sections: "
                                  f"{', '.join(fields)}")
            if not isinstance(values, dict):
                raise ArthoiError(f"{source}: section {name!r} must be a mapping")
            section = getattr(out, name)
            known = {f.name: f for f in dataclasses.fields(section)}
            for key, value in values.items():
                if key not in known:
                    raise ArthoiError(f"{source}: unknown key {name}.{key}")
                default = getattr(section, key)
                if isinstance(default, bool) and not isinstance(value, bool) or (
                        isinstance(default, (int, float)) and not isinstance(default, bool)
                        and (isinstance(value, bool) or not isinstance(value, (int, float)))):
                    raise ArthoiError(f"{source}: {name}.{key} must be a "
                                      f"{type(default).__name__}, got {value!r}")
                if isinstance(default, int) and not isinstance(default, bool) \
                        and isinstance(value, float) and not value.is_integer():
                    raise ArthoiError(f"{source}: {name}.{key} must be an integer, got {value!r}")
                setattr(section, key, type(default)(value) if isinstance(
                    default, (int, float)) and not isinstance(default, bool) else value)
            if hasattr(section, "validate"):
                try:
                    section.validate()
                except ArthoiError as exc:
                    raise ArthoiError(f"{source}: {exc}") from None
        return out


def load_config(path: str | None) -> Config:
    """The config of a JSON or TOML file (sections as in :class:`Config`), or the defaults."""
    import json
    from pathlib import Path

    if path is None:
        return Config()
    p = Path(path)
    if not p.is_file():
        raise ArthoiError(f"{p}: config file not found")
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            data = tomllib.loads(p.read_text())
        else:
            data = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArthoiError(f"{p}: not a valid {'TOML' if p.suffix == '.toml' else 'JSON'} "
                          f"config ({exc})") from None
    return Config.from_dict(data, source=str(p))
