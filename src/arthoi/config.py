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
    max_reach_m: float = 0.56
    """Farthest shoulder-to-handle distance the script asks of a 1.7 m person (arm plus lean;
    scaled by stature). Joint ranges the person cannot follow with planted feet shrink."""
    strict: bool = False
    """Fail instead of writing a scene whose motion misses the contact/penetration tolerances
    (the scene's gt/meta.json records the measured quality either way)."""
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


@dataclass
class Config:
    """The whole run configuration."""

    generate: GenerateConfig = field(default_factory=GenerateConfig)

    def to_dict(self) -> dict:
        return asdict(self)
