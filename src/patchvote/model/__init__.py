"""3DPVNet: PointNet backbone, WNFF fusion and the PV regression head."""
from patchvote.model.net import PatchVoteNet

__all__ = ["PatchVoteNet"]
