"""3DPVNet assembled: PointNet on every patch once, WNFF over each centre patch and its k neighbours,
PV regressing ``T_l2o``. Each patch's feature is computed once and shared by every neighbourhood it
belongs to (m patches -> m backbone passes, not m (k+1))."""
from __future__ import annotations

import torch
from torch import nn

from patchvote.config import NetConfig
from patchvote.model.pointnet import PointNet
from patchvote.model.pv import PV
from patchvote.model.wnff import WNFF, NeighbourGeometry

# The centre patch's own geometry in its LPCF: at the origin, axes e1 = x and e3 = z.
CENTRE_GEOMETRY = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)


class PatchVoteNet(nn.Module):
    """Args: cfg (NetConfig); k neighbours.

    forward(points, centres, neighbours, omega, geometry):
        points (P, n, 3) float32, each patch in its LPCF / r; centres (B,) int64 index of each
        neighbourhood's centre patch; neighbours (B, k) int64 indices into P; omega (B, k) WNFF
        weights; geometry (B, k, 9) neighbours in the centre's LPCF.
        -> raw (B, pv.raw_size) transformation vectors of M hypotheses; ``decode`` turns them into
        (R_l2o (B, M, 3, 3), t_l2o / r (B, M, 3), confidence logits (B, M)).
    """

    def __init__(self, cfg: NetConfig, k: int):
        super().__init__()
        self.cfg, self.k = cfg, k
        self.backbone = PointNet(cfg.backbone)
        dim = self.backbone.out_dim
        self.geometry = NeighbourGeometry(dim) if cfg.geometry and cfg.fusion != "none" and k > 0 else None
        self.wnff = WNFF() if cfg.fusion == "wnff" else None
        fused = dim * (k + 1) if cfg.fusion == "concat" else dim
        self.pv = PV(fused, cfg.head, cfg.rotation, cfg.hypotheses)
        self.register_buffer("centre_geometry", torch.tensor(CENTRE_GEOMETRY), persistent=False)

    def forward(self, points, centres, neighbours, omega, geometry):
        return self.pv(self.fused(points, centres, neighbours, omega, geometry))

    def fused(self, points, centres, neighbours, omega, geometry) -> torch.Tensor:
        """The features PV regresses from (B, F): each neighbourhood's centre patch fused with its k
        neighbours (the arguments as ``forward``'s)."""
        features = self.backbone(points)
        if self.cfg.fusion == "none" or self.k == 0:
            return features[centres]
        idx = torch.cat([centres[:, None], neighbours], dim=1)  # (B, k+1)
        group = features[idx]  # (B, k+1, F)
        if self.geometry is not None:
            centre = self.centre_geometry.expand(idx.shape[0], 1, 9)
            group = self.geometry(group, torch.cat([centre, geometry], dim=1))
        if self.wnff is not None:
            weights = torch.cat([torch.ones_like(omega[:, :1]), omega], dim=1)
            return self.wnff(group, weights)
        return group.flatten(1)

    def decode(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.pv.decode(raw)
