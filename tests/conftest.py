import json
import os
import sys

import numpy as np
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
    # Every file the run with gt/ present opens or lists under gt/ (an audit hook cannot be
    # removed: it records only while the flag is set).
    gt = str(scene / "gt")
    _GT_READS.clear()
    _WATCH[0] = gt
    try:
        run_scene(scene, root / "with_gt", log=lambda *a: None)
    finally:
        _WATCH[0] = None
    (root / "with_gt" / "gt_reads.json").write_text(json.dumps(_GT_READS))
    shutil.rmtree(scene / "gt")
    run_scene(scene, root / "run", log=lambda *a: None)
    return root / "run"


_WATCH: list = [None]
_GT_READS: list = []


def _audit(event, args):
    if _WATCH[0] and event in ("open", "os.listdir", "os.scandir") and args and \
            str(args[0]).startswith(_WATCH[0]):
        _GT_READS.append(str(args[0]))


sys.addaudithook(_audit)


# --- a synthetic SMPL-X model file (the licensed one is not available) -------------------

SMPLX_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15,
                 15, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38, 21, 40, 41, 21,
                 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53]


# A crude humanoid skeleton in SMPL-X's canonical frame (y up, facing +z, left = +x), T-pose.
_SMPLX_JOINTS = {
    "pelvis": (0, 0, 0), "left_hip": (0.09, -0.08, 0), "right_hip": (-0.09, -0.08, 0),
    "spine1": (0, 0.1, -0.01), "left_knee": (0.1, -0.48, 0.01), "right_knee": (-0.1, -0.48, 0.01),
    "spine2": (0, 0.24, -0.01), "left_ankle": (0.1, -0.88, -0.02),
    "right_ankle": (-0.1, -0.88, -0.02), "spine3": (0, 0.36, -0.01),
    "left_foot": (0.11, -0.93, 0.1), "right_foot": (-0.11, -0.93, 0.1), "neck": (0, 0.55, -0.02),
    "left_collar": (0.07, 0.48, 0), "right_collar": (-0.07, 0.48, 0), "head": (0, 0.65, 0.01),
    "left_shoulder": (0.17, 0.5, -0.01), "right_shoulder": (-0.17, 0.5, -0.01),
    "left_elbow": (0.44, 0.5, -0.02), "right_elbow": (-0.44, 0.5, -0.02),
    "left_wrist": (0.7, 0.5, -0.01), "right_wrist": (-0.7, 0.5, -0.01), "jaw": (0, 0.6, 0.05),
    "left_eye_smplhf": (0.03, 0.68, 0.08), "right_eye_smplhf": (-0.03, 0.68, 0.08),
}


def write_synthetic_smplx(path, seed=0, n_v=10475, n_f=20908, n_betas=20):
    """A synthetic SMPL-X model file (the licensed one is not available): the real vertex count
    and keys, a crude humanoid (one vertex exactly at each joint for the regressor, the rest
    scattered around their joint and rigidly skinned to it; the face, heel and toe vertices
    that ``smplx`` and our landmark map use put where they belong), random shape directions
    and pose blend shapes on a fifth of the vertices."""
    from arthoi.body.smplx_model import SMPLX_JOINT_NAMES, SMPLX_VERTEX_IDS

    rng = np.random.default_rng(seed)
    J = len(SMPLX_JOINT_NAMES)
    pos = np.zeros((J, 3))
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        if name in _SMPLX_JOINTS:
            pos[j] = _SMPLX_JOINTS[name]
        else:  # finger joints: along the arm beyond the wrist
            side = 1.0 if name.startswith("left") else -1.0
            finger = ("index", "middle", "pinky", "ring", "thumb").index(name.split("_")[1][:-1])
            k = int(name[-1])
            pos[j] = (side * (0.72 + 0.025 * k), 0.5, 0.03 - 0.015 * finger)
    owner = rng.integers(0, J, n_v)
    owner[:J] = np.arange(J)
    v = pos[owner] + rng.normal(0, 0.03, (n_v, 3))
    v[:J] = pos
    ids = SMPLX_VERTEX_IDS
    idx = SMPLX_JOINT_NAMES.index
    special = {"nose": ("head", (0, -0.02, 0.1)), "left_eye": ("head", (0.03, 0.03, 0.09)),
               "right_eye": ("head", (-0.03, 0.03, 0.09)), "left_ear": ("head", (0.08, 0.01, 0)),
               "right_ear": ("head", (-0.08, 0.01, 0)),
               "left_heel": ("left_ankle", (0, -0.06, -0.05)),
               "right_heel": ("right_ankle", (0, -0.06, -0.05)),
               "left_big_toe": ("left_foot", (-0.02, -0.02, 0.07)),
               "right_big_toe": ("right_foot", (0.02, -0.02, 0.07))}
    for key, (joint, off) in special.items():
        owner[ids[key]] = idx(joint)
        v[ids[key]] = pos[idx(joint)] + off
    reg = np.zeros((J, n_v))
    reg[np.arange(J), np.arange(J)] = 1.0
    w = np.zeros((n_v, J))
    w[np.arange(n_v), owner] = 1.0
    posedirs = np.zeros((n_v, 3, 9 * (J - 1)))
    posedirs[J::5] = rng.normal(0, 0.002, posedirs[J::5].shape)
    shapedirs = rng.normal(0, 0.002, (n_v, 3, n_betas))
    kintree = np.stack([np.array(SMPLX_PARENTS) % 2 ** 32, np.arange(J)]).astype(np.int64)
    np.savez(path, v_template=v, f=rng.integers(0, n_v, (n_f, 3)).astype(np.int32),
             shapedirs=shapedirs, posedirs=posedirs, J_regressor=reg, weights=w,
             kintree_table=kintree, hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
             hands_meanl=rng.normal(0, 0.2, 45), hands_meanr=rng.normal(0, 0.2, 45),
             lmk_faces_idx=rng.integers(0, n_f, 51),
             lmk_bary_coords=rng.dirichlet(np.ones(3), 51))
    return path


@pytest.fixture(scope="session")
def smplx_file(tmp_path_factory):
    return write_synthetic_smplx(tmp_path_factory.mktemp("smplx") / "SMPLX_NEUTRAL.npz")


@pytest.fixture(scope="session")
def smplx_body(smplx_file):
    from arthoi.body.smplx_model import SmplxBody

    return SmplxBody(smplx_file.parent)  # a folder: SMPLX_NEUTRAL.npz inside
