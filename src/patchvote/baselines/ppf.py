"""The PPF baseline: OpenCV's point-pair-feature detector (Drost et al. 2010, ``cv2.ppf_match_3d``).
Classic form ('ppf'): its best hypotheses refined with the project's ICP (``patchvote.refine``; OpenCV's
own ICP diverges on partial views), kept by the ICP fitness and scored by it times the verification
(``pipeline.verified_score``, every method's score). With the back-end ('ppf-backend'): its
hypotheses go through the stages 3DPVNet's go through (``patchvote.pipeline``).

The detector is trained on the model subsampled (farthest points) to a few hundred points with their
normals: its training time grows steeply with the model size (about 3 s at 700 points).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from patchvote.baselines.instances import SampledModel, fit_models
from patchvote.config import validate
from patchvote.errors import ConfigError, EstimationError
from patchvote.estimate import FrameContext, PoseEstimate, PoseEstimator, verified_estimates
from patchvote.geometry.sampling import estimate_normals, farthest_point_sampling
from patchvote.pipeline import Backend, BackendConfig, Hypothesis, PoseModel, Segment, distinct_instances
from patchvote.refine import refine_icp, scene_cloud

__all__ = ["PPFConfig", "PPFEstimator"]


@dataclass(frozen=True)
class PPFConfig(BackendConfig):
    """Parameters of the PPF baseline, and the back-end's sections (used by 'ppf-backend'). Lengths
    relative to the object diameter d.

    model_points: farthest-point subsample of the dense model used for training; sampling_step:
    OpenCV ``relativeSamplingStep`` (model sampling distance / d); distance_step:
    ``relativeDistanceStep`` (PPF distance quantisation / d); num_angles: PPF angle bins;
    scene_voxel: scene sampling distance / d (``relativeSceneDistance``); keypoint_fraction: share of
    the sampled scene points used as reference points (``relativeSceneSampleStep``); normal_radius:
    scene normal estimation radius / d; hypotheses: detector hypotheses refined per sought instance
    (classic form); dense_points, seed: the model's surface sampling (for ICP and the training
    subsample; seed also of the back-end's draws).
    """

    model_points: int = 500
    sampling_step: float = 0.05
    distance_step: float = 0.05
    num_angles: int = 30
    scene_voxel: float = 0.04
    keypoint_fraction: float = 0.2
    normal_radius: float = 0.05
    hypotheses: int = 5
    dense_points: int = 20000
    seed: int = 0

    def __post_init__(self) -> None:
        validate(self)
        for name in ("sampling_step", "distance_step", "scene_voxel", "normal_radius"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PPFConfig.{name}: expected > 0, got {getattr(self, name)}")
        if not 0 < self.keypoint_fraction <= 1:
            raise ConfigError(f"PPFConfig.keypoint_fraction: expected in (0, 1], got {self.keypoint_fraction}")
        for name in ("model_points", "num_angles", "hypotheses", "dense_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"PPFConfig.{name}: expected >= 1, got {getattr(self, name)}")


def train_detector(model: SampledModel, config: PPFConfig) -> cv2.ppf_match_3d.PPF3DDetector:
    """A PPF3DDetector trained on ``config.model_points`` farthest points of the model with normals."""
    idx = farthest_point_sampling(model.points, config.model_points)
    detector = cv2.ppf_match_3d.PPF3DDetector(config.sampling_step, config.distance_step, config.num_angles)
    detector.trainModel(np.hstack([model.points[idx], model.normals[idx]]).astype(np.float32))
    return detector


class PPFEstimator(PoseEstimator):
    """PPF + ICP, or PPF + the back-end (``backend``). ``models``: obj_id -> (SampledModel, trained
    detector); build with ``from_models``."""

    def __init__(self, models: dict[int, tuple[SampledModel, cv2.ppf_match_3d.PPF3DDetector]], config: PPFConfig,
                 backend: bool = False):
        super().__init__({i: m.diameter for i, (m, _) in models.items()}, config)
        self.models = models
        self.method = "ppf-backend" if backend else "ppf"
        self.backend = Backend(config) if backend else None

    @classmethod
    def from_models(cls, models_dir: str | Path, obj_ids: list[int] | None = None, config: PPFConfig = PPFConfig(),
                    backend: bool = False) -> PPFEstimator:
        """Train one detector per object of a BOP models folder (models_info.json + PLYs)."""
        models = fit_models(models_dir, obj_ids, config.dense_points, config.seed,
                            lambda m: train_detector(m, config), "PPF training")
        return cls(models, config, backend)

    def pose_model(self, obj_id: int) -> PoseModel:
        return self.models[obj_id][0].pose

    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext,
                        whole_scene: bool = False) -> list[PoseEstimate]:
        """Up to ``max_instances`` poses in ``cloud`` (N, 3) mm, camera frame, best first; classic score:
        the ICP fitness (share of the cloud within the final ICP distance) times the verification; votes:
        the detector's votes for the hypothesis."""
        model, detector = self.models[obj_id]
        cfg, d = self.config, model.diameter
        start = time.perf_counter()
        scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)).voxel_down_sample(cfg.scene_voxel * d)
        points = np.asarray(scene.points)
        if len(points) < 10:
            raise EstimationError(f"only {len(points)} scene points after sampling at {cfg.scene_voxel} x diameter; at least 10 needed")
        normals = estimate_normals(points, cfg.normal_radius * d)
        # The scene is already sampled; OpenCV samples it again at the same distance (a no-op in effect).
        poses = detector.match(np.hstack([points, normals]).astype(np.float32), cfg.keypoint_fraction, cfg.scene_voxel)
        timings = {"detect": time.perf_counter() - start}
        if not poses:
            raise EstimationError("the PPF detector returned no hypothesis")
        if self.backend is not None:
            most = max(p.numVotes for p in poses)
            hyps = [Hypothesis(np.asarray(p.pose, dtype=np.float64), p.numVotes / most, p.numVotes) for p in poses]
            segment = Segment(cloud, max_instances, frame, d, seed=cfg.seed, whole_scene=whole_scene)
            found = self.backend.run(model.pose, hyps, segment, timings)
            return [PoseEstimate(obj_id, h.T_m2c, h.score, int(h.support), dict(timings)) for h in found]
        start = time.perf_counter()
        poses = poses[: cfg.hypotheses * max_instances]
        scene = scene_cloud(cloud, model.icp.diameter)
        refined = refine_icp(model.icp, scene, np.array([p.pose for p in poses], dtype=np.float64))
        best = distinct_instances(model.pose, refined, max_instances)
        timings["icp"] = time.perf_counter() - start
        return verified_estimates([PoseEstimate(obj_id, refined.T_m2c[i], float(refined.fitness[i]),
                                                int(poses[i].numVotes), dict(timings)) for i in best],
                                  model.pose, cloud, frame)
