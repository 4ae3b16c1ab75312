"""From a mask to an object cloud: the depth pixels under an object's mask, back-projected."""
from __future__ import annotations

import numpy as np

from patchvote.errors import EstimationError
from patchvote.geometry.camera import depth_to_cloud

__all__ = ["object_cloud"]


def object_cloud(depth: np.ndarray, K: np.ndarray, mask: np.ndarray, min_points: int = 1) -> np.ndarray:
    """The object's points. Args: depth (H, W) mm; K (3, 3); mask (H, W) bool; min_points: fewer
    valid pixels raise. Returns: (N, 3) mm, camera frame. Raises EstimationError with the reason."""
    if mask.shape != depth.shape:
        raise EstimationError(f"mask of shape {mask.shape} does not match the depth image {depth.shape}")
    if not mask.any():
        raise EstimationError("empty mask")
    points = depth_to_cloud(depth, K, mask)[0]
    if len(points) < min_points:
        raise EstimationError(f"only {len(points)} valid depth pixels under the mask ({int(mask.sum())} px), "
                              f"at least {min_points} needed")
    return points
