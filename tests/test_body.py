import numpy as np
import roma
import torch

from arthoi.body.anny_model import linear_blend_skinning


def _random_params(body, T=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = body.zero_params(T)
    p.body_pose = 0.3 * torch.randn(p.body_pose.shape, generator=g)
    p.global_orient = 0.5 * torch.randn(T, 3, generator=g)
    p.transl = torch.randn(T, 3, generator=g)
    return p


def test_subset_skinning_matches_full_forward(body):
    """Our plain-torch LBS on a vertex subset reproduces Anny's own (warp) skinning."""
    p = _random_params(body)
    full = body.forward(p).vertices
    ids = torch.arange(0, body.num_vertices, 37)
    sub = body.forward(p, vertex_ids=ids).vertices
    assert torch.allclose(sub, full[:, ids], atol=2e-5)


def test_root_convention(body):
    """global_orient rotates about the root joint in the world; transl is the root position."""
    p = body.zero_params(1)
    base = body.forward(p)
    p2 = body.zero_params(1)
    p2.global_orient = torch.tensor([[0.0, 0.0, np.pi / 2]])
    p2.transl = torch.tensor([[1.0, 2.0, 3.0]])
    out = body.forward(p2)
    R = roma.rotvec_to_rotmat(p2.global_orient[0])
    root = base.joints[0, 0]
    expected = (base.vertices[0] - root) @ R.T + root + p2.transl[0]
    assert torch.allclose(out.vertices[0], expected, atol=1e-5)
    assert torch.allclose(out.joints[0, 0], root + p2.transl[0], atol=1e-6)


def test_rest_pose_faces_minus_y_and_is_z_up(body):
    out = body.forward(body.zero_params(1))
    J = out.joints[0]
    head = J[body.joint_index("head")]
    toe = J[body.joint_index("toe1-1.L")]
    assert head[2] > J[0, 2] + 0.4  # head above the pelvis
    assert toe[1] < J[body.joint_index("foot.L"), 1]  # toes point to -y
    assert J[body.joint_index("wrist.L"), 0] > 0  # the left side is +x


def test_gradients_flow(body):
    p = _random_params(body, T=2)
    p.body_pose.requires_grad_(True)
    out = body.forward(p, vertex_ids=torch.arange(0, body.num_vertices, 11))
    (out.vertices.sum() + out.joints.sum()).backward()
    assert torch.isfinite(p.body_pose.grad).all() and p.body_pose.grad.abs().sum() > 0


def test_hand_and_foot_vertices(body):
    out = body.forward(body.zero_params(1))
    V, J = out.vertices[0], out.joints[0]
    for side in ("left", "right"):
        hv = body.hand_vertex_ids(side)
        wrist = J[body.joint_index(body.hand_joint_names(side)[0])]
        assert 300 < len(hv) < 5000
        assert (V[hv] - wrist).norm(dim=1).max() < 0.25
        # The palm side is part of the hand and nearer the wrist than the fingertips are.
        pv = body.palm_vertex_ids(side)
        assert 0 < len(pv) < len(hv) and np.isin(pv, hv).all()
        assert (V[pv] - wrist).norm(dim=1).max() < (V[hv] - wrist).norm(dim=1).max()
        fv = body.foot_vertex_ids(side)
        assert V[fv, 2].min() <= V[:, 2].min() + 1e-6  # soles are the lowest vertices


def test_plain_lbs_identity():
    rest = torch.randn(5, 3)
    T = torch.eye(4).repeat(2, 3, 1, 1)
    W = torch.softmax(torch.randn(5, 3), dim=1)
    assert torch.allclose(linear_blend_skinning(rest, T, W), rest.expand(2, 5, 3), atol=1e-6)
