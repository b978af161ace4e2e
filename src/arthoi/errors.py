"""The project's exception types. The CLI turns each into one line and a non-zero exit."""

from __future__ import annotations

from pathlib import Path


class ArthoiError(Exception):
    """Base class of every error the CLI reports as one line, without a traceback."""


class SceneError(ArthoiError, ValueError):
    """A scene folder (or a file in it) is missing, malformed or inconsistent.

    The message always starts with the offending path so the user knows which file to fix.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class PromptError(ArthoiError, ValueError):
    """A prompt names no supported object or action."""


class ShapeError(ArthoiError, ValueError):
    """A tensor argument has the wrong shape."""

    def __init__(self, name: str, expected: str, actual: tuple[int, ...]):
        self.name, self.expected, self.actual = name, expected, tuple(actual)
        super().__init__(f"{name} must have shape {expected}, got {list(self.actual)}")


class GenerationError(ArthoiError, RuntimeError):
    """The procedural generator could not make a scene that meets its own quality checks."""
