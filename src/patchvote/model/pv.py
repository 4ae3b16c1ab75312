"""PV: Patch-level Voting head, an MLP regressing the transformation vector of ``T_l2o``.

Output layout, for each of M hypotheses: rotation (3 for the paper's axis-angle, or 6 for the
6D-continuous representation of Zhou et al. 2019) then translation in units of the patch radius r (3);
after the M hypotheses, when M > 1, one confidence logit each. The paper's head is M = 1: one vote.
With M > 1 a patch whose shape fits several object poses (a flat or cylindrical piece, a symmetric
neighbourhood) can name each of them instead of regressing their average (docs/DECISIONS.md).
"""
from __future__ import annotations

import torch
from torch import nn

from patchvote.geometry.rotations import axis_angle_to_matrix, rotation_6d_to_matrix

ROTATION_DIMS = {"axis-angle": 3, "rot6d": 6}


def raw_size(rotation: str, hypotheses: int) -> int:
    """Length of the raw output vector: M (rotation + 3) values, plus M confidence logits if M > 1."""
    return hypotheses * (ROTATION_DIMS[rotation] + 3) + (hypotheses if hypotheses > 1 else 0)


class PV(nn.Module):
    """Args: in_dim; hidden widths (paper 1024-512-256); rotation 'axis-angle' | 'rot6d'; hypotheses M.
    forward: fused (B, in_dim) -> raw (B, raw_size(rotation, M))."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], rotation: str, hypotheses: int = 1):
        super().__init__()
        self.in_dim = in_dim
        layers, c = [], in_dim
        for w in hidden:
            layers += [nn.Linear(c, w), nn.ReLU(inplace=True)]
            c = w
        self.rotation, self.hypotheses = rotation, hypotheses
        layers.append(nn.Linear(c, raw_size(rotation, hypotheses)))
        self.mlp = nn.Sequential(*layers)

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        return self.mlp(fused)

    def decode(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """raw (B, raw_size) -> R_l2o (B, M, 3, 3), t_l2o (B, M, 3) in units of r, confidence logits
        (B, M) (zeros when M = 1)."""
        d, M = ROTATION_DIMS[self.rotation], self.hypotheses
        poses = raw[:, : M * (d + 3)].reshape(len(raw), M, d + 3)
        to_matrix = rotation_6d_to_matrix if self.rotation == "rot6d" else axis_angle_to_matrix
        logits = raw[:, M * (d + 3):] if M > 1 else raw.new_zeros(len(raw), 1)
        return to_matrix(poses[..., :d]), poses[..., d:], logits
