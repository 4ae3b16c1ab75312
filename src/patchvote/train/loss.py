"""The training loss (the paper gives none; see docs/DECISIONS.md): point matching on model points.

For a predicted and a true ``T_l2o``, the model points moved into the patch frame by each inverse
are compared, ``mean_j || inv(T_pred) x_j - inv(T_true) S x_j ||``, minimised over the object's
symmetries S. It couples rotation and translation in one length (units of the patch radius r).

With M > 1 hypotheses per patch the loss is a relaxed winner-takes-all (Rupprecht et al. 2017): the
best hypothesis gets weight 1 - relax, the others relax / (M - 1) each (so none is left untrained),
plus a cross-entropy teaching the confidence logits which hypothesis was best.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["point_matching_distances", "hypotheses_loss"]


def point_matching_distances(R: torch.Tensor, t: torch.Tensor, T_true: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Args: R (B, M, 3, 3), t (B, M, 3) predicted T_l2o hypotheses (t in units of r); T_true (B, 4, 4)
    (translation in units of r); points (S, P, 3) model points under each symmetry S (identity first),
    units of r. Returns: (B, M) mean point distance of each hypothesis, the minimum over S.

    With x a model point, y its image under a symmetry, Q = R R_true^T and c = Q t_true - t, the
    difference R^T (x - t) - R_true^T (y - t_true) has the length of x - Q y + c, whose square is a
    linear form in 23 products of the coordinates of x and y: one matrix product of (B M, 23)
    coefficients with (23, S P) point features, in float64 so that the truth's distance is zero to
    within 1e-6 (the (B, M, S, P, 3) differences themselves are never formed)."""
    dt = torch.float64
    B, M = t.shape[:2]
    S, P = points.shape[:2]
    y = points.to(dt)
    x = y[0]
    Q = R.to(dt) @ T_true[:, None, :3, :3].to(dt).transpose(-1, -2)  # (B, M, 3, 3)
    c = (Q @ T_true[:, None, :3, 3:].to(dt))[..., 0] - t.to(dt)  # (B, M, 3)
    upper = torch.triu_indices(3, 3, device=R.device)
    QtQ = (Q.transpose(-1, -2) @ Q) * (2 - torch.eye(3, dtype=dt, device=R.device))  # off-diagonal twice
    coefficients = torch.cat([-2 * Q.reshape(B, M, 9), 2 * c, -2 * (Q.transpose(-1, -2) @ c[..., None])[..., 0],
                              QtQ[..., upper[0], upper[1]], torch.ones_like(c[..., :1]), (c * c).sum(-1, keepdim=True)], -1)
    features = torch.cat([(x[:, :, None] * y[..., None, :]).reshape(S, P, 9), x.expand(S, P, 3), y,
                          (y[..., :, None] * y[..., None, :])[..., upper[0], upper[1]],
                          (x * x).sum(-1).expand(S, P)[..., None], torch.ones_like(y[..., :1])], -1)  # (S, P, 23)
    squared = (coefficients.reshape(B * M, -1) @ features.reshape(S * P, -1).T).to(R.dtype)
    return squared.reshape(B, M, S, P).clamp_min(0).sqrt().mean(dim=-1).amin(dim=2)


def hypotheses_loss(dist: torch.Tensor, logits: torch.Tensor, relax: float, confidence_weight: float) -> torch.Tensor:
    """Args: dist (B, M) from ``point_matching_distances``; logits (B, M) confidences; relax: the
    weight shared by the M - 1 losing hypotheses; confidence_weight: of the cross-entropy.
    Returns: scalar (the mean distance when M = 1)."""
    M = dist.shape[1]
    if M == 1:
        return dist.mean()
    best = dist.detach().argmin(dim=1)
    weights = torch.full_like(dist, relax / (M - 1)).scatter_(1, best[:, None], 1.0 - relax)
    return (weights * dist).sum(dim=1).mean() + confidence_weight * F.cross_entropy(logits, best)
