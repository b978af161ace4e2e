"""Body models behind one interface (Anny by default; SMPL-X when the user supplies files)."""

from arthoi.body.base import BodyModel, BodyOutput, BodyParams

__all__ = ["BodyModel", "BodyOutput", "BodyParams", "load_body_model"]


def load_body_model(name: str = "anny", **kwargs) -> BodyModel:
    """Instantiate a body model by name. ``anny`` needs no files."""
    if name == "anny":
        from arthoi.body.anny_model import AnnyBody

        return AnnyBody(**kwargs)
    from arthoi.errors import ArthoiError

    raise ArthoiError(f"unknown body model {name!r}; supported: anny")
