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
def fridge_scene(tmp_path_factory):
    """A small fridge scene (32 frames, 256 px) whose door swings through a wide arc in the
    image: the Stage I end-to-end test. (The cabinet scene above shows its door nearly
    edge-on, moving a few pixels: too little motion to reconstruct, see docs/bench_stage1.md.)"""
    from arthoi.config import GenerateConfig
    from arthoi.priors.procedural.generator import generate_scene

    out = tmp_path_factory.mktemp("scenes") / "fridge"
    return generate_scene("Open the fridge.", out, seed=0,
                          config=GenerateConfig(frames=32, size=256, ik_iterations=120))


@pytest.fixture(scope="session")
def body():
    from arthoi.priors.procedural.generator import _body_model

    return _body_model("anny")


@pytest.fixture(scope="session")
def fridge_run(fridge_scene, tmp_path_factory):
    """``arthoi run`` (both stages) on a copy of the fridge scene with gt/ deleted; the same
    run with gt/ present sits beside it in ``with_gt``. Both read the observations from the
    scene's cache (computed first), so their inputs are bit-identical and any difference
    could only come from gt/."""
    import shutil

    from arthoi.config import Config
    from arthoi.perception.observe import observe
    from arthoi.run import run_scene
    from arthoi.scene.format import load_scene

    root = tmp_path_factory.mktemp("runs")
    scene = root / "scene"
    shutil.copytree(fridge_scene.root, scene)
    observe(load_scene(scene), Config())
    run_scene(scene, root / "with_gt", log=lambda *a: None)
    shutil.rmtree(scene / "gt")
    run_scene(scene, root / "run", log=lambda *a: None)
    return root / "run"
