"""Refinement: coarse-to-fine point-to-plane ICP of a scene segment onto the object model, all of a
segment's hypotheses at once.

The scene points are registered *to* the model (whose normals are exact), so every scene point has a
true counterpart and the model's hidden side cannot attract it; the pose is the inverse of the result.
A scene point's counterpart is looked up, not searched: the model sample nearest to the centre of the
grid cell it falls in (cells of ``CELL`` x D, a table built once per model, out to the schedule's
largest distance around it). Each step is Open3D's point-to-plane step (the linearised least squares,
its solution applied as Z-Y-X angles), for every hypothesis in one set of array operations; a
hypothesis whose step moved it less than ``CONVERGED`` leaves its stage (the table's lookups make later
steps wander by about 1e-3 rad rather than settle).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from patchvote.geometry.se3 import invert, transform_points

__all__ = ["ModelCloud", "IcpResult", "scene_cloud", "refine_icp"]

# Correspondence distances of the coarse-to-fine schedule, as fractions of the object diameter.
SCHEDULE = (0.1, 0.05, 0.025)
CONVERGED = 1e-2  # a step's largest angle (rad) and shift (/ D) below which a hypothesis leaves its stage
CELL = 1 / 64  # closest-sample table cell, / D: its lookups miss the nearest sample by < 0.014 D


class ModelCloud:
    """A dense model cloud with normals in the model frame, its KD-tree (``tree``) and its closest-sample
    table, prepared once per object for ICP and for inlier tests.

    Args: points (N, 3) mm and normals (N, 3) unit, model frame; diameter mm; reach: the largest
    correspondence distance / D the table serves.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, diameter: float, reach: float = max(SCHEDULE)):
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self.diameter = float(diameter)
        self.reach = reach * self.diameter
        self.cell = cell = CELL * self.diameter
        # The cells' lattice is the one of ICP's reach, extended by whole cells: a larger reach changes no lookup.
        icp = max(SCHEDULE) * self.diameter
        self.origin = self.points.min(axis=0) - icp - max(0.0, np.ceil((self.reach - icp) / cell)) * cell
        self.shape = (np.ceil((self.points.max(axis=0) + self.reach - self.origin) / cell) + 1).astype(np.int64)
        centres = np.stack(np.meshgrid(*(self.origin[k] + (np.arange(self.shape[k]) + 0.5) * cell for k in range(3)),
                                       indexing="ij"), axis=-1).reshape(-1, 3)
        # A cell farther than reach from every sample keeps sample 0: any point in it is beyond reach of all.
        self.tree = cKDTree(self.points)
        distance, nearest = self.tree.query(centres, distance_upper_bound=self.reach + cell)
        self.nearest = np.where(nearest < len(self.points), nearest, 0).astype(np.int32)
        self.distance = distance  # (cells,) mm from each cell's centre to its nearest sample, inf beyond reach + cell
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])

    def within(self, p: np.ndarray, radius: float) -> np.ndarray:
        """Whether each point p (..., 3) mm, model frame, lies within ``radius`` mm of a sample, exactly: the
        table decides where a point's whole cell lies nearer or farther than that, the KD-tree elsewhere.
        Returns: (...) bool."""
        if radius > self.reach:
            return self.tree.query(p, distance_upper_bound=radius)[0] < radius
        f = (p - self.origin) / self.cell
        inside = np.all((f >= 0) & (f < self.shape), axis=-1)  # outside: farther than reach from every sample
        d = self.distance[self._cell(f)]
        slack = np.sqrt(3) / 2 * self.cell * (1 + 1e-9)  # a point lies at most half a cell's diagonal from its centre
        near = (inside & (d + slack < radius)).reshape(-1)
        unsure = np.flatnonzero((inside & (d + slack >= radius) & (d - slack < radius)).reshape(-1))
        near[unsure] = self.tree.query(p.reshape(-1, 3)[unsure], distance_upper_bound=radius)[0] < radius
        return near.reshape(p.shape[:-1])

    def closest(self, p: np.ndarray) -> np.ndarray:
        """The table's sample for each point p (..., 3) mm, model frame: the nearest sample to within
        a cell where one lies within reach. Returns: (...) indices into ``points``."""
        return self.nearest[self._cell((p - self.origin) / self.cell)]

    def _cell(self, f: np.ndarray) -> np.ndarray:
        """The flat table index (...) int64 of each point at f (..., 3), its offset from ``origin`` in
        cells; the nearest border cell for one outside the table."""
        ijk = np.minimum(np.maximum(f, 0), self.shape - 1).astype(np.int64)
        return ijk[..., 0] * self.strides[0] + ijk[..., 1] * self.strides[1] + ijk[..., 2]


@dataclass(frozen=True)
class IcpResult:
    """T_m2c (H, 4, 4) refined poses; fitness (H,): fraction of scene points within the last
    correspondence distance of the model."""

    T_m2c: np.ndarray
    fitness: np.ndarray


def scene_cloud(scene_points: np.ndarray, diameter: float, voxel: float = 0.05) -> np.ndarray:
    """A segment prepared once for the ICPs of all its hypotheses. Args: scene_points (N, 3) mm, camera
    frame; diameter: the object's, mm; voxel: down-sampling size / diameter (0 = none).
    Returns: (M, 3) mm, a point per occupied voxel (Open3D's voxel down-sampling)."""
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(scene_points, dtype=np.float64)))
    return np.asarray((scene.voxel_down_sample(voxel * diameter) if voxel > 0 else scene).points)


def _zyx(x: np.ndarray) -> np.ndarray:
    """Rotations Rz(x2) Ry(x1) Rx(x0). Args: x (H, 3) radians. Returns: (H, 3, 3)."""
    (ca, cb, cg), (sa, sb, sg) = np.cos(x.T), np.sin(x.T)
    return np.stack([cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa,
                     sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa,
                     -sb, cb * sa, cb * ca], axis=-1).reshape(-1, 3, 3)


def _correspondences(model: ModelCloud, scene: np.ndarray, T_c2m: np.ndarray, limit: float):
    """The scene (M, 3) mm in the model frame under each of T_c2m (H, 4, 4), each point's table sample,
    its offset from it and whether that is below sqrt(limit) mm. Returns: p (H, M, 3) mm, i (H, M), e
    (H, M, 3) mm, near (H, M)."""
    p = transform_points(T_c2m, scene)
    i = model.closest(p)
    e = p - model.points[i]
    return p, i, e, np.einsum("hmi,hmi->hm", e, e) < limit


def refine_icp(model: ModelCloud, scene: np.ndarray, T_m2c: np.ndarray,
               schedule: tuple[float, ...] = SCHEDULE, iterations: int = 10) -> IcpResult:
    """Refine poses.

    Args: model; scene (M, 3) mm: the object's segment (``scene_cloud``); T_m2c (H, 4, 4) initial poses;
    schedule: correspondence distances / D, each at most the model's reach; iterations per stage.
    Returns: IcpResult of the H poses.
    """
    if max(schedule) * model.diameter > model.reach * (1 + 1e-9):
        raise ValueError(f"ICP schedule {schedule} reaches beyond the model table's {model.reach / model.diameter:g} D")
    T_c2m = invert(np.asarray(T_m2c, dtype=np.float64).reshape(-1, 4, 4))
    for frac in schedule:
        limit = (frac * model.diameter) ** 2
        active = np.arange(len(T_c2m))  # the hypotheses still moving in this stage
        for _ in range(iterations):
            if not len(active):
                break
            p, i, e, near = _correspondences(model, scene, T_c2m[active], limit)
            n = model.normals[i] * near[..., None]  # a point without counterpart adds nothing
            A = np.empty(p.shape[:2] + (7,))  # d residual / (angles, translation) = (p x n, n), and the residual
            A[..., 0] = p[..., 1] * n[..., 2] - p[..., 2] * n[..., 1]
            A[..., 1] = p[..., 2] * n[..., 0] - p[..., 0] * n[..., 2]
            A[..., 2] = p[..., 0] * n[..., 1] - p[..., 1] * n[..., 0]
            A[..., 3:6] = n
            A[..., 6] = np.einsum("hmi,hmi->hm", e, n)
            ATA = np.swapaxes(A, 1, 2) @ A  # J^T J and J^T r in one product
            JTJ, JTr = ATA[:, :6, :6], ATA[:, :6, 6]
            solvable = (near.sum(axis=1) >= 6) & (np.abs(np.linalg.det(JTJ)) > np.finfo(float).eps)
            x = np.zeros((len(active), 6))
            x[solvable] = -np.linalg.solve(JTJ[solvable], JTr[solvable][..., None])[..., 0]
            U = np.zeros((len(active), 4, 4))
            U[:, :3, :3], U[:, :3, 3], U[:, 3, 3] = _zyx(x[:, :3]), x[:, 3:], 1.0
            T_c2m[active] = U @ T_c2m[active]
            moving = np.maximum(np.abs(x[:, :3]).max(axis=1), np.abs(x[:, 3:]).max(axis=1) / model.diameter) >= CONVERGED
            active = active[moving]
    *_, near = _correspondences(model, scene, T_c2m, (schedule[-1] * model.diameter) ** 2)
    return IcpResult(invert(T_c2m), near.mean(axis=1))
