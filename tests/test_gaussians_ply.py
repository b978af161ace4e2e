import numpy as np
import pytest

from arthoi.errors import SceneError
from arthoi.scene.gaussians import SH_C0, Gaussians, read_gaussians_ply, write_gaussians_ply


def _random(n=50, k=3, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Gaussians(rng.normal(size=(n, 3)).astype(np.float32), q.astype(np.float32),
                     rng.normal(size=(n, 3)).astype(np.float32) - 4,
                     rng.normal(size=n).astype(np.float32),
                     rng.normal(size=(n, 3)).astype(np.float32),
                     rng.normal(size=(n, k, 3)).astype(np.float32))


def test_round_trip(tmp_path):
    g = _random()
    write_gaussians_ply(tmp_path / "g.ply", g)
    h = read_gaussians_ply(tmp_path / "g.ply")
    for a, b in [(g.means, h.means), (g.quats, h.quats), (g.log_scales, h.log_scales),
                 (g.opacity_logits, h.opacity_logits), (g.sh_dc, h.sh_dc), (g.sh_rest, h.sh_rest)]:
        assert np.allclose(a, b, atol=1e-6)


def test_reference_layout(tmp_path):
    """Property names and f_rest channel-major order of the reference 3DGS trainer."""
    from plyfile import PlyData

    g = _random(n=2, k=3)
    write_gaussians_ply(tmp_path / "g.ply", g)
    v = PlyData.read(str(tmp_path / "g.ply"))["vertex"].data
    names = v.dtype.names
    assert names[:9] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    assert names[-8:] == ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1",
                          "rot_2", "rot_3")
    # f_rest_0..2 are the red channel's three coefficients, f_rest_3 starts green.
    assert np.isclose(v["f_rest_1"][0], g.sh_rest[0, 1, 0])
    assert np.isclose(v["f_rest_3"][0], g.sh_rest[0, 0, 1])


def test_colors_from_sh():
    g = Gaussians.from_colors(np.zeros((1, 3)), [[1, 0, 0, 0]], [[0.01] * 3], [0.5],
                              [[0.2, 0.5, 0.9]])
    assert np.allclose(g.colors, [[0.2, 0.5, 0.9]], atol=1e-6)
    assert np.allclose(g.sh_dc * SH_C0 + 0.5, [[0.2, 0.5, 0.9]], atol=1e-6)
    assert np.allclose(g.opacities, 0.5) and np.allclose(g.scales, 0.01)


def test_bad_files(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        read_gaussians_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_text("hello")
    with pytest.raises(SceneError, match="junk.ply: not a readable PLY"):
        read_gaussians_ply(tmp_path / "junk.ply")
    import trimesh

    trimesh.creation.box().export(tmp_path / "mesh.ply")
    with pytest.raises(SceneError, match="missing properties"):
        read_gaussians_ply(tmp_path / "mesh.ply")
    g = _random()
    g.means[3, 1] = np.nan
    write_gaussians_ply(tmp_path / "nan.ply", g)
    with pytest.raises(SceneError, match="non-finite means .first at index 3"):
        read_gaussians_ply(tmp_path / "nan.ply")
