"""The training loss: point matching over symmetries, and the relaxed winner-takes-all over M
hypotheses with its confidence target, on hand-made cases."""
from __future__ import annotations

import math

import pytest
import torch

from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.train.loss import hypotheses_loss, point_matching_distances


def _T(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4).repeat(len(R), 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


def test_distance_is_zero_for_the_truth_and_grows_with_the_error():
    torch.manual_seed(0)
    points = torch.randn(1, 200, 3)
    R = axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 1.0]]))
    t = torch.tensor([[0.5, 0.1, -0.4]])
    wrong = axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 1.0 + 0.5]]))
    hyps_R = torch.stack([wrong, R, R], dim=1)  # (1, 3, 3, 3)
    hyps_t = torch.stack([t, t, t + torch.tensor([[0.2, 0.0, 0.0]])], dim=1)
    d = point_matching_distances(hyps_R, hyps_t, _T(R, t), points)
    assert d.shape == (1, 3)
    assert float(d[0, 1]) < 1e-5 and float(d[0, 0]) > 0.1
    assert abs(float(d[0, 2]) - 0.2) < 1e-5  # a pure translation error moves every point by it


def test_distance_takes_the_best_symmetry():
    points = torch.randn(1, 100, 3)
    flip = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi]))
    sym = torch.stack([points[0], points[0] @ flip.T])  # the object under identity and a half turn
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    truth = _T(flip[None], torch.zeros(1, 3))  # the true pose is the half turn: symmetric to identity
    assert float(point_matching_distances(R[:, None], t[:, None], truth, points)[0, 0]) > 0.5
    assert float(point_matching_distances(R[:, None], t[:, None], truth, sym)[0, 0]) < 1e-5


def test_distance_is_the_mean_point_distance_it_defines_with_its_gradient():
    """The matrix-product form against the points moved one by one: random poses, three symmetries."""
    g = torch.Generator().manual_seed(3)
    B, M, S, P = 5, 4, 3, 50
    x = 2 * torch.randn(P, 3, generator=g, dtype=torch.float64)
    R_sym = axis_angle_to_matrix(torch.randn(S, 3, generator=g, dtype=torch.float64))
    R_sym[0] = torch.eye(3, dtype=torch.float64)
    points = torch.einsum("sij,pj->spi", R_sym, x) + torch.randn(S, 1, 3, generator=g, dtype=torch.float64) * (torch.arange(S) > 0)[:, None, None]
    truth = _T(axis_angle_to_matrix(torch.randn(B, 3, generator=g)), torch.randn(B, 3, generator=g)).double()
    aa = torch.randn(B, M, 3, generator=g, dtype=torch.float64, requires_grad=True)
    t = torch.randn(B, M, 3, generator=g, dtype=torch.float64, requires_grad=True)

    def direct():
        R = axis_angle_to_matrix(aa)
        pred = torch.einsum("bmji,bmpj->bmpi", R, x[None, None] - t[:, :, None])  # R^T (x - t)
        true = torch.einsum("bji,bspj->bspi", truth[:, :3, :3], points[None] - truth[:, None, None, :3, 3])
        return (pred[:, :, None] - true[:, None]).norm(dim=-1).mean(dim=-1).amin(dim=2)

    expected = direct()
    d = point_matching_distances(axis_angle_to_matrix(aa), t, truth, points)
    torch.testing.assert_close(d, expected, rtol=0, atol=1e-9)
    g_fast = torch.autograd.grad(d.sum(), (aa, t))
    g_direct = torch.autograd.grad(expected.sum(), (aa, t))
    for a, b in zip(g_fast, g_direct):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


def test_relaxed_wta_trains_the_best_hypothesis_and_teaches_the_confidence():
    dist = torch.tensor([[0.9, 0.1, 0.5], [0.2, 0.7, 0.05]], requires_grad=True)
    logits = torch.zeros(2, 3, requires_grad=True)
    loss = hypotheses_loss(dist, logits, relax=0.1, confidence_weight=1.0)
    loss.backward()
    # the best hypothesis of each row gets (1 - relax) / B of the gradient, the others relax / (M - 1) / B
    torch.testing.assert_close(dist.grad, torch.tensor([[0.025, 0.45, 0.025], [0.025, 0.025, 0.45]]))
    # the confidence is pushed towards the best hypothesis (index 1, then 2), away from the others
    assert float(logits.grad[0, 1]) < 0 < float(logits.grad[0, 0]) and float(logits.grad[1, 2]) < 0
    assert float(loss.detach()) == pytest.approx((0.05 * 0.9 + 0.9 * 0.1 + 0.05 * 0.5 + 0.05 * 0.2 + 0.05 * 0.7 + 0.9 * 0.05) / 2 + math.log(3))


def test_one_hypothesis_is_the_plain_mean():
    dist = torch.tensor([[0.3], [0.5]])
    assert float(hypotheses_loss(dist, torch.zeros(2, 1), relax=0.1, confidence_weight=1.0)) == pytest.approx(0.4)
