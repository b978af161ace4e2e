import numpy as np
import pytest
import torch

from arthoi.geometry import make_se3, revolute_pose
from arthoi.priors.procedural.primitives import Primitive, TorchSDF, local_sdf, sdf_numpy


def _brute_box_sdf(size, x):
    """Distance to the box surface by dense sampling (reference), signed by containment."""
    h = np.asarray(size) / 2
    g = np.linspace(-1, 1, 81)
    pts = []
    for ax in range(3):
        for s in (-1, 1):
            a, b = [i for i in range(3) if i != ax]
            U, V = np.meshgrid(g * h[a], g * h[b])
            p = np.zeros(U.shape + (3,))
            p[..., ax] = s * h[ax]
            p[..., a], p[..., b] = U, V
            pts.append(p.reshape(-1, 3))
    pts = np.concatenate(pts)
    d = np.linalg.norm(pts[None] - x[:, None], axis=-1).min(1)
    inside = (np.abs(x) < h).all(1)
    return np.where(inside, -d, d)


def test_box_sdf_matches_dense_reference():
    rng = np.random.default_rng(0)
    size = np.array([0.4, 0.2, 0.6])
    x = rng.uniform(-0.5, 0.5, (200, 3))
    ref = _brute_box_sdf(size, x)
    assert np.allclose(local_sdf("box", size, x), ref, atol=6e-3)


def test_cylinder_sdf_known_values():
    size = np.array([0.2, 0.2, 0.4])  # radius 0.1, half height 0.2
    x = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0, 0.5], [0.2, 0, 0.3]])
    assert np.allclose(local_sdf("cylinder", size, x),
                       [-0.1, 0.2, 0.3, np.hypot(0.1, 0.1)], atol=1e-6)


def test_torch_sdf_equals_numpy_and_has_gradients():
    door = Primitive("box", np.array([0.5, 0.02, 1.0]), make_se3(np.eye(3), [0.25, 0.01, 0.5]),
                     "m", moving=True)
    body = Primitive("box", np.array([0.5, 0.4, 1.0]), make_se3(np.eye(3), [0.25, -0.2, 0.5]), "m")
    prims = [door, body]
    P = revolute_pose([0, 0, 1], [0, 0, 0], 0.6)
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.6, 0.8, (50, 3))
    ref = sdf_numpy(prims, x, P)
    xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    sdf = TorchSDF(prims, dtype=torch.float64)
    d = sdf(xt, torch.tensor(P)[None].expand(50, 4, 4))
    assert np.allclose(d.detach().numpy(), ref, atol=1e-9)
    d.sum().backward()
    assert torch.isfinite(xt.grad).all()
    # The SDF gradient has unit norm away from edges.
    norms = xt.grad.norm(dim=1).numpy()
    assert np.median(np.abs(norms - 1)) < 1e-6


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_faces_wind_counter_clockwise_seen_from_outside(kind):
    """Renderers cull back faces: a face wound the other way is invisible from outside (the
    camera then sees through it to the inside of the far face)."""
    from arthoi.geometry import axis_angle_matrix, make_se3
    from arthoi.priors.procedural.primitives import Primitive, primitive_mesh

    pose = make_se3(axis_angle_matrix([1, 2, 3], 0.7), [0.3, -0.2, 1.0])
    m = primitive_mesh(Primitive(kind, np.array([0.6, 0.022, 1.4]), pose, "wood"))
    tri = m.vertices[m.faces]
    wound = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert ((wound * m.normals[m.faces].mean(1)).sum(1) > 0).all()
    assert ((wound * (tri.mean(1) - pose[:3, 3])).sum(1) > 0).all()
