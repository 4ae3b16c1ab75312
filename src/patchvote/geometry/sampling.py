"""Point sampling: farthest point sampling and normals (Open3D). Points are (N, 3) mm."""
from __future__ import annotations

import numpy as np
import open3d as o3d

__all__ = ["farthest_point_sampling", "estimate_normals"]


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def farthest_point_sampling(points: np.ndarray, m: int, start: int = 0) -> np.ndarray:
    """Indices of ``m`` points chosen greedily, each the farthest from those already chosen.

    Args: points (N, 3); m <= N; start: index of the first point. Returns: (m,) int64 indices, distinct,
    in ascending order (Open3D keeps the cloud's order, not the order of selection).
    """
    n = len(points)
    if m >= n:
        return np.arange(n)
    sampled = np.asarray(_cloud(points).farthest_point_down_sample(m, start).points)
    # Open3D returns coordinates, exact copies of cloud points: each one's nearest cloud point is its
    # index, the argmin over the cloud of |p|^2 / 2 - s.p (centred, blocks of 2^22 distances).
    mean = points.mean(axis=0)
    p, s = points - mean, sampled - mean
    half = 0.5 * (p * p).sum(axis=1)
    rows = max(1, (1 << 22) // n)
    return np.concatenate([np.argmin(half - s[i:i + rows] @ p.T, axis=1) for i in range(0, m, rows)]).astype(np.int64)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30, camera: np.ndarray | None = None) -> np.ndarray:
    """Unit normals by local PCA, oriented toward ``camera`` (default: the origin, i.e. the camera of a
    camera-frame cloud). Args: points (N, 3) mm; radius mm. Returns: (N, 3)."""
    pcd = _cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3) if camera is None else np.asarray(camera, float))
    return np.asarray(pcd.normals)
