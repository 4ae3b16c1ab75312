"""Training 3DPVNet from a CAD model alone: training patches, the loop, checkpoints, DDP."""
