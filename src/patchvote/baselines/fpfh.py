"""The FPFH baseline, the usual point-cloud pipeline: FPFH features (Rusu et al. 2009) of the
voxel-sampled model and scene, RANSAC global registration on feature matches (Open3D; the scene
registered to the model, so the RANSAC fitness counts scene points explained). Several instances:
after each one, its inlier scene points are removed and the search repeats on the rest.
Classic form ('fpfh'): each instance's RANSAC poses refined by the project's ICP, the best by ICP
fitness kept, scored by it times the verification (``pipeline.verified_score``). With the back-end
('fpfh-backend'): every RANSAC pose goes through the stages 3DPVNet's hypotheses go through
(``patchvote.pipeline``), the search's next instance after the best RANSAC pose.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from patchvote.baselines.instances import SampledModel, fit_models
from patchvote.config import validate
from patchvote.errors import ConfigError, EstimationError
from patchvote.estimate import FrameContext, PoseEstimate, PoseEstimator, verified_estimates
from patchvote.geometry.sampling import estimate_normals
from patchvote.geometry.se3 import invert, transform_points
from patchvote.pipeline import Backend, BackendConfig, Hypothesis, PoseModel, SearchConfig, Segment
from patchvote.refine import refine_icp, scene_cloud

__all__ = ["FPFHConfig", "FPFHEstimator"]

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class FPFHConfig(BackendConfig):
    """Parameters of the FPFH baseline, and the back-end's sections (used by 'fpfh-backend'). Lengths
    relative to the object diameter d.

    voxel: down-sampling size / d of model and scene; normal_radius, feature_radius: scene normal and
    FPFH radii, in voxels; feature_max_nn: neighbours per FPFH histogram; distance_threshold: RANSAC
    inlier distance, in voxels; edge_length: RANSAC edge-length checker similarity; mutual_filter:
    keep only mutually nearest feature matches; restarts: RANSAC runs per instance (seeds seed,
    seed + 1, ...), the one with the best ICP fitness kept; deterministic: run RANSAC on one thread,
    where Open3D's seeded RANSAC is reproducible (across threads it is not); max_iterations,
    confidence: RANSAC stopping; inlier_distance: scene points closer than this / d to a found
    instance are removed before looking for the next; min_points: fewer remaining sampled scene
    points end the search; dense_points, seed: the model's surface sampling and the RANSAC seed.
    search: the back-end's local search runs on a mask's segment too (RANSAC's poses need it, D48).
    """

    voxel: float = 0.05
    normal_radius: float = 2.0
    feature_radius: float = 3.5
    feature_max_nn: int = 100
    distance_threshold: float = 1.5
    edge_length: float = 0.9
    mutual_filter: bool = False
    restarts: int = 5
    deterministic: bool = True
    max_iterations: int = 100000
    confidence: float = 0.999
    inlier_distance: float = 0.05
    min_points: int = 20
    dense_points: int = 20000
    seed: int = 0
    search: SearchConfig = field(default_factory=lambda: SearchConfig(masks=True))

    def __post_init__(self) -> None:
        validate(self)
        for name in ("voxel", "normal_radius", "feature_radius", "distance_threshold", "inlier_distance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"FPFHConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("edge_length", "confidence"):
            if not 0 < getattr(self, name) < 1:
                raise ConfigError(f"FPFHConfig.{name}: expected in (0, 1), got {getattr(self, name)}")
        for name in ("feature_max_nn", "max_iterations", "restarts", "min_points", "dense_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"FPFHConfig.{name}: expected >= 1, got {getattr(self, name)}")


def fpfh_cloud(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int) -> tuple[o3d.geometry.PointCloud, np.ndarray]:
    """Open3D cloud of (N, 3) mm points with (N, 3) normals, and its FPFH features (N, 33)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    feature = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return pcd, np.asarray(feature.data).T.copy()


def model_features(model: SampledModel, config: FPFHConfig) -> tuple[o3d.geometry.PointCloud, np.ndarray]:
    """The voxel-sampled model (with its exact, outward normals) and its FPFH features."""
    voxel = config.voxel * model.diameter
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    pcd.normals = o3d.utility.Vector3dVector(model.normals)
    pcd = pcd.voxel_down_sample(voxel)
    normals = np.asarray(pcd.normals)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return fpfh_cloud(np.asarray(pcd.points), normals, config.feature_radius * voxel, config.feature_max_nn)


@contextlib.contextmanager
def _threads(n: int):
    """Limit Open3D to ``n`` threads (0 = its default) inside the block; restore the limit after."""
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def _feature(data: np.ndarray) -> reg.Feature:
    f = reg.Feature()
    f.data = np.ascontiguousarray(data.T, dtype=np.float64)
    return f


class FPFHEstimator(PoseEstimator):
    """FPFH + RANSAC + ICP, or + the back-end (``backend``). ``models``: obj_id -> (SampledModel,
    (sampled model cloud, its FPFH (M, 33))); build with ``from_models``."""

    def __init__(self, models: dict[int, tuple[SampledModel, tuple[o3d.geometry.PointCloud, np.ndarray]]],
                 config: FPFHConfig, backend: bool = False):
        super().__init__({i: m.diameter for i, (m, _) in models.items()}, config)
        self.models = models
        self.method = "fpfh-backend" if backend else "fpfh"
        self.backend = Backend(config) if backend else None

    @classmethod
    def from_models(cls, models_dir: str | Path, obj_ids: list[int] | None = None, config: FPFHConfig = FPFHConfig(),
                    backend: bool = False) -> FPFHEstimator:
        """Compute the model features of each object of a BOP models folder (models_info.json + PLYs)."""
        models = fit_models(models_dir, obj_ids, config.dense_points, config.seed,
                            lambda m: model_features(m, config), "FPFH model features")
        return cls(models, config, backend)

    def pose_model(self, obj_id: int) -> PoseModel:
        return self.models[obj_id][0].pose

    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext,
                        whole_scene: bool = False) -> list[PoseEstimate]:
        """Up to ``max_instances`` poses in ``cloud`` (N, 3) mm, camera frame, best first; classic score:
        share of the cloud's points within the final ICP distance of the instance (its ICP fitness on
        the points left by earlier instances, times their share of the cloud) times the verification."""
        (model, (model_pcd, model_fpfh)), cfg = self.models[obj_id], self.config
        voxel = cfg.voxel * model.diameter
        start = time.perf_counter()
        points = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)).voxel_down_sample(voxel).points)
        if len(points) < cfg.min_points:
            raise EstimationError(f"only {len(points)} scene points after sampling at {cfg.voxel} x diameter; "
                                  f"at least {cfg.min_points} needed")
        scene_pcd, scene_fpfh = fpfh_cloud(points, estimate_normals(points, cfg.normal_radius * voxel),
                                           cfg.feature_radius * voxel, cfg.feature_max_nn)
        features = time.perf_counter() - start
        model_feature = _feature(model_fpfh)
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length),
                    reg.CorrespondenceCheckerBasedOnDistance(cfg.distance_threshold * voxel)]
        criteria = reg.RANSACConvergenceCriteria(cfg.max_iterations, cfg.confidence)
        keep = np.ones(len(points), dtype=bool)      # sampled scene points not yet explained
        rest = np.asarray(cloud, dtype=np.float64)   # full-resolution points not yet explained
        out: list[PoseEstimate] = []
        hyps: list[Hypothesis] = []
        taken = cfg.inlier_distance * model.diameter
        rounds, ransac_seconds = 0, 0.0
        while rounds < max_instances and keep.sum() >= cfg.min_points and len(rest) >= cfg.min_points:
            start = time.perf_counter()
            scene = scene_pcd.select_by_index(np.flatnonzero(keep))
            scene_feature = _feature(scene_fpfh[keep])
            coarse, fitness = [], []
            with _threads(1 if cfg.deterministic else 0):
                for restart in range(cfg.restarts):
                    o3d.utility.random.seed(cfg.seed + restart)
                    ransac = reg.registration_ransac_based_on_feature_matching(
                        scene, model_pcd, scene_feature, model_feature, cfg.mutual_filter, cfg.distance_threshold * voxel,
                        reg.TransformationEstimationPointToPoint(False), 3, checkers, criteria)
                    coarse.append(invert(np.asarray(ransac.transformation, dtype=np.float64)))
                    fitness.append(ransac.fitness)
            mid = time.perf_counter()
            rounds += 1
            ransac_seconds += mid - start
            if self.backend is not None:  # the generator: every RANSAC pose; the next instance after the best
                hyps += [Hypothesis(T, float(f)) for T, f in zip(coarse, fitness)]
                best_T = coarse[int(np.argmax(fitness))]
            else:
                rest_cloud = scene_cloud(rest, model.icp.diameter)
                icp = refine_icp(model.icp, rest_cloud, np.array(coarse))
                best = int(np.argmax(icp.fitness))
                best_T = icp.T_m2c[best]
                timings = {"features": features if not out else 0.0, "ransac": mid - start, "icp": time.perf_counter() - mid}
                share = icp.fitness[best] * len(rest) / len(cloud)  # ICP fitness as a share of the whole object cloud
                out.append(PoseEstimate(obj_id, best_T, float(np.clip(share, 0.0, 1.0)), 0, timings))
            tree = cKDTree(transform_points(best_T, model.points))
            keep &= tree.query(points, distance_upper_bound=taken)[0] > taken
            rest = rest[tree.query(rest, distance_upper_bound=taken)[0] > taken]
        if self.backend is None:
            return verified_estimates(out, model.pose, cloud, frame)
        timings = {"features": features, "ransac": ransac_seconds}
        found = self.backend.run(model.pose, hyps, Segment(cloud, max_instances, frame, model.diameter, seed=cfg.seed,
                                                       whole_scene=whole_scene), timings)
        return [PoseEstimate(obj_id, h.T_m2c, h.score, 0, dict(timings)) for h in found]
