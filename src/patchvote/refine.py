"""Refinement: coarse-to-fine point-to-plane ICP (Open3D) of a scene segment onto the object model.

The scene points are registered *to* the model (whose normals are exact), so every scene point has a
true counterpart and the model's hidden side cannot attract it; the pose is the inverse of the result.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from patchvote.geometry.se3 import invert

__all__ = ["ModelCloud", "IcpResult", "scene_cloud", "refine_icp"]

# Correspondence distances of the coarse-to-fine schedule, as fractions of the object diameter.
SCHEDULE = (0.1, 0.05, 0.025)


class ModelCloud:
    """A dense model cloud with normals in the model frame, prepared once per object for ICP.

    Args: points (N, 3) mm and normals (N, 3) unit, model frame; diameter mm.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, diameter: float):
        self.points = np.asarray(points, dtype=np.float64)
        self.diameter = float(diameter)
        self.cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        self.cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))


@dataclass(frozen=True)
class IcpResult:
    """T_m2c (4, 4) refined pose; fitness: fraction of scene points within the last correspondence
    distance of the model; rmse: their RMS distance, mm."""

    T_m2c: np.ndarray
    fitness: float
    rmse: float


def scene_cloud(scene_points: np.ndarray, diameter: float, voxel: float = 0.05) -> o3d.geometry.PointCloud:
    """A segment prepared once for the ICPs of all its hypotheses. Args: scene_points (N, 3) mm, camera
    frame; diameter: the object's, mm; voxel: down-sampling size / diameter (0 = none)."""
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(scene_points, dtype=np.float64)))
    return scene.voxel_down_sample(voxel * diameter) if voxel > 0 else scene


def refine_icp(model: ModelCloud, scene: o3d.geometry.PointCloud, T_m2c: np.ndarray,
               schedule: tuple[float, ...] = SCHEDULE, iterations: int = 10) -> IcpResult:
    """Refine a pose.

    Args: model; scene: the object's segment (``scene_cloud``); T_m2c (4, 4) initial pose; schedule:
    correspondence distances / diameter; iterations per stage.
    Returns: IcpResult.
    """
    T_c2m = invert(T_m2c)
    result = None
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    for frac in schedule:
        result = o3d.pipelines.registration.registration_icp(
            scene, model.cloud, frac * model.diameter, T_c2m, estimation, criteria)
        T_c2m = np.asarray(result.transformation)
    return IcpResult(invert(T_c2m), float(result.fitness), float(result.inlier_rmse))
