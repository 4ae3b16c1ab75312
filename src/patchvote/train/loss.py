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
    units of r. Returns: (B, M) mean point distance of each hypothesis, the minimum over S."""
    pred = (points[0] - t[:, :, None]) @ R  # R^T (x - t) as row vectors: (B, M, P, 3)
    R_true, t_true = T_true[:, :3, :3], T_true[:, :3, 3]
    true = torch.einsum("bspi,bij->bspj", points[None] - t_true[:, None, None], R_true)  # (B, S, P, 3)
    dist = (pred[:, :, None] - true[:, None]).norm(dim=-1).mean(dim=-1)  # (B, M, S)
    return dist.amin(dim=2)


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
