"""Body models behind one interface (Anny by default; SMPL-X when the user supplies files)."""

from arthoi.body.base import BodyModel, BodyOutput, BodyParams

__all__ = ["BodyModel", "BodyOutput", "BodyParams", "load_body_model"]


def load_body_model(name: str = "anny", **kwargs) -> BodyModel:
    """Instantiate a body model by name. ``anny`` needs no files; ``smplx`` needs
    ``model_path`` (the user's SMPLX_{GENDER}.npz or its folder; see
    :class:`arthoi.body.smplx_model.SmplxBody`)."""
    if name == "anny":
        from arthoi.body.anny_model import AnnyBody

        return AnnyBody(**kwargs)
    from arthoi.errors import ArthoiError

    if name == "smplx":
        if not kwargs.get("model_path"):
            raise ArthoiError("the smplx body model needs model_path: the folder or file of "
                              "the SMPL-X model (SMPLX_NEUTRAL.npz), which arthoi never downloads")
        from arthoi.body.smplx_model import SmplxBody

        return SmplxBody(**kwargs)
    raise ArthoiError(f"unknown body model {name!r}; supported: anny, smplx")
