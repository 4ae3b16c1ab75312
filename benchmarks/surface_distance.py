"""Exact distance of camera-frame points to a GT-posed model surface (Open3D raycasting scene): how
the mask benchmarks tell object points from background, occluder and mixed pixels."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from patchvote.bop.dataset import BopDataset
from patchvote.geometry.se3 import invert, transform_points


class SurfaceDistance:
    """Distance (mm) of camera-frame points to the GT-posed model surfaces of a dataset's objects."""

    def __init__(self, dataset: BopDataset, obj_ids: list[int]):
        self.scenes = {}
        for o in obj_ids:
            m = dataset.model(o)
            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
            self.scenes[o] = s

    def __call__(self, obj_id: int, T_m2c: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Args: points (N, 3) mm camera frame; T_m2c (4, 4). Returns: (N,) mm."""
        local = transform_points(invert(T_m2c), points).astype(np.float32)
        return self.scenes[obj_id].compute_distance(o3d.core.Tensor(local)).numpy()
