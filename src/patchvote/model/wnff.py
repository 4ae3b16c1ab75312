"""WNFF: Weight-guided Neighbouring Feature Fusion (paper §3.3).

``F* = maxpool(g(omega_0) * F_0, ..., g(omega_k) * F_k)`` with ``omega_i = 1 - dist(c_i, c_0) / D``
and ``g(omega)`` a reference vector of the feature's size whose entries are 1 with probability omega
(Bernoulli) while training, and omega itself (the expectation) when evaluating, as dropout does.
"""
from __future__ import annotations

import torch
from torch import nn


class WNFF(nn.Module):
    """forward: features (B, k+1, F) non-negative, centre first; omega (B, k+1) in [0, 1]
    -> fused (B, F). ``generator`` (a torch.Generator) draws the reference vectors when training."""

    def __init__(self):
        super().__init__()
        self.generator: torch.Generator | None = None

    def forward(self, features: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        if self.training:  # uniform draws below omega: Bernoulli(omega), at a third of torch.bernoulli's cost
            weights = torch.rand(features.shape, generator=self.generator, device=features.device).lt_(omega[..., None])
        else:
            weights = omega[..., None]
        return (features * weights).amax(dim=1)


class NeighbourGeometry(nn.Module):
    """Where each neighbour lies, seen from the centre patch: its centroid / r and its first and
    third LPCF axes in the centre's LPCF (9 numbers), embedded and added to its feature, so the
    fused feature knows the neighbours' arrangement and not only their shapes.
    forward: features (B, k+1, F), geometry (B, k+1, 9) -> (B, k+1, F), non-negative."""

    def __init__(self, dim: int):
        super().__init__()
        self.embed = nn.Sequential(nn.Linear(9, 64), nn.ReLU(inplace=True), nn.Linear(64, dim))

    def forward(self, features: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        return torch.relu(features + self.embed(geometry))
