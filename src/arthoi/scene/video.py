"""Video and image-sequence I/O. Frames are [T, H, W, 3] uint8 RGB."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arthoi.errors import SceneError
from arthoi.io import atomic_path

_IMAGE_EXTS = (".png", ".jpg", ".jpeg")


def write_video(path: str | Path, frames: np.ndarray, fps: float, crf: int = 12) -> None:
    """Write an H.264 mp4 (yuv420p, near-lossless at the default crf) atomically."""
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    with atomic_path(path) as tmp:
        writer = imageio.get_writer(
            str(tmp), format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1,
            ffmpeg_params=["-crf", str(crf), "-preset", "medium"], pixelformat="yuv420p",
        )
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()


def read_video(path: str | Path) -> np.ndarray:
    """Read an mp4 (or any ffmpeg-readable file) or a folder of numbered PNG/JPEG frames."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_EXTS)
        if not files:
            raise SceneError(path, "frame folder holds no PNG/JPEG images")
        frames = [np.asarray(imageio.imread(p))[..., :3] for p in files]
        shapes = {f.shape for f in frames}
        if len(shapes) != 1:
            raise SceneError(path, f"frames differ in size: {sorted(shapes)}")
        return np.stack(frames)
    if not path.is_file():
        raise SceneError(path, "video file not found")
    try:
        reader = imageio.get_reader(str(path), format="FFMPEG")
        frames = [np.asarray(f)[..., :3] for f in reader]
        reader.close()
    except Exception as exc:
        raise SceneError(path, f"cannot decode video ({exc})") from None
    if not frames:
        raise SceneError(path, "video has no frames")
    return np.stack(frames)


def video_info(path: str | Path) -> tuple[int, int, int]:
    """(frame count, width, height) without decoding the whole video where possible."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.is_dir():
        frames = read_video(path)
        return len(frames), frames.shape[2], frames.shape[1]
    if not path.is_file():
        raise SceneError(path, "video file not found")
    try:
        reader = imageio.get_reader(str(path), format="FFMPEG")
        w, h = reader.get_meta_data()["size"]
        n = reader.count_frames()
        reader.close()
    except Exception as exc:
        raise SceneError(path, f"cannot decode video ({exc})") from None
    if n <= 0:
        raise SceneError(path, "video has no frames")
    return n, int(w), int(h)


def write_mask_png(path: str | Path, mask: np.ndarray) -> None:
    """Write a boolean [H, W] mask as a 0/255 8-bit PNG."""
    import imageio.v2 as imageio

    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, (np.asarray(mask, bool) * 255).astype(np.uint8), format="PNG")


def read_mask_png(path: str | Path) -> np.ndarray:
    import imageio.v2 as imageio

    path = Path(path)
    if not path.is_file():
        raise SceneError(path, "mask file not found")
    img = np.asarray(imageio.imread(path))
    if img.ndim == 3:
        img = img[..., 0]
    return img > 127


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> None:
    """Write camera z-depth [H, W] in metres as a 16-bit PNG in millimetres (0 = no surface)."""
    import imageio.v2 as imageio

    mm = np.clip(np.round(np.asarray(depth_m) * 1000.0), 0, 65535).astype(np.uint16)
    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, mm, format="PNG")


def read_depth_png(path: str | Path) -> np.ndarray:
    import imageio.v2 as imageio

    return np.asarray(imageio.imread(path)).astype(np.float32) / 1000.0
