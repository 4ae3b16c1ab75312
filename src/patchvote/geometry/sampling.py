"""Point sampling: farthest point sampling, voxels and normals (Open3D). Points are (N, 3) mm."""
from __future__ import annotations

import numpy as np
import open3d as o3d

__all__ = ["farthest_point_sampling", "voxel_cells", "estimate_normals"]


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
    cloud = _cloud(points)
    # Each point carries its index as its colour, which Open3D's selection keeps.
    cloud.colors = o3d.utility.Vector3dVector(np.repeat(np.arange(n, dtype=np.float64)[:, None], 3, axis=1))
    return np.asarray(cloud.farthest_point_down_sample(m, start).colors)[:, 0].astype(np.int64)


def voxel_cells(points: np.ndarray, size: float) -> tuple[np.ndarray, int]:
    """The cubic voxels of edge ``size`` mm that ``points`` (N, 3) mm occupy, numbered in the
    lexicographic order of their integer coordinates (``np.unique(..., axis=0)``'s order). Returns:
    each point's voxel (N,) int64, and the number of occupied voxels."""
    cell = np.floor(np.asarray(points, dtype=np.float64) / size).astype(np.int64)
    if not len(cell):
        return np.zeros(0, np.int64), 0
    cell -= cell.min(axis=0)
    span = cell.max(axis=0) + 1
    # One integer per voxel, ordered as its coordinates (x, then y, then z): a 1-D unique, not a row sort.
    key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
    keys, inverse = np.unique(key, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64), len(keys)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30, camera: np.ndarray | None = None) -> np.ndarray:
    """Unit normals by local PCA, oriented toward ``camera`` (default: the origin, i.e. the camera of a
    camera-frame cloud). Args: points (N, 3) mm; radius mm. Returns: (N, 3)."""
    pcd = _cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3) if camera is None else np.asarray(camera, float))
    return np.asarray(pcd.normals)
