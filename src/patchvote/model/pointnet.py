"""The backbone: PointNet (Qi et al. 2017), a shared per-point MLP and a max pool."""
from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    """Args: widths: output sizes of the shared MLP, the last one being the feature size F.
    forward: points (P, n, 3) -> features (P, F), non-negative (ReLU before the pool)."""

    def __init__(self, widths: tuple[int, ...], in_channels: int = 3):
        super().__init__()
        layers, c = [], in_channels
        for w in widths:
            layers += [nn.Conv1d(c, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.out_dim = c

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.mlp(points.transpose(1, 2)).amax(dim=2)
