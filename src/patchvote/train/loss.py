"""The training loss (the paper gives none; see docs/DECISIONS.md): point matching on model points.

For a predicted and a true ``T_l2o``, the model points moved into the patch frame by each inverse
are compared, ``mean_j || inv(T_pred) x_j - inv(T_true) S x_j ||``, minimised over the object's
symmetries S. It couples rotation and translation in one length (units of the patch radius r).
"""
from __future__ import annotations

import torch

__all__ = ["point_matching_loss"]


def point_matching_loss(R: torch.Tensor, t: torch.Tensor, T_true: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Args: R (B, 3, 3), t (B, 3) predicted T_l2o (t in units of r); T_true (B, 4, 4) (translation
    in units of r); points (S, P, 3) model points under each symmetry S (identity first), units of r.
    Returns: scalar, the mean over the batch of the per-neighbourhood minimum over S."""
    pred = (points[0][None] - t[:, None]) @ R  # R^T (x - t) as row vectors: (B, P, 3)
    R_true, t_true = T_true[:, :3, :3], T_true[:, :3, 3]
    true = torch.einsum("bspi,bij->bspj", points[None] - t_true[:, None, None], R_true)  # (B, S, P, 3)
    dist = (pred[:, None] - true).norm(dim=-1).mean(dim=-1)  # (B, S)
    return dist.amin(dim=1).mean()
