"""Point sampling and neighbourhoods: farthest point sampling, r-ball query, k nearest neighbours,
normals. KD-trees from scipy; FPS and normals from Open3D. Points are (N, 3) mm."""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

__all__ = ["farthest_point_sampling", "ball_query", "knn", "estimate_normals"]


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
    sampled = _cloud(points).farthest_point_down_sample(m, start)
    # Open3D returns coordinates; the sampled points are exact copies, so a KD-tree finds their indices.
    _, idx = cKDTree(points).query(np.asarray(sampled.points), k=1)
    return idx.astype(np.int64)


def ball_query(points: np.ndarray, centres: np.ndarray, radius: float, tree: cKDTree | None = None) -> list[np.ndarray]:
    """Indices of ``points`` within ``radius`` of each centre.

    Args: points (N, 3); centres (M, 3); radius mm; tree: a prebuilt ``cKDTree(points)``.
    Returns: M sorted int64 index arrays.
    """
    tree = tree if tree is not None else cKDTree(points)
    return [np.sort(np.asarray(i, dtype=np.int64)) for i in tree.query_ball_point(centres, radius)]


def knn(points: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of each query, nearest first.

    Args: points (N, 3), queries (M, 3), k <= N. Returns: dist (M, k) mm, idx (M, k) int64.
    """
    dist, idx = cKDTree(points).query(queries, k=k)
    return np.asarray(dist).reshape(len(queries), k), np.asarray(idx, dtype=np.int64).reshape(len(queries), k)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30, camera: np.ndarray | None = None) -> np.ndarray:
    """Unit normals by local PCA, oriented toward ``camera`` (default: the origin, i.e. the camera of a
    camera-frame cloud). Args: points (N, 3) mm; radius mm. Returns: (N, 3)."""
    pcd = _cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3) if camera is None else np.asarray(camera, float))
    return np.asarray(pcd.normals)
