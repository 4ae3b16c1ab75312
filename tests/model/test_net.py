"""3DPVNet modules: shapes, invariance of the output to the input's frame, WNFF statistics."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from patchvote.config import NetConfig, PatchConfig
from patchvote.geometry.mesh import load_mesh, sample_surface
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import make_T, transform_points
from patchvote.model.net import PatchVoteNet
from patchvote.model.pointnet import PointNet
from patchvote.model.wnff import WNFF
from patchvote.patches import cut_patches
from patchvote.voting import votes


def _inputs(p):
    f = torch.from_numpy
    return f(p.inputs), torch.arange(len(p)), f(p.neighbours), f(p.omega), f(p.geometry)


@pytest.mark.parametrize("fusion,geometry,rotation,M", [("wnff", True, "rot6d", 1), ("wnff", False, "axis-angle", 1),
                                                        ("concat", False, "rot6d", 1), ("none", False, "rot6d", 1),
                                                        ("wnff", True, "rot6d", 4), ("none", False, "axis-angle", 3)])
def test_shapes(fusion, geometry, rotation, M):
    torch.manual_seed(0)
    k, n, P, B = 4, 32, 10, 7
    net = PatchVoteNet(NetConfig(backbone=(16, 32), fusion=fusion, geometry=geometry, rotation=rotation, head=(32, 16),
                                 hypotheses=M), k).eval()
    raw = net(torch.randn(P, n, 3), torch.arange(B), torch.randint(0, P, (B, k)), torch.rand(B, k), torch.randn(B, k, 9))
    assert raw.shape == (B, M * (9 if rotation == "rot6d" else 6) + (M if M > 1 else 0))
    R, t, logits = net.decode(raw)
    assert R.shape == (B, M, 3, 3) and t.shape == (B, M, 3) and logits.shape == (B, M)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(B, M, 3, 3), atol=1e-5)
    if M > 1:  # the logits are the last M outputs, the hypotheses distinct
        assert torch.equal(logits, raw[:, -M:]) and not torch.allclose(t[:, 0], t[:, 1])
    assert PointNet((8, 24))(torch.randn(5, n, 3)).shape == (5, 24)


@pytest.mark.parametrize("M", [1, 3])
def test_output_invariant_and_votes_move_with_object(part_models, M):
    mesh = load_mesh(part_models / "obj_000001.ply")
    pts, nrm = sample_surface(mesh, 6000, np.random.default_rng(0))
    cfg = PatchConfig(radius=0.25, points=32, patches=24, neighbours=4)
    torch.manual_seed(0)
    net = PatchVoteNet(NetConfig(backbone=(16, 32), head=(32, 16), hypotheses=M), 4).eval()
    T = make_T(axis_angle_to_matrix(np.array([0.3, -1.2, 2.0])), np.array([40.0, -25.0, 700.0]))
    p0 = cut_patches(pts, 100.0, cfg, np.random.default_rng(5), normals=nrm)
    p1 = cut_patches(transform_points(T, pts), 100.0, cfg, np.random.default_rng(5), normals=nrm @ T[:3, :3].T)
    assert len(p0) == len(p1) > 10
    np.testing.assert_allclose(p0.inputs, p1.inputs, atol=1e-4)
    with torch.no_grad():
        r0, r1 = net(*_inputs(p0)), net(*_inputs(p1))
    torch.testing.assert_close(r0, r1, atol=1e-4, rtol=1e-4)
    R, t, _ = net.decode(r0.double())
    for h in range(M):  # every hypothesis' vote moves exactly with the object
        T_l2o = make_T(R[:, h].numpy(), t[:, h].numpy() * 25.0)
        np.testing.assert_allclose(votes(p1.T_g2l, T_l2o), T[None] @ votes(p0.T_g2l, T_l2o), atol=1e-6)


def test_wnff_mask_statistics_and_eval_expectation():
    wnff = WNFF().train()
    wnff.generator = torch.Generator().manual_seed(0)
    features = torch.ones(2000, 3, 64)
    omega = torch.tensor([1.0, 0.7, 0.2]).expand(2000, 3)
    # With all-ones features, a neighbour slot alone shows its Bernoulli mask: mean of the mask = omega.
    for slot in (1, 2):
        f = torch.zeros_like(features)
        f[:, slot] = 1.0
        kept = wnff(f, omega)
        assert abs(float(kept.mean()) - float(omega[0, slot])) < 0.01
    assert torch.equal(wnff(features, omega), torch.ones(2000, 64))  # the centre (omega = 1) is always kept
    wnff.eval()
    f = torch.zeros(1, 3, 4)
    f[0, 1] = 2.0
    torch.testing.assert_close(wnff(f, omega[:1]), torch.full((1, 4), 1.4))  # 2 x 0.7, its expectation


def test_pointnet_is_the_shared_mlp_and_bf16_only_while_training():
    torch.manual_seed(0)
    net = PointNet((16, 32, 64)).eval()
    x = torch.randn(6, 32, 3)
    conv = net.mlp(x.transpose(1, 2)).amax(dim=2)  # the kernel-1 convolutions as saved
    torch.testing.assert_close(net(x), conv)
    net.bf16 = True
    torch.testing.assert_close(net(x), conv)  # evaluating: float32
    net.train()
    out = net(x)
    assert out.dtype == torch.float32
    relative = float((out - net.mlp(x.transpose(1, 2)).amax(dim=2)).norm().detach() / out.norm().detach())
    assert 1e-5 < relative < 0.02  # bfloat16 rounding: visible, small
    out.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in net.parameters())
