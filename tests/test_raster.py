"""The Gaussian rasteriser: fast tile path vs the dense reference (outputs and gradients),
fp64 gradcheck, conventions, batching over cameras, bad input, the optional gsplat backend."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from arthoi.errors import ArthoiError, ShapeError
from arthoi.render import (project_gaussians, rasterize_gaussians,
                           rasterize_gaussians_reference)
from arthoi.render.gaussians import ALPHA_MAX, ALPHA_MIN, SH_C0, T_MIN

PARAMS = ("means", "quats", "scales", "opacities", "colors", "T_cw")


def _scene(n=160, w=37, h=29, dtype=torch.float64, seed=0, sh=0):
    """A cluttered scene that exercises every cut-off: tiny and large, elongated Gaussians,
    opacities at 1 (alpha clamp) and near 1/255, an opaque stack in the middle (early
    termination), some behind the camera and some off-screen."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    means = torch.cat([(r(n, 3) - 0.5) * torch.tensor([2.4, 2.0, 1.5], dtype=dtype)
                       + torch.tensor([0.0, 0.0, 2.5], dtype=dtype),
                       torch.tensor([[0.0, 0.0, -1.0], [5.0, 0.0, 2.0]], dtype=dtype)])
    stack = torch.zeros(12, 3, dtype=dtype)
    stack[:, 2] = torch.linspace(1.5, 3.0, 12, dtype=dtype)
    means = torch.cat([means, stack])
    m = len(means)
    quats = torch.randn(m, 4, generator=g, dtype=dtype)
    scales = 0.004 * torch.exp(3.5 * r(m, 3))  # 4 mm .. 13 cm, strongly anisotropic
    scales[-12:] = 0.12
    opac = 0.02 + 0.98 * r(m)
    opac[:8] = 1.0
    scales[:3] = 0.4  # wide and opaque: alpha clamps at 0.99 near their centres
    opac[8:12] = 0.006
    opac[-12:] = 0.95
    colors = r(m, (sh + 1) ** 2, 3) if sh else r(m, 3)
    K = torch.tensor([[40.0, 0, w / 2 + 0.3], [0, 42.0, h / 2 - 0.2], [0, 0, 1]], dtype=dtype)
    a = 0.1
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                              [-math.sin(a), 0, math.cos(a)]], dtype=dtype)
    T[:3, 3] = torch.tensor([0.05, -0.03, 0.1], dtype=dtype)
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors, K=K,
                T_cw=T, width=w, height=h)


def _loss(out, seed=1):
    g = torch.Generator().manual_seed(seed)
    w = [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in (out.rgb, out.alpha,
                                                                    out.depth)]
    return (out.rgb * w[0]).sum() + (out.alpha * w[1]).sum() + (out.depth * w[2]).sum()


def _grads(render, sc, bg, **kw):
    sc = {k: (v.detach().clone().requires_grad_() if k in PARAMS else v) for k, v in sc.items()}
    out = render(**sc, background=bg, **kw)
    grads = torch.autograd.grad(_loss(out), [sc[k] for k in PARAMS])
    return out, dict(zip(PARAMS, grads))


@pytest.mark.parametrize("tile", [4, 8, 16])
def test_matches_reference_fp64(tile):
    sc = _scene()
    bg = torch.tensor([0.2, 0.5, 0.7], dtype=torch.float64)
    fast, gf = _grads(rasterize_gaussians, sc, bg, tile_size=tile, backend="torch")
    ref, gr = _grads(rasterize_gaussians_reference, sc, bg)
    # The scene really reaches the cut-offs: saturated pixels, clamped alphas, empty pixels.
    assert ref.alpha.max() > 1 - 1e-3 and (ref.alpha == 0).any()
    raw = _raw_alphas(sc)
    assert (raw > ALPHA_MAX).any() and ((raw > 0.5 * ALPHA_MIN) & (raw < ALPHA_MIN)).any()
    for k in ("rgb", "alpha", "depth"):
        torch.testing.assert_close(getattr(fast, k), getattr(ref, k), atol=1e-5, rtol=0)
        torch.testing.assert_close(getattr(fast, k), getattr(ref, k), atol=1e-10, rtol=1e-10)
    for k in PARAMS:
        assert gr[k].abs().max() > 0, k
        torch.testing.assert_close(gf[k], gr[k], atol=1e-9 * gr[k].abs().max(), rtol=1e-7)


@pytest.mark.parametrize("keep_bytes,block_elems", [(0, 1 << 21), (1 << 29, 3000)])
def test_memory_saving_paths_match(monkeypatch, keep_bytes, block_elems):
    """The backward recomputing blocks (when keeping them would exceed the memory cap) and tiny
    blocks (one tile each) give the same results as the default path."""
    from arthoi.render import gaussians as G

    sc = _scene(n=120)
    bg = torch.tensor([0.2, 0.5, 0.7], dtype=torch.float64)
    out0, g0 = _grads(rasterize_gaussians, sc, bg)
    monkeypatch.setattr(G, "_KEEP_BYTES", keep_bytes)
    monkeypatch.setattr(G, "_BLOCK_ELEMS", block_elems)
    out1, g1 = _grads(rasterize_gaussians, sc, bg)
    torch.testing.assert_close(out1.rgb, out0.rgb, atol=1e-12, rtol=1e-12)
    for k in PARAMS:
        torch.testing.assert_close(g1[k], g0[k], atol=1e-12 * g0[k].abs().max(), rtol=1e-10)


def test_intrinsics_gradients_match_reference():
    sc = _scene(n=60)
    K = sc["K"].clone().requires_grad_()
    (g_fast,) = torch.autograd.grad(_loss(rasterize_gaussians(**dict(sc, K=K))), K)
    (g_ref,) = torch.autograd.grad(_loss(rasterize_gaussians_reference(**dict(sc, K=K))), K)
    pinhole = [(0, 0), (1, 1), (0, 2), (1, 2)]  # fx, fy, cx, cy (the other entries are fixed)
    for i, j in pinhole:
        torch.testing.assert_close(g_fast[i, j], g_ref[i, j], atol=1e-9, rtol=1e-7)


def test_matches_reference_fp32_bench_scene():
    from arthoi.bench.raster import make_bench_scene

    sc = make_bench_scene(3000, 64)
    bg = torch.tensor([0.1, 0.1, 0.1])
    fast, gf = _grads(rasterize_gaussians, sc, bg)
    ref, gr = _grads(rasterize_gaussians_reference, sc, bg)
    assert 0.25 < (fast.alpha > 0.5).float().mean() < 0.75  # "an object covering ~half"
    torch.testing.assert_close(fast.rgb, ref.rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.alpha, ref.alpha, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.depth, ref.depth, atol=3e-5, rtol=0)  # metres, z ~ 2
    for k in PARAMS:
        torch.testing.assert_close(gf[k], gr[k], atol=1e-4 * gr[k].abs().max(), rtol=1e-3)


@pytest.mark.parametrize("sh", [1, 2, 3])
def test_sh_colors_match_reference(sh):
    sc = _scene(n=60, sh=sh)
    bg = torch.tensor([0.0, 0.3, 0.0], dtype=torch.float64)
    fast, gf = _grads(rasterize_gaussians, sc, bg)
    ref, gr = _grads(rasterize_gaussians_reference, sc, bg)
    torch.testing.assert_close(fast.rgb, ref.rgb, atol=1e-10, rtol=1e-10)
    for k in PARAMS:
        torch.testing.assert_close(gf[k], gr[k], atol=1e-9 * gr[k].abs().max(), rtol=1e-7)


def test_sh_degree0_is_rgb():
    sc = _scene(n=40)
    rgb = rasterize_gaussians(**sc).rgb
    sh = dict(sc, colors=((sc["colors"] - 0.5) / SH_C0)[:, None, :])
    torch.testing.assert_close(rasterize_gaussians(**sh).rgb, rgb)


def _d2(sc):
    """[pixels, N] squared Mahalanobis distances of pixel centres to visible Gaussians."""
    p = project_gaussians(sc["means"], sc["quats"], sc["scales"], sc["K"][None],
                          sc["T_cw"][None], sc["width"], sc["height"])
    jj, ii = torch.meshgrid(torch.arange(sc["width"]), torch.arange(sc["height"]), indexing="xy")
    d = torch.stack([jj, ii], -1).reshape(-1, 1, 2).to(p.means2d) - p.means2d[0][None]
    a, b, c = p.conics[0].unbind(-1)
    d2 = a * d[..., 0] ** 2 + 2 * b * d[..., 0] * d[..., 1] + c * d[..., 1] ** 2
    return d2[:, p.visible[0]], sc["opacities"][p.visible[0]]


def _raw_alphas(sc):
    d2, o = _d2(sc)
    return o * torch.exp(-0.5 * d2)


def _cutoff_margins(sc):
    """Smallest relative distance of any pixel-Gaussian pair to a hard cut-off (fp64)."""
    ref = rasterize_gaussians_reference(**sc)
    d2, o = _d2(sc)
    raw = o * torch.exp(-0.5 * d2)
    return dict(sigma=((d2 - 9).abs() / 9).min(), alpha_min=((raw - ALPHA_MIN).abs() / ALPHA_MIN)
                .min(), alpha_max=((raw - ALPHA_MAX).abs()).min(),
                T=((1 - ref.alpha) / T_MIN).log().abs().min())


def _gradcheck_scene(partial: bool):
    g = torch.Generator().manual_seed(3 if partial else 2)
    dt = torch.float64
    n = 4
    means = torch.tensor([[0.0, 0.0, 2.0]], dtype=dt) + 0.15 * torch.randn(n, 3, generator=g,
                                                                          dtype=dt)
    scales = (0.05 if partial else 0.5) * (1 + torch.rand(n, 3, generator=g, dtype=dt))
    return dict(means=means, quats=torch.randn(n, 4, generator=g, dtype=dt), scales=scales,
                opacities=0.2 + 0.5 * torch.rand(n, generator=g, dtype=dt),
                colors=torch.rand(n, 3, generator=g, dtype=dt),
                K=torch.tensor([[30.0, 0, 4.7], [0, 30.0, 3.4], [0, 0, 1]], dtype=dt),
                T_cw=torch.eye(4, dtype=dt), width=10, height=8)


@pytest.mark.parametrize("partial", [False, True])
@pytest.mark.parametrize("which", ["fast", "reference"])
def test_gradcheck(which, partial):
    """fp64 gradcheck away from the hard cut-offs (checked: a pair sitting on a threshold
    would make finite differences jump). ``partial``: footprints are cut by the 3-sigma and
    1/255 limits inside the image, not only smooth."""
    sc = _gradcheck_scene(partial)
    m = _cutoff_margins(sc)
    assert min(m.values()) > 1e-3, m
    if partial:  # the cut-offs are really inside the image
        ref = rasterize_gaussians_reference(**sc)
        assert (ref.alpha == 0).any()
    render = rasterize_gaussians if which == "fast" else rasterize_gaussians_reference
    bg = torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)
    inputs = [sc[k].clone().requires_grad_() for k in PARAMS]

    def f(*xs):
        out = render(**dict(sc, **dict(zip(PARAMS, xs))), background=bg)
        return out.rgb, out.alpha, out.depth

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_batch_over_cameras():
    sc = _scene(n=80, dtype=torch.float32)
    Ts = torch.stack([sc["T_cw"], torch.eye(4), sc["T_cw"].clone()])
    Ts[2, :3, 3] += torch.tensor([0.1, 0.0, -0.2])
    Ks = torch.stack([sc["K"], sc["K"] * torch.tensor([[1.2], [1.1], [1.0]]), sc["K"]])
    bg = torch.tensor([0.1, 0.2, 0.3])
    Ts.requires_grad_()
    out = rasterize_gaussians(**dict(sc, K=Ks, T_cw=Ts), background=bg)
    assert out.rgb.shape == (3, 29, 37, 3) and out.alpha.shape == out.depth.shape == (3, 29, 37)
    for c in range(3):
        one = rasterize_gaussians(**dict(sc, K=Ks[c], T_cw=Ts[c].detach()), background=bg)
        torch.testing.assert_close(out.rgb[c], one.rgb)
        torch.testing.assert_close(out.depth[c], one.depth)
    out.rgb.sum().backward()
    assert Ts.grad.shape == (3, 4, 4) and (Ts.grad[:, :3].abs().sum((1, 2)) > 0).all()
    # A single K broadcasts over batched extrinsics.
    b = rasterize_gaussians(**dict(sc, T_cw=Ts.detach()), background=bg)
    torch.testing.assert_close(b.rgb[0], out.rgb[0].detach())


def test_pixel_centre_and_quaternion_conventions():
    """Pixel (i, j) is centred at (j, i) (OpenCV); quaternions are (w, x, y, z)."""
    K = torch.tensor([[50.0, 0, 10.0], [0, 50.0, 6.0], [0, 0, 1]])
    one = dict(means=torch.tensor([[0.0, 0.0, 2.0]]), scales=torch.tensor([[0.2, 0.02, 0.02]]),
               opacities=torch.tensor([0.9]), colors=torch.ones(1, 3), K=K,
               T_cw=torch.eye(4), width=21, height=13)
    ident = rasterize_gaussians(**one, quats=torch.tensor([[1.0, 0, 0, 0]])).alpha
    i, j = divmod(int(ident.argmax()), 21)
    assert (i, j) == (6, 10)  # the projected centre (10, 6) is pixel (6, 10)
    # A centre half-way between columns 10 and 11 lights both equally.
    half = rasterize_gaussians(**dict(one, K=K + torch.tensor([[0, 0, 0.5], [0, 0, 0], [0, 0, 0]])),
                               quats=torch.tensor([[1.0, 0, 0, 0]])).alpha
    torch.testing.assert_close(half[6, 10], half[6, 11])
    assert half[6, 10] > half[6, 12] > half[6, 13]
    assert ident[6].sum() > 3 * ident[:, 10].sum()  # long along x (image columns)
    # 90 degrees about the camera z axis: (w, x, y, z) = (cos 45, 0, 0, sin 45) -> long along y.
    rot = rasterize_gaussians(**one, quats=torch.tensor([[0.5 ** 0.5, 0, 0, 0.5 ** 0.5]])).alpha
    assert rot[:, 10].sum() > 3 * rot[6].sum()
    # T_cw is world-to-camera: moving the camera +x shifts the image of a point to -x.
    T = torch.eye(4)
    T[0, 3] = -0.2  # camera centre at world x = +0.2
    moved = rasterize_gaussians(**dict(one, T_cw=T), quats=torch.tensor([[1.0, 0, 0, 0]])).alpha
    assert int(moved.argmax()) % 21 == 10 - 5  # 50 px * 0.2 m / 2 m = 5 px to the left


def test_depth_is_accumulated_not_normalised():
    sc = _scene(n=50)
    out = rasterize_gaussians(**sc)
    ref = rasterize_gaussians_reference(**sc)
    torch.testing.assert_close(out.depth, ref.depth)
    covered = out.alpha > 0.05
    expected = out.depth[covered] / out.alpha[covered]
    assert ((expected > 0.9) & (expected < 4.0)).all()  # metres, like the Gaussians' z


def test_camera_behind_all_gaussians_gives_background():
    sc = _scene(n=30, dtype=torch.float32)
    T = torch.eye(4)
    T[2, 3] = -10.0  # everything is at z < 0
    bg = torch.tensor([0.25, 0.5, 0.75])
    means = sc["means"].clone().requires_grad_()
    for render in (rasterize_gaussians, rasterize_gaussians_reference):
        out = render(**dict(sc, T_cw=T, means=means), background=bg)
        assert (out.rgb == bg).all() and (out.alpha == 0).all() and (out.depth == 0).all()
    out = rasterize_gaussians(**dict(sc, T_cw=T, means=means), background=bg)
    (g,) = torch.autograd.grad(out.rgb.sum() + out.depth.sum(), means)
    assert torch.isfinite(g).all() and (g == 0).all()


def test_no_gaussians_gives_background():
    sc = _scene(n=1, dtype=torch.float32)
    empty = {k: (v[:0] if k in PARAMS[:5] else v) for k, v in sc.items()}
    out = rasterize_gaussians(**empty, background=torch.tensor([1.0, 0.0, 0.0]))
    assert out.rgb.shape == (29, 37, 3) and (out.rgb[..., 0] == 1).all() and (out.alpha == 0).all()


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "colors", "K", "T_cw"])
def test_nan_input_is_named(name):
    sc = _scene(n=10, dtype=torch.float32)
    bad = sc[name].clone()
    bad.view(-1)[3] = float("nan")
    with pytest.raises(ArthoiError, match=name):
        rasterize_gaussians(**dict(sc, **{name: bad}))


@pytest.mark.parametrize("w,h", [(0, 10), (10, 0), (-3, 5), (4.5, 4)])
def test_bad_image_size(w, h):
    with pytest.raises(ArthoiError, match="image size"):
        rasterize_gaussians(**dict(_scene(n=5), width=w, height=h))


@pytest.mark.parametrize("name,shape", [("means", (12, 2)), ("quats", (12, 3)),
                                        ("quats", (11, 4)), ("scales", (12,)),
                                        ("opacities", (12, 1)), ("colors", (12, 4)),
                                        ("colors", (12, 5, 3)), ("K", (3, 4)),
                                        ("T_cw", (3, 4)), ("T_cw", (2, 4, 4))])
def test_shape_errors(name, shape):
    sc = _scene(n=10)  # 12 Gaussians (two fixed extras)
    sc = dict(sc, K=sc["K"].expand(3, 3, 3)) if name == "T_cw" and len(shape) == 3 else sc
    with pytest.raises(ShapeError, match=name):
        rasterize_gaussians(**dict(sc, **{name: torch.zeros(shape, dtype=torch.float64)}))


def test_other_bad_inputs():
    sc = _scene(n=10)
    with pytest.raises(ArthoiError, match="opacities"):
        rasterize_gaussians(**dict(sc, opacities=sc["opacities"] + 1.0))
    q = sc["quats"].clone()
    q[2] = 0
    with pytest.raises(ArthoiError, match="zero-norm"):
        rasterize_gaussians(**dict(sc, quats=q))
    K = sc["K"].clone()
    K[0, 1] = 1.0
    with pytest.raises(ArthoiError, match="pinhole"):
        rasterize_gaussians(**dict(sc, K=K))
    with pytest.raises(ArthoiError, match="background"):
        rasterize_gaussians(**sc, background=torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ArthoiError, match="backend"):
        rasterize_gaussians(**sc, backend="cuda")
    with pytest.raises(ArthoiError, match="torch.Tensor"):
        rasterize_gaussians(**dict(sc, means=sc["means"].numpy()))
    if not torch.cuda.is_available():
        with pytest.raises(ArthoiError, match="CUDA"):
            rasterize_gaussians(**sc, backend="gsplat")


def test_import_does_not_pull_gsplat():
    code = "import sys, arthoi.render; print('gsplat' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"


def test_gsplat_parity():
    pytest.importorskip("gsplat")
    if not torch.cuda.is_available():
        pytest.skip("gsplat needs CUDA")
    from arthoi.bench.raster import make_bench_scene

    sc = {k: (v.cuda() if isinstance(v, torch.Tensor) else v)
          for k, v in make_bench_scene(20000, 256).items()}
    bg = torch.tensor([0.1, 0.2, 0.3], device="cuda")
    ours = rasterize_gaussians(**sc, background=bg, backend="torch")
    theirs = rasterize_gaussians(**sc, background=bg, backend="gsplat")
    # gsplat clamps alpha at 0.999 (not 0.99) and bounds footprints by a square, so parity is
    # close rather than exact.
    assert (ours.rgb - theirs.rgb).abs().mean() < 5e-3
    assert (ours.alpha - theirs.alpha).abs().mean() < 5e-3
    assert (ours.depth - theirs.depth).abs().mean() < 2e-2
    means = sc["means"].clone().requires_grad_()
    out = rasterize_gaussians(**dict(sc, means=means), background=bg, backend="gsplat")
    (g,) = torch.autograd.grad(out.rgb.sum(), means)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_extra_features_composite_like_colour():
    """Features given as extra channels equal the same values rendered as colour, and their
    gradients reach the features and the geometry."""
    sc = _scene(n=80)
    feats = torch.rand(len(sc["means"]), 5, dtype=torch.float64,
                       generator=torch.Generator().manual_seed(3))
    out = rasterize_gaussians(**sc, features=feats)
    for k in (0, 2):
        as_colour = rasterize_gaussians(**{**sc, "colors": feats[:, k:k + 3]})
        torch.testing.assert_close(out.features[..., k:k + 3], as_colour.rgb)
    torch.testing.assert_close(out.rgb, rasterize_gaussians(**sc).rgb)
    f = feats.clone().requires_grad_()
    m = sc["means"].clone().requires_grad_()
    o = rasterize_gaussians(**{**sc, "means": m}, features=f)
    o.features.sum().backward()
    ref_f = f.detach().clone().requires_grad_()
    r = rasterize_gaussians(**{**sc, "colors": ref_f[:, :3]})
    r.rgb.sum().backward()
    torch.testing.assert_close(f.grad[:, :3], ref_f.grad[:, :3])
    assert m.grad.abs().sum() > 0
    with pytest.raises(ShapeError):
        rasterize_gaussians(**sc, features=feats[:-1])


def test_peak_memory_sees_a_block_s_allocation_nested_or_sampled(monkeypatch):
    """200 MB touched and freed inside a block is its peak, though the block ends below it;
    an inner block sees only its own 100 MB, the outer block both; the sampling fallback
    sees an allocation held for 0.2 s."""
    import gc
    import mmap
    import time

    import numpy as np

    import arthoi.bench.memory as memory

    gc.collect()  # an earlier test's garbage freed inside a block would offset its figures

    def touch(mb):
        # Fresh pages from the kernel each time (a malloc could reuse resident memory that
        # an earlier test freed, and the resident size would not grow).
        m = mmap.mmap(-1, mb * 2 ** 20)
        np.frombuffer(m, np.uint8)[::4096] = 1
        return m

    with memory.peak_memory() as outer:
        touch(200).close()
        with memory.peak_memory() as inner:
            touch(100).close()
    assert 190 <= outer["delta_mb"] < 400 and 90 <= inner["delta_mb"] < 190
    monkeypatch.setattr(memory, "_reset_kernel_peak", lambda: False)
    # Against the resident size while the allocation is held, not the entry's: on a busy
    # machine the process's other pages can shrink meanwhile (seen in CI: +139 MB of 200).
    with memory.peak_memory() as sampled:
        a = touch(200)
        held_mb = memory._rss_bytes() / 2 ** 20
        time.sleep(0.2)
        a.close()
    assert held_mb - 5 <= sampled["peak_mb"] < held_mb + 200


def _cov(quats, scales):
    from arthoi.render.gaussians import quat_to_rotmat

    R = quat_to_rotmat(quats.double())
    return R @ torch.diag_embed(scales.double() ** 2) @ R.transpose(1, 2)


def test_merge_gaussians_matches_the_mixture_moments():
    from arthoi.render.lod import merge_gaussians

    torch.manual_seed(0)
    means = torch.tensor([[0.001, 0.002, 0.003], [0.004, 0.001, 0.002], [0.5, 0.5, 0.5]])
    quats = torch.nn.functional.normalize(torch.randn(3, 4), dim=-1)
    scales = torch.tensor([[0.002, 0.003, 0.0002], [0.001, 0.004, 0.0001], [0.01, 0.02, 0.03]])
    quats[1] = quats[0]  # the same thinnest axis, so the first two share a group
    opac = torch.tensor([0.9, 0.5, 0.7])
    cols = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.2, 0.2]])
    out = merge_gaussians(means, quats, scales, opac, cols, voxel=0.01)
    assert len(out["means"]) == 2
    k = int(torch.argmin(out["means"].norm(dim=1)))  # the merged pair
    w = opac[:2].double() * torch.tensor([0.002 * 0.003, 0.001 * 0.004]).double()
    w = w / w.sum()
    mu = (w[:, None] * means[:2].double()).sum(0)
    d = means[:2].double() - mu
    cov = (w[:, None, None] * (_cov(quats[:2], scales[:2])
                               + d[:, :, None] * d[:, None, :])).sum(0)
    assert torch.allclose(out["means"][k].double(), mu, atol=1e-7)
    assert torch.allclose(_cov(out["quats"][k:k + 1], out["scales"][k:k + 1])[0], cov,
                          rtol=1e-4, atol=1e-11)
    assert torch.allclose(out["colors"][k].double(), (w[:, None] * cols[:2].double()).sum(0),
                          atol=1e-6)
    assert out["opacities"][k] == pytest.approx(0.9)
    # a lone Gaussian comes back as itself (the quaternion convention round-trips)
    j = 1 - k
    assert torch.allclose(_cov(out["quats"][j:j + 1], out["scales"][j:j + 1])[0],
                          _cov(quats[2:], scales[2:])[0], rtol=1e-5, atol=1e-12)
    assert out["opacities"][j] == pytest.approx(0.7)


def test_merged_surface_renders_like_the_full_set():
    """A tilted 40 cm textured square of 2.5 mm splats 5 mm apart, seen with 7 mm pixels:
    merged per pixel-wide voxel it renders nearly the same image, twice as close to it as
    keeping one Gaussian per voxel."""
    import roma

    from arthoi.render.lod import merge_gaussians

    n = 80
    g = (torch.arange(n) + 0.5) / n * 0.4 - 0.2
    y, x = (v.reshape(-1) for v in torch.meshgrid(g, g, indexing="ij"))
    means = torch.stack([x, y, 0.3 * x + 0.1 * y], -1)
    quats = roma.rotmat_to_unitquat(roma.rotvec_to_rotmat(
        torch.tensor([0.1, -0.3, 0.0]).expand(n * n, 3)))[:, [3, 0, 1, 2]]
    scales = torch.tensor([[0.0025, 0.0025, 0.0005]]).repeat(n * n, 1)
    opac = torch.full((n * n,), 0.95)
    cols = torch.stack([0.5 + 0.5 * torch.sin(20 * x), 0.5 + 0.5 * torch.cos(15 * y),
                        torch.full((n * n,), 0.3)], -1)
    K = torch.tensor([[70.0, 0, 32], [0, 70.0, 32], [0, 0, 1]])
    T = torch.eye(4)
    T[2, 3] = 0.5
    voxel = 0.5 / 70.0

    def err(m):
        r = rasterize_gaussians(m["means"], m["quats"], m["scales"], m["opacities"],
                                m["colors"], K, T, 64, 64)
        inside = full.alpha > 0.5
        return (r.alpha - full.alpha).abs().mean(), (r.rgb - full.rgb)[inside].abs().mean()

    full = rasterize_gaussians(means, quats, scales, opac, cols, K, T, 64, 64)
    m = merge_gaussians(means, quats, scales, opac, cols, voxel)
    assert len(m["means"]) < 0.6 * n * n
    _, group = torch.unique(torch.floor(means / voxel).long(), dim=0, return_inverse=True)
    one = torch.zeros(int(group.max()) + 1, dtype=torch.long).scatter_reduce_(
        0, group, torch.arange(n * n), "amin", include_self=False)
    kept = dict(means=means[one], quats=quats[one], scales=scales[one], opacities=opac[one],
                colors=cols[one])
    (ea, ec), (da, dc) = err(m), err(kept)
    assert ea < 0.03 and ec < 0.02
    assert ea < 0.6 * da and ec < 0.6 * dc
