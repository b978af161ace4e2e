"""The scene folder (SPEC §2.1, format "arthoi.scene/1"): loading and validation.

Loading checks every field that later stages rely on and raises :class:`SceneError` naming the
file and the first problem. Paths inside scene.json are relative to the scene folder. Nothing in
``gt/`` is read here: the reconstruction never sees ground truth.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from arthoi.errors import SceneError

SCENE_FORMAT = "arthoi.scene/1"
BODY_MODELS = ("anny", "smplx")


@dataclass(frozen=True)
class Camera:
    """A static pinhole camera, OpenCV convention (x right, y down, z forward).

    Attributes:
        K: [3, 3] intrinsics in pixels.
        T_cw: [4, 4] world-to-camera rigid transform: x_cam = T_cw @ x_world.
        width, height: image size in pixels.
    """

    K: np.ndarray
    T_cw: np.ndarray
    width: int
    height: int

    @property
    def T_wc(self) -> np.ndarray:
        """[4, 4] camera-to-world transform."""
        R, t = self.T_cw[:3, :3], self.T_cw[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in the world frame."""
        return self.T_wc[:3, 3]

    def project(self, x_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project [..., 3] world points; returns pixels [..., 2] (u right, v down) and z [...]."""
        x = np.asarray(x_world, np.float64)
        xc = x @ self.T_cw[:3, :3].T + self.T_cw[:3, 3]
        z = xc[..., 2]
        uv = (xc @ self.K.T)[..., :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[..., None]
        return uv, z


@dataclass
class Scene:
    """A loaded, validated scene folder. Paths are absolute."""

    root: Path
    prompt: str
    fps: float
    camera: Camera
    floor_normal: np.ndarray
    floor_offset: float
    object_gaussians: Path
    object_mesh: Path | None
    video: Path
    human: dict[str, Any] | None
    environment: dict[str, Path] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    @property
    def has_human(self) -> bool:
        return self.human is not None


def _matrix(path: Path, value: Any, name: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(path, f"{name} must be a {shape[0]}x{shape[1]} matrix of numbers") from None
    if arr.shape != shape:
        raise SceneError(path, f"{name} must be {shape[0]}x{shape[1]}, got shape {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise SceneError(path, f"{name} contains non-finite values")
    return arr


def _rel_file(root: Path, json_path: Path, value: Any, name: str, must_exist: bool = True) -> Path:
    if not isinstance(value, str) or not value:
        raise SceneError(json_path, f"{name} must be a path relative to the scene folder")
    p = (root / value).resolve()
    if must_exist and not p.exists():
        raise SceneError(p, f"file named by {name} in scene.json does not exist")
    return p


def load_scene(folder: str | Path, check_files: bool = True) -> Scene:
    """Load and validate ``folder/scene.json``.

    Args:
        folder: the scene folder.
        check_files: also open the Gaussian PLY and probe the video (size and frame count).

    Raises:
        SceneError: naming the file and the first problem found.
    """
    root = Path(folder).resolve()
    if not root.is_dir():
        raise SceneError(root, "scene folder does not exist")
    jp = root / "scene.json"
    if not jp.is_file():
        raise SceneError(jp, "scene.json not found")
    try:
        raw = json.loads(jp.read_text())
    except json.JSONDecodeError as exc:
        raise SceneError(jp, f"invalid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(raw, dict):
        raise SceneError(jp, "top level must be a JSON object")
    for key in ("format", "prompt", "fps", "image_size", "camera", "object", "video"):
        if key not in raw:
            raise SceneError(jp, f"missing required field '{key}'")
    if raw["format"] != SCENE_FORMAT:
        raise SceneError(jp, f"format must be '{SCENE_FORMAT}', got {raw['format']!r}")
    if not isinstance(raw["prompt"], str):
        raise SceneError(jp, "prompt must be a string")
    fps = raw["fps"]
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not (0 < fps < 1000):
        raise SceneError(jp, f"fps must be a positive number, got {fps!r}")
    size = raw["image_size"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        raise SceneError(jp, f"image_size must be [width, height] positive integers, got {size!r}")
    width, height = size

    cam = raw["camera"]
    if not isinstance(cam, dict) or "K" not in cam or "T_cw" not in cam:
        raise SceneError(jp, "camera must be an object with 'K' and 'T_cw'")
    K = _matrix(jp, cam["K"], "camera.K", (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise SceneError(jp, "camera.K must have positive focal lengths and last row [0, 0, 1]")
    T_cw = _matrix(jp, cam["T_cw"], "camera.T_cw", (4, 4))
    R = T_cw[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise SceneError(jp, "camera.T_cw rotation block is not a proper rotation")
    if not np.allclose(T_cw[3], [0, 0, 0, 1]):
        raise SceneError(jp, "camera.T_cw last row must be [0, 0, 0, 1]")

    floor = raw.get("floor", {"normal": [0.0, 0.0, 1.0], "offset": 0.0})
    try:
        normal = np.asarray(floor["normal"], np.float64)
        offset = float(floor["offset"])
    except (KeyError, TypeError, ValueError):
        raise SceneError(jp, "floor must be {'normal': [3 numbers], 'offset': number}") from None
    if normal.shape != (3,) or not np.isfinite(normal).all() or np.linalg.norm(normal) < 1e-6:
        raise SceneError(jp, "floor.normal must be a non-zero 3-vector")
    if not math.isfinite(offset):
        raise SceneError(jp, "floor.offset must be finite")
    normal = normal / np.linalg.norm(normal)

    obj = raw["object"]
    if not isinstance(obj, dict) or "gaussians" not in obj:
        raise SceneError(jp, "object must be an object with a 'gaussians' path")
    gauss = _rel_file(root, jp, obj["gaussians"], "object.gaussians")
    mesh = _rel_file(root, jp, obj["mesh"], "object.mesh") if obj.get("mesh") else None

    env: dict[str, Path] = {}
    if raw.get("environment"):
        if not isinstance(raw["environment"], dict):
            raise SceneError(jp, "environment must be an object")
        for k in ("gaussians", "mesh"):
            if raw["environment"].get(k):
                env[k] = _rel_file(root, jp, raw["environment"][k], f"environment.{k}")

    human = raw.get("human")
    if human is not None:
        if not isinstance(human, dict):
            raise SceneError(jp, "human must be an object or absent")
        model = human.get("model", "anny")
        if model not in BODY_MODELS:
            raise SceneError(jp, f"human.model must be one of {list(BODY_MODELS)}, got {model!r}")

    video = _rel_file(root, jp, raw["video"], "video")
    scene = Scene(
        root=root, prompt=raw["prompt"], fps=float(fps),
        camera=Camera(K=K, T_cw=T_cw, width=width, height=height),
        floor_normal=normal, floor_offset=offset, object_gaussians=gauss, object_mesh=mesh,
        video=video, human=human, environment=env, raw=raw,
    )
    if check_files:
        from arthoi.scene.gaussians import read_gaussians_ply
        from arthoi.scene.video import video_info

        read_gaussians_ply(gauss)
        n, w, h = video_info(video)
        if (w, h) != (width, height):
            raise SceneError(video, f"video is {w}x{h} but scene.json image_size is {width}x{height}")
        if n < 2:
            raise SceneError(video, f"video has {n} frame; at least 2 are needed")
    return scene
