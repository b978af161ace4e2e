import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory):
    """One small generated scene (32 frames, the shortest recommended clip; 256 px), shared by
    the tests that read it."""
    from arthoi.config import GenerateConfig
    from arthoi.priors.procedural.generator import generate_scene

    out = tmp_path_factory.mktemp("scenes") / "cabinet"
    result = generate_scene("Open the cabinet.", out, seed=1,
                            config=GenerateConfig(frames=32, size=256, ik_iterations=120))
    return result


@pytest.fixture(scope="session")
def body():
    from arthoi.priors.procedural.generator import _body_model

    return _body_model("anny")
