"""arthoi: articulated human-object interaction by 4D reconstruction from a video prior.

Importing the package is cheap: heavy backends (Anny, MediaPipe, pyrender, gsplat) load lazily
inside the functions that need them.
"""

__version__ = "0.1.0"

from arthoi.errors import ArthoiError, PromptError, SceneError, ShapeError  # noqa: E402

__all__ = ["ArthoiError", "PromptError", "SceneError", "ShapeError", "__version__"]
