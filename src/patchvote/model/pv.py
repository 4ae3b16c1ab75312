"""PV: Patch-level Voting head, an MLP regressing the transformation vector of ``T_l2o``.

Output layout: rotation (3 for the paper's axis-angle, or 6 for the 6D-continuous representation of
Zhou et al. 2019) then translation in units of the patch radius r (3).
"""
from __future__ import annotations

import torch
from torch import nn

from patchvote.geometry.rotations import axis_angle_to_matrix, rotation_6d_to_matrix

ROTATION_DIMS = {"axis-angle": 3, "rot6d": 6}


class PV(nn.Module):
    """Args: in_dim; hidden widths (paper 1024-512-256); rotation 'axis-angle' | 'rot6d'.
    forward: fused (B, in_dim) -> raw (B, 6 or 9)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], rotation: str):
        super().__init__()
        layers, c = [], in_dim
        for w in hidden:
            layers += [nn.Linear(c, w), nn.ReLU(inplace=True)]
            c = w
        self.rotation = rotation
        layers.append(nn.Linear(c, ROTATION_DIMS[rotation] + 3))
        self.mlp = nn.Sequential(*layers)

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        return self.mlp(fused)

    def decode(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """raw (B, 6|9) -> R_l2o (B, 3, 3), t_l2o (B, 3) in units of r."""
        d = ROTATION_DIMS[self.rotation]
        to_matrix = rotation_6d_to_matrix if self.rotation == "rot6d" else axis_angle_to_matrix
        return to_matrix(raw[:, :d]), raw[:, d:]
