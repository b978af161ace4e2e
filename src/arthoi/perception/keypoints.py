"""2D body keypoints from MediaPipe Pose, and where each landmark sits on the body model.

Detection: MediaPipe Pose 0.10.21 with its bundled "full" model (``model_complexity=1``), in video
mode (landmarks are tracked from frame to frame). MediaPipe reports x, y normalised so that a pixel
centre (row i, col j) sits at ((j + 0.5) / W, (i + 0.5) / H); we return OpenCV pixel coordinates,
where that centre is (x=j, y=i): ``u = x * W - 0.5``, ``v = y * H - 0.5``. Checked by mirroring:
on mirrored frames u + u' = W - 1 holds to 0.1 px (254.90 +- 0.04 at W = 256; the other
convention would give W - 2).

Correspondence: :func:`landmark_map` writes each of the 33 landmarks as a fixed blend of body-model
joints and surface vertices plus an offset carried by one joint's frame, so the fitted model's
keypoints are a smooth function of its posed joints and a handful of skinned vertices. Limb
landmarks start at the skeleton joint (shoulder = upper-arm head, hip = thigh head, ...), face,
heel and toe landmarks at surface vertices; the offsets (``_ANNY_OFFSETS``) move each to where
MediaPipe puts it on rendered Anny bodies (measured by ``arthoi.bench.body_fit calibrate``):
MediaPipe's hips sit below and in front of the hip joints, its knees and ankles above the joint
heads, its heels above the back of the sole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from arthoi.body.base import BodyModel
from arthoi.errors import ArthoiError, ShapeError

LANDMARK_NAMES = [
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
]
NUM_LANDMARKS = len(LANDMARK_NAMES)

# Bones of the skeleton drawn between landmarks (also the bone directions the fit compares with
# MediaPipe's 3D world landmarks).
LIMB_BONES = [
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
    ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"),
    ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"),
    ("left_ankle", "left_foot_index"), ("right_ankle", "right_foot_index"),
]


@dataclass
class Keypoints:
    """Per-frame 2D keypoints of one person.

    Attributes:
        uv: [T, 33, 2] pixel coordinates, OpenCV convention (x right = column, y down = row;
            pixel centres at integers). NaN where no person was detected.
        confidence: [T, 33] visibility x presence in [0, 1]; 0 where not detected.
        world: [T, 33, 3] MediaPipe's 3D world landmarks (metres, origin between the hips,
            MediaPipe's axes: x to the image right, y down, z away from the camera);
            NaN where not detected.
        detected: [T] bool, a person was found in the frame.
        image_size: (width, height) of the frames.
    """

    uv: np.ndarray
    confidence: np.ndarray
    world: np.ndarray
    detected: np.ndarray
    image_size: tuple[int, int]

    @property
    def num_frames(self) -> int:
        return int(self.uv.shape[0])

    def __post_init__(self):
        t = self.uv.shape[0]
        for name, arr, shp in (("uv", self.uv, (t, NUM_LANDMARKS, 2)),
                               ("confidence", self.confidence, (t, NUM_LANDMARKS)),
                               ("world", self.world, (t, NUM_LANDMARKS, 3)),
                               ("detected", self.detected, (t,))):
            if arr.shape != shp:
                raise ShapeError(f"Keypoints.{name}", str(list(shp)), arr.shape)


def detect_keypoints(frames: np.ndarray, min_confidence: float = 0.5,
                     model_complexity: int = 1) -> Keypoints:
    """Run MediaPipe Pose on a clip.

    Args:
        frames: [T, H, W, 3] uint8 RGB.
        min_confidence: MediaPipe's detection and tracking thresholds.
        model_complexity: 0 lite, 1 full (default), 2 heavy (bundled in 0.10.21 only for 0/1).
    Returns:
        :class:`Keypoints` in the frames' pixel frame.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ShapeError("frames", "[T, H, W, 3] uint8", frames.shape)
    import mediapipe as mp

    t, h, w = frames.shape[:3]
    uv = np.full((t, NUM_LANDMARKS, 2), np.nan)
    conf = np.zeros((t, NUM_LANDMARKS))
    world = np.full((t, NUM_LANDMARKS, 3), np.nan)
    detected = np.zeros(t, bool)
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=model_complexity,
                                smooth_landmarks=True, min_detection_confidence=min_confidence,
                                min_tracking_confidence=min_confidence) as pose:
        for i, frame in enumerate(frames):
            res = pose.process(np.ascontiguousarray(frame))
            if res.pose_landmarks is None:
                continue
            detected[i] = True
            lm = res.pose_landmarks.landmark
            uv[i] = [(p.x * w - 0.5, p.y * h - 0.5) for p in lm]
            conf[i] = [p.visibility * p.presence if p.HasField("presence") else p.visibility
                       for p in lm]
            if res.pose_world_landmarks is not None:
                world[i] = [(p.x, p.y, p.z) for p in res.pose_world_landmarks.landmark]
    return Keypoints(uv, np.clip(conf, 0.0, 1.0), world, detected, (w, h))


# --- where each landmark sits on the body model ---------------------------------------------


@dataclass
class LandmarkMap:
    """Each landmark as a blend of model joints and vertices, plus an offset that moves with one
    joint's frame:

    x_l = sum_j joint_weights[l, j] J_j + sum_v vertex_weights[l, v] V_v + R_c(l) offsets[l]

    where R_c(l) is the world rotation of joint ``carrier[l]``'s frame.

    Attributes:
        joint_weights: [33, J] weights on the model's joints.
        vertex_ids: [V'] the vertices used (pass them to ``BodyModel.forward(vertex_ids=...)``).
        vertex_weights: [33, V'] weights on those vertices (joint + vertex weights sum to 1).
        carrier: [33] joint whose frame carries each landmark's offset.
        offsets: [33, 3] offsets in the carrier joint's own frame (metres).
        names: the 33 landmark names.
    """

    joint_weights: torch.Tensor
    vertex_ids: torch.Tensor
    vertex_weights: torch.Tensor
    carrier: torch.Tensor
    offsets: torch.Tensor
    names: list[str]

    def apply(self, joints: torch.Tensor, vertices: torch.Tensor,
              joint_frames: torch.Tensor | None = None) -> torch.Tensor:
        """[T, 33, 3] landmark positions from posed joints [T, J, 3], vertices [T, V', 3] and
        joint frames [T, J, 4, 4] (needed when any offset is non-zero)."""
        x = (torch.einsum("lj,tjk->tlk", self.joint_weights.to(joints), joints)
             + torch.einsum("lv,tvk->tlk", self.vertex_weights.to(vertices), vertices))
        if joint_frames is None:
            if bool(self.offsets.abs().max() > 0):
                raise ArthoiError("LandmarkMap.apply needs joint_frames for its offsets")
            return x
        R = joint_frames[:, self.carrier, :3, :3]  # [T, 33, 3, 3]
        return x + (R @ self.offsets.to(R)[None, :, :, None])[..., 0]

    def from_output(self, out) -> torch.Tensor:
        """[T, 33, 3] landmarks of a :class:`BodyOutput` computed with ``vertex_ids``."""
        return self.apply(out.joints, out.vertices, out.joint_frames)


# Landmark offsets of Anny: landmark -> (carrier joint, offset in the rest pose's body axes:
# x = the person's left, y = backwards, z = up; metres). Measured with ``python -m
# arthoi.bench.body_fit calibrate`` against MediaPipe 0.10.21 on four generated scenes (cabinet,
# microwave, washing machine, box; seeds 101-104, 32 frames, 256 px, none of them the benchmark
# scenes), left and right pooled by mirror symmetry. MediaPipe's hips sit ~3 cm below and in
# front of Anny's hip joints, its knees and ankles ~2-3 cm above the joint heads, its heel above
# and behind the back of the sole; its shoulders ~3 cm inside the upper-arm heads.
_ANNY_OFFSETS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "nose": ("head", (-0.000, +0.015, +0.008)),
    "left_eye_inner": ("head", (+0.001, +0.017, -0.010)),
    "right_eye_inner": ("head", (-0.001, +0.017, -0.010)),
    "left_eye": ("head", (-0.008, +0.016, -0.009)),
    "right_eye": ("head", (+0.008, +0.016, -0.009)),
    "left_eye_outer": ("head", (-0.015, +0.013, -0.004)),
    "right_eye_outer": ("head", (+0.015, +0.013, -0.004)),
    "left_ear": ("head", (-0.050, -0.046, -0.003)),
    "right_ear": ("head", (+0.050, -0.046, -0.003)),
    "mouth_left": ("head", (-0.002, +0.015, +0.012)),
    "mouth_right": ("head", (+0.002, +0.015, +0.012)),
    "left_shoulder": ("upperarm01.L", (-0.028, +0.001, +0.008)),
    "right_shoulder": ("upperarm01.R", (+0.028, +0.001, +0.008)),
    "left_elbow": ("lowerarm01.L", (-0.023, -0.020, +0.019)),
    "right_elbow": ("lowerarm01.R", (+0.023, -0.020, +0.019)),
    "left_wrist": ("wrist.L", (-0.009, -0.007, -0.005)),
    "right_wrist": ("wrist.R", (+0.009, -0.007, -0.005)),
    "left_pinky": ("finger5-1.L", (-0.027, -0.001, +0.018)),
    "right_pinky": ("finger5-1.R", (+0.027, -0.001, +0.018)),
    "left_index": ("finger2-1.L", (-0.019, +0.028, -0.002)),
    "right_index": ("finger2-1.R", (+0.019, +0.028, -0.002)),
    "left_thumb": ("finger1-2.L", (+0.011, +0.008, -0.017)),
    "right_thumb": ("finger1-2.R", (-0.011, +0.008, -0.017)),
    "left_hip": ("root", (-0.001, -0.027, -0.028)),
    "right_hip": ("root", (+0.001, -0.027, -0.028)),
    "left_knee": ("lowerleg01.L", (-0.024, +0.003, +0.017)),
    "right_knee": ("lowerleg01.R", (+0.024, +0.003, +0.017)),
    "left_ankle": ("foot.L", (+0.003, -0.008, +0.032)),
    "right_ankle": ("foot.R", (-0.003, -0.008, +0.032)),
    "left_heel": ("foot.L", (+0.015, -0.020, +0.028)),
    "right_heel": ("foot.R", (-0.015, -0.020, +0.028)),
    "left_foot_index": ("foot.L", (-0.003, +0.021, +0.003)),
    "right_foot_index": ("foot.R", (+0.003, +0.021, +0.003)),
}


def landmark_map(body: BodyModel) -> LandmarkMap:
    """The landmark definitions for ``body`` (Anny or SMPL-X)."""
    if body.name == "anny":
        spec, carriers, offsets = _anny_spec(body), _anny_carriers(), _ANNY_OFFSETS
    elif body.name == "smplx":
        spec, carriers, offsets = _smplx_spec(), _smplx_carriers(), {}
    else:
        raise ArthoiError(f"no MediaPipe landmark map for body model {body.name!r}")
    jw = torch.zeros(NUM_LANDMARKS, len(body.joint_names), dtype=torch.float64)
    vids = sorted({v for items in spec.values() for kind, v, _ in items if kind == "v"})
    col = {v: i for i, v in enumerate(vids)}
    vw = torch.zeros(NUM_LANDMARKS, len(vids), dtype=torch.float64)
    for li, name in enumerate(LANDMARK_NAMES):
        for kind, key, wt in spec[name]:
            if kind == "j":
                jw[li, body.joint_index(key)] += wt
            else:
                vw[li, col[key]] += wt
    total = jw.sum(1) + vw.sum(1)
    if not torch.allclose(total, torch.ones_like(total)):
        raise ArthoiError("landmark blend weights must sum to 1")  # a bug in the specs below
    carrier = torch.tensor([body.joint_index(carriers[n]) for n in LANDMARK_NAMES])
    off = torch.zeros(NUM_LANDMARKS, 3, dtype=torch.float64)
    if offsets:
        # Offsets are given in rest-pose body axes; store them in each carrier's own frame.
        with torch.no_grad():
            rest = body.forward(body.zero_params(1)).joint_frames[0, :, :3, :3].double()
        for li, name in enumerate(LANDMARK_NAMES):
            if name in offsets:
                jname, d = offsets[name]
                if body.joint_index(jname) != int(carrier[li]):
                    raise ArthoiError(f"offset of {name} is carried by {jname}, expected "
                                      f"{carriers[name]}")
                off[li] = rest[carrier[li]].T @ torch.tensor(d, dtype=torch.float64)
    return LandmarkMap(jw.float(), torch.tensor(vids, dtype=torch.long), vw.float(), carrier,
                       off.float(), list(LANDMARK_NAMES))


def _anny_carriers() -> dict[str, str]:
    out = {n: "head" for n in LANDMARK_NAMES[:11]}
    for side, s in (("left", "L"), ("right", "R")):
        out |= {f"{side}_shoulder": f"upperarm01.{s}", f"{side}_elbow": f"lowerarm01.{s}",
                f"{side}_wrist": f"wrist.{s}", f"{side}_pinky": f"finger5-1.{s}",
                f"{side}_index": f"finger2-1.{s}", f"{side}_thumb": f"finger1-2.{s}",
                f"{side}_hip": "root", f"{side}_knee": f"lowerleg01.{s}",
                f"{side}_ankle": f"foot.{s}", f"{side}_heel": f"foot.{s}",
                f"{side}_foot_index": f"foot.{s}"}
    return out


def _smplx_carriers() -> dict[str, str]:
    out = {n: "head" for n in LANDMARK_NAMES[:11]}
    for side in ("left", "right"):
        out |= {f"{side}_shoulder": f"{side}_shoulder", f"{side}_elbow": f"{side}_elbow",
                f"{side}_wrist": f"{side}_wrist", f"{side}_pinky": f"{side}_pinky1",
                f"{side}_index": f"{side}_index1", f"{side}_thumb": f"{side}_thumb2",
                f"{side}_hip": "pelvis", f"{side}_knee": f"{side}_knee",
                f"{side}_ankle": f"{side}_ankle", f"{side}_heel": f"{side}_ankle",
                f"{side}_foot_index": f"{side}_ankle"}
    return out


def _smplx_spec() -> dict[str, list[tuple[str, object, float]]]:
    from arthoi.body.smplx_model import SMPLX_VERTEX_IDS as V

    j = lambda n, w=1.0: ("j", n, w)  # noqa: E731
    v = lambda n, w=1.0: ("v", V[n], w)  # noqa: E731
    spec = {"nose": [v("nose")], "left_ear": [v("left_ear")], "right_ear": [v("right_ear")]}
    for s in ("left", "right"):
        spec |= {
            f"{s}_eye": [v(f"{s}_eye")], f"{s}_eye_inner": [v(f"{s}_eye", 0.7), v("nose", 0.3)],
            f"{s}_eye_outer": [v(f"{s}_eye", 0.7), v(f"{s}_ear", 0.3)],
            f"mouth_{s}": [v("nose", 0.6), j("jaw", 0.4)],
            f"{s}_shoulder": [j(f"{s}_shoulder")], f"{s}_elbow": [j(f"{s}_elbow")],
            f"{s}_wrist": [j(f"{s}_wrist")], f"{s}_pinky": [j(f"{s}_pinky1")],
            f"{s}_index": [j(f"{s}_index1")], f"{s}_thumb": [j(f"{s}_thumb2")],
            f"{s}_hip": [j(f"{s}_hip")], f"{s}_knee": [j(f"{s}_knee")],
            f"{s}_ankle": [j(f"{s}_ankle")], f"{s}_heel": [v(f"{s}_heel")],
            f"{s}_foot_index": [v(f"{s}_big_toe")],
        }
    return spec


def _anny_spec(body: BodyModel) -> dict[str, list[tuple[str, object, float]]]:
    pts = anny_surface_points(body)
    j = lambda n, w=1.0: ("j", n, w)  # noqa: E731
    v = lambda n, w=1.0: ("v", pts[n], w)  # noqa: E731
    spec = {"nose": [v("nose")], "left_ear": [v("ear.L")], "right_ear": [v("ear.R")]}
    for s, side in (("L", "left"), ("R", "right")):
        spec |= {
            f"{side}_eye": [v(f"eye.{s}")],
            f"{side}_eye_inner": [v(f"eye_inner.{s}")],
            f"{side}_eye_outer": [v(f"eye_outer.{s}")],
            f"mouth_{side}": [v(f"mouth.{s}")],
            f"{side}_shoulder": [j(f"upperarm01.{s}")],
            f"{side}_elbow": [j(f"lowerarm01.{s}")],
            f"{side}_wrist": [j(f"wrist.{s}")],
            f"{side}_pinky": [j(f"finger5-1.{s}")],
            f"{side}_index": [j(f"finger2-1.{s}")],
            f"{side}_thumb": [j(f"finger1-2.{s}")],
            f"{side}_hip": [j(f"upperleg01.{s}")],
            f"{side}_knee": [j(f"lowerleg01.{s}")],
            f"{side}_ankle": [j(f"foot.{s}")],
            f"{side}_heel": [v(f"heel.{s}")],
            f"{side}_foot_index": [v(f"toe.{s}")],
        }
    return spec


_ANNY_POINTS: dict[int, dict[str, int]] = {}


def anny_surface_points(body: BodyModel) -> dict[str, int]:
    """Vertex ids of Anny's face and foot landmarks, found on the rest mesh.

    Found geometrically on the default-shape rest pose (z up, facing -y, left = +x) so no vertex
    number is hard-coded: the nose tip is the most forward head vertex near the mid-plane, the
    eyes the most forward skin points in front of the eye joints, the ears the outermost head
    vertices at eye height, the heel the back of the sole, the toe tip the front of the foot.
    """
    key = id(body)
    if key in _ANNY_POINTS:
        return _ANNY_POINTS[key]
    with torch.no_grad():
        out = body.forward(body.zero_params(1))
    V = out.vertices[0].double().numpy()
    J = out.joints[0].double().numpy()
    vj = body.vertex_joint()
    idx = body.joint_index
    head = np.isin(vj, [idx(n) for n in ("head", "neck03", "eye.L", "eye.R")])
    pts: dict[str, int] = {}

    def pick(mask: np.ndarray, score: np.ndarray) -> int:
        ids = np.nonzero(mask)[0]
        if len(ids) == 0:
            raise ArthoiError("cannot locate a landmark on the body mesh")
        return int(ids[np.argmin(score[ids])])

    pts["nose"] = pick(head & (np.abs(V[:, 0]) < 0.01) & (V[:, 2] < J[idx("eye.L"), 2]), V[:, 1])
    for s, sgn in (("L", 1.0), ("R", -1.0)):
        e = J[idx(f"eye.{s}")]
        near = head & (np.abs(V[:, 2] - e[2]) < 0.012)
        pts[f"eye.{s}"] = pick(near & (np.abs(V[:, 0] - e[0]) < 0.006), V[:, 1])
        pts[f"eye_inner.{s}"] = pick(near & (np.abs(V[:, 0] - (e[0] - sgn * 0.015)) < 0.005),
                                     V[:, 1])
        pts[f"eye_outer.{s}"] = pick(near & (np.abs(V[:, 0] - (e[0] + sgn * 0.018)) < 0.005),
                                     V[:, 1])
        behind = np.abs(V[:, 1] - e[1] - 0.07) < 0.03  # ears sit ~7 cm behind the eyes
        pts[f"ear.{s}"] = pick(head & (np.abs(V[:, 2] - e[2]) < 0.02) & behind, -sgn * V[:, 0])
        mouth_z = V[pts["nose"], 2] - 0.035
        pts[f"mouth.{s}"] = pick(head & (np.abs(V[:, 2] - mouth_z) < 0.006)
                                 & (np.abs(V[:, 0] - sgn * 0.022) < 0.006), V[:, 1])
        fv = body._vertices_of_joints(body.foot_joint_names(
            "left" if s == "L" else "right", all_joints=True))
        foot = np.zeros(len(V), bool)
        foot[fv] = True
        sole = foot & (V[:, 2] < V[fv, 2].min() + 0.02)
        fx = J[idx(f"foot.{s}"), 0]
        pts[f"heel.{s}"] = pick(sole & (np.abs(V[:, 0] - fx) < 0.02), -V[:, 1])
        pts[f"toe.{s}"] = pick(foot & (V[:, 2] < V[fv, 2].min() + 0.04), V[:, 1])
    _ANNY_POINTS[key] = pts
    return pts
