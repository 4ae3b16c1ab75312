"""patchvote: 6D pose estimation of known rigid objects in RGB-D images by patch-level 3D Hough voting
(3DPVNet, Liu et al.). Millimetres and BOP conventions everywhere; a pose is ``T_m2c`` (4x4, model to
camera)."""
from patchvote.errors import (
    BopFormatError,
    CheckpointError,
    ConfigError,
    EstimationError,
    MeshError,
    PatchvoteError,
)

__version__ = "0.1.0"

__all__ = [
    "BopFormatError",
    "CheckpointError",
    "ConfigError",
    "EstimationError",
    "MeshError",
    "PatchvoteError",
    "__version__",
]
