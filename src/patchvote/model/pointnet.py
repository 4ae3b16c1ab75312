"""The backbone: PointNet (Qi et al. 2017), a shared per-point MLP and a max pool."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PointNet(nn.Module):
    """Args: widths: output sizes of the shared MLP, the last one being the feature size F.
    forward: points (P, n, 3) -> features (P, F) float32, non-negative (ReLU before the pool).

    Each layer is a kernel-1 Conv1d (its weights as saved) applied as one matrix product over the
    P n points, the same map as the convolution and faster on a CPU. With ``bf16`` set, the MLP runs
    in bfloat16 while training (autocast; the weights stay float32) and in float32 when evaluating."""

    def __init__(self, widths: tuple[int, ...], in_channels: int = 3):
        super().__init__()
        layers, c = [], in_channels
        for w in widths:
            layers += [nn.Conv1d(c, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.out_dim = c
        self.bf16 = False

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        P, n, _ = points.shape
        x = points.reshape(P * n, -1)
        with torch.autocast(points.device.type, dtype=torch.bfloat16, enabled=self.bf16 and self.training):
            for conv, norm, _ in zip(self.mlp[0::3], self.mlp[1::3], self.mlp[2::3]):
                x = torch.relu(norm(F.linear(x, conv.weight[:, :, 0])))
            return x.reshape(P, n, -1).amax(dim=1).float()
