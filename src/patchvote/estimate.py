"""Pose estimation behind one interface: ``PoseEstimator.estimate(depth, K, targets)``.

Every method (3DPVNet and the classical baselines) implements ``estimate_object`` on one object's
cloud; the shared part here validates the frame, cuts the object clouds and turns per-target failures
into logged skips, so a bad target never stops a run.
"""
from __future__ import annotations

import abc
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from patchvote.errors import EstimationError, PatchvoteError
from patchvote.geometry.camera import check_K
from patchvote.segment.masks import object_cloud

__all__ = ["Target", "PoseEstimate", "Skip", "FrameContext", "PoseEstimator"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Target:
    """What to find: obj_id, and either its mask (H, W) bool or its cloud (N, 3) mm camera frame.
    max_instances: at most this many poses are returned for it (BOP ``inst_count``)."""

    obj_id: int
    mask: np.ndarray | None = None
    cloud: np.ndarray | None = None
    max_instances: int = 1


@dataclass(frozen=True)
class PoseEstimate:
    """One estimated instance. T_m2c (4, 4) float64 mm; score in [0, 1], higher is better; votes:
    supporting votes (0 for methods without votes); timings: seconds per stage."""

    obj_id: int
    T_m2c: np.ndarray
    score: float
    votes: int = 0
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def R(self) -> np.ndarray:
        return self.T_m2c[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_m2c[:3, 3]


@dataclass(frozen=True)
class Skip:
    """A target for which no pose was produced, and why."""

    obj_id: int
    reason: str


@dataclass(frozen=True)
class FrameContext:
    """The whole frame, for methods that score hypotheses against it. depth (H, W) mm; K (3, 3)."""

    depth: np.ndarray
    K: np.ndarray


class PoseEstimator(abc.ABC):
    """Base of every pose estimation method. Subclasses set ``method`` (the results-file METHOD name)
    and ``obj_ids`` and implement ``estimate_object``."""

    method: str = ""
    obj_ids: frozenset[int] = frozenset()
    min_points: int = 50

    def __init__(self) -> None:
        self.skips: list[Skip] = []

    @abc.abstractmethod
    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext) -> list[PoseEstimate]:
        """Poses of up to ``max_instances`` instances of ``obj_id`` in ``cloud`` (N, 3) mm, camera
        frame, best first. Raise EstimationError when the input cannot be used."""

    def estimate(self, depth: np.ndarray, K: np.ndarray, targets: list[Target]) -> list[PoseEstimate]:
        """Estimate the poses of all targets of one frame.

        Args: depth (H, W) mm (0 or non-finite = missing); K (3, 3); targets.
        Returns: estimates of every target that could be processed, in target order. Targets that
        could not are recorded in ``self.skips`` (cleared at each call) and logged.
        """
        self.skips = []
        depth = np.asarray(depth, dtype=np.float32)
        try:
            if depth.ndim != 2:
                raise EstimationError(f"depth: expected an (H, W) image, got shape {depth.shape}")
            K = check_K(K, depth.shape)
            if not np.any(np.isfinite(depth) & (depth > 0)):
                raise EstimationError("depth image has no valid (finite, positive) pixel")
        except PatchvoteError as e:
            for t in targets:
                self._skip(t.obj_id, str(e))
            return []
        frame = FrameContext(depth, K)
        out: list[PoseEstimate] = []
        for t in targets:
            try:
                if t.obj_id not in self.obj_ids:
                    raise EstimationError(f"unknown object id {t.obj_id}; this estimator knows {sorted(self.obj_ids)}")
                start = time.perf_counter()
                if t.cloud is not None:
                    cloud = np.asarray(t.cloud, dtype=np.float64)
                    cloud = cloud[np.all(np.isfinite(cloud), axis=1)] if cloud.ndim == 2 and cloud.shape[1:] == (3,) else None
                    if cloud is None or len(cloud) < self.min_points:
                        raise EstimationError(f"object cloud needs at least {self.min_points} finite (N, 3) points")
                elif t.mask is not None:
                    cloud = object_cloud(depth, K, np.asarray(t.mask, dtype=bool), self.min_points)
                else:
                    raise EstimationError("target has neither a mask nor a cloud")
                cut = time.perf_counter() - start
                for e in self.estimate_object(t.obj_id, cloud, t.max_instances, frame)[: t.max_instances]:
                    e.timings["cloud"] = cut
                    out.append(e)
            except EstimationError as e:
                self._skip(t.obj_id, str(e))
        return out

    def _skip(self, obj_id: int, reason: str) -> None:
        self.skips.append(Skip(obj_id, reason))
        log.warning("%s: no pose for object %d: %s", self.method, obj_id, reason)
