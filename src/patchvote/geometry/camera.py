"""Pinhole camera: depth image <-> point cloud <-> pixels. Depth in mm, K is 3x3 (BOP ``cam_K``),
pixel (u, v) = (column, row); a pixel's centre is at integer coordinates, as in BOP and OpenCV."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from patchvote.errors import PatchvoteError

__all__ = ["LM_K", "LM_SIZE", "check_K", "depth_to_cloud", "project", "pixel_rays"]

# The LineMOD / LM-O camera (BOP ``camera.json`` of lm and lmo): intrinsics and image size (W, H).
LM_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
LM_K.flags.writeable = False
LM_SIZE = (640, 480)


def check_K(K: np.ndarray, image_shape: tuple[int, int] | None = None, where: str = "K") -> np.ndarray:
    """Validate intrinsics. Args: K (3, 3) finite, fx, fy > 0; image_shape (H, W) whose principal point
    must lie inside. Returns: K as float64. Raises PatchvoteError naming ``where``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise PatchvoteError(f"{where}: expected a 3x3 intrinsic matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise PatchvoteError(f"{where}: intrinsic matrix has non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise PatchvoteError(f"{where}: expected fx, fy > 0 and last row (0, 0, 1), got {K.tolist()}")
    if image_shape is not None:
        h, w = image_shape
        if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
            raise PatchvoteError(
                f"{where}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the {w}x{h} image"
            )
    return K


def depth_to_cloud(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid depth pixels (finite, > 0), optionally within ``mask``.

    Args: depth (H, W) mm; K (3, 3); mask (H, W) bool or None.
    Returns: points (N, 3) float64 mm in the camera frame; pixels (N, 2) int (u, v).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise PatchvoteError(f"depth: expected an (H, W) image, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise PatchvoteError(f"mask: expected shape {depth.shape} (the depth image's), got {mask.shape}")
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1)


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Args: points (..., 3) mm camera frame, z > 0; K (3, 3). Returns: (..., 2) float pixel (u, v)."""
    p = np.asarray(points, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return p[..., :2] / p[..., 2:3]


@lru_cache(maxsize=8)
def _pixel_rays(k: tuple[float, ...], width: int, height: int) -> np.ndarray:
    fx, cx, fy, cy = k[0], k[2], k[4], k[5]
    rays = np.ones((height, width, 3), dtype=np.float32)
    rays[..., 0] = ((np.arange(width) - cx) / fx)[None, :]
    rays[..., 1] = ((np.arange(height) - cy) / fy)[:, None]
    rays.flags.writeable = False
    return rays


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The viewing ray of every pixel, ``K^-1 (u, v, 1)``, so that a point at depth z on it is
    ``z * ray``. Args: K (3, 3) (no skew); image size px. Returns: (H, W, 3) float32, read-only,
    cached for the last few cameras."""
    return _pixel_rays(tuple(float(x) for x in np.asarray(K, dtype=np.float64).ravel()), int(width), int(height))
