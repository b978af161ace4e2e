"""The Stage II benchmark's store of Stage I results: reused only while nothing it depends on
changed."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from arthoi.bench.stage1_cache import _STAGE2_ONLY, Stage1Cache, cache_key, code_hash
from arthoi.config import Config


def _scene(tmp_path: Path) -> Path:
    d = tmp_path / "cabinet_0"
    for rel, text in [("scene.json", "{}"), ("object/mesh.obj", "v 0 0 0"),
                      ("gt/human.npz", "truth"), ("priors/tracks-1.npz", "cached")]:
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text(text)
    return d


def test_the_key_follows_the_scene_the_settings_and_the_code(tmp_path):
    d = _scene(tmp_path)
    cfg = Config()
    key = cache_key(d, cfg, "code")
    assert cache_key(d, Config(), "code") == key
    # Stage II's settings, the truth and the perception cache do not enter it...
    cfg.stage2.w_contact += 1.0
    assert cache_key(d, cfg, "code") == key
    (d / "gt/human.npz").write_text("other truth")
    (d / "priors/tracks-2.npz").write_text("more")
    assert cache_key(d, cfg, "code") == key
    # ...Stage I's settings, the scene's files and the code do.
    cfg.stage1.tau_f *= 2
    assert cache_key(d, cfg, "code") != key
    assert cache_key(d, Config(), "other code") != key
    (d / "object/mesh.obj").write_text("v 0 0 1")
    assert cache_key(d, Config(), "code") != key


def test_the_code_hash_leaves_out_stage2_modules_that_exist():
    import arthoi

    root = Path(arthoi.__file__).parent
    assert all((root / rel).exists() for rel in _STAGE2_ONLY)
    assert code_hash() == code_hash()


def test_results_round_trip(tmp_path):
    d = _scene(tmp_path)
    cfg = Config()
    cache = Stage1Cache(tmp_path / "cache")
    assert cache.load_stage1(d, cfg) is None and cache.load_joint_optimisation(d, cfg) is None
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    result = SimpleNamespace(labels=np.array([True, False, True]),
                             joint=SimpleNamespace(type="prismatic", poses=poses))
    cache.save_stage1(d, cfg, result, {"rotation_error_deg": 0.0, "axis": np.ones(3)})
    kept, metrics = cache.load_stage1(d, cfg)
    assert kept.labels.dtype == bool and kept.labels.tolist() == [True, False, True]
    assert kept.joint.type == "prismatic"
    np.testing.assert_array_equal(kept.joint.poses, poses)
    assert metrics == {"rotation_error_deg": 0.0, "axis": [1.0, 1.0, 1.0]}
    # A refusal is kept as one.
    other = Config()
    other.stage1.tau_f *= 2
    cache.save_stage1(d, other, error="no motion")
    assert cache.load_stage1(d, other) == (None, "no motion")
    offsets = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.02, 0.0, 0.0]])
    cache.save_joint_optimisation(d, cfg, {"offsets": offsets, "rotation_error_deg": 3.4,
                                           "time_s": 60.0})
    jo = cache.load_joint_optimisation(d, cfg)
    assert jo["rotation_error_deg"] == 3.4 and jo["time_s"] == 60.0
    np.testing.assert_array_equal(jo["offsets"], offsets)
    # Without a folder nothing is kept.
    none = Stage1Cache(None)
    none.save_stage1(d, cfg, result, {})
    assert none.load_stage1(d, cfg) is None


def test_joint_optimisation_metrics_move_the_initial_motion_by_the_offsets():
    from arthoi.bench.stage2 import joint_optimisation_metrics

    seen = {}

    def metrics(body, V, J):
        seen["V"], seen["J"] = V, J
        return {"contact_pct": 50.0}

    ref = SimpleNamespace(joints=np.zeros((2, 4, 3)), vertices=np.ones((2, 5, 3)),
                          metrics=metrics)
    m = joint_optimisation_metrics(ref, None, {"offsets": [[0, 0, 0], [0.1, 0, 0]],
                                               "rotation_error_deg": 2.0, "time_s": 9.0})
    assert m == {"contact_pct": 50.0, "rotation_error_deg": 2.0, "time_s": 9.0}
    np.testing.assert_allclose(seen["J"][1], [[0.1, 0, 0]] * 4)
    np.testing.assert_allclose(seen["V"][0], np.ones((5, 3)))
    assert joint_optimisation_metrics(ref, None, {"error": "no motion", "time_s": 1.0}) == {
        "error": "no motion", "time_s": 1.0}
