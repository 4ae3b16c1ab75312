"""Pose estimation behind one interface: ``PoseEstimator.estimate(depth, K, targets)``.

Every method (3DPVNet and the classical baselines) implements ``estimate_object`` on one object's
cloud: a hypothesis generator, then (3DPVNet always, the baselines when asked) the shared back-end of
``patchvote.pipeline``. The shared part here validates the frame, cuts the object clouds and turns
per-target failures into logged skips, so a bad target never stops a run.
"""
from __future__ import annotations

import abc
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from patchvote.config import Config, validate
from patchvote.errors import CheckpointError, ConfigError, EstimationError, PatchvoteError
from patchvote.geometry.camera import check_K
from patchvote.geometry.mesh import Mesh, load_mesh
from patchvote.geometry.se3 import make_T
from patchvote.model.net import PatchVoteNet
from patchvote.objectness import ObjectnessHead, load_objectness
from patchvote.patches import Patches, cut_patches, occupied_voxels
from patchvote.pipeline import (CHECK_POINTS, Backend, BackendConfig, FrameContext, Hypothesis, PoseModel, Segment,
                                Trace, distinct_instances, instance_scores, verified_score)
from patchvote.refine import refine_icp, scene_cloud
from patchvote.segment.masks import UNITS_HINT, object_cloud, scale_mismatch
from patchvote.train.checkpoint import CheckpointInfo, checkpoint_dir, file_sha256, load_checkpoint
from patchvote.verify import VerifyConfig, verify
from patchvote.voting import ClusterConfig, cluster_votes, votes

__all__ = ["Target", "PoseEstimate", "Skip", "FrameContext", "PoseEstimator", "VoteConfig", "EstimatorConfig",
           "PatchVoteEstimator", "verified_estimates"]

log = logging.getLogger(__name__)

VOXEL = 0.25  # voxel size / r of the surface measure that sizes a segment's patch count
SHARED = 0.5  # a whole-scene pose goes when more than this share of the cells it explains are a kept pose's
CLASSIC_CLUSTERS = 5  # the classic form's hypotheses refined per expected instance, the most voted (as PPF's)


@dataclass(frozen=True)
class Target:
    """What to find: obj_id, and either its mask (H, W) bool or its cloud (N, 3) mm camera frame.
    max_instances: at most this many poses are returned for it (BOP ``inst_count``); whole_scene: the
    mask or cloud is the whole scene, not the object's segment: the object is searched for in it (the
    whole-scene targets of one ``estimate`` call share its places, see there)."""

    obj_id: int
    mask: np.ndarray | None = None
    cloud: np.ndarray | None = None
    max_instances: int = 1
    whole_scene: bool = False

    def __post_init__(self):
        if not isinstance(self.max_instances, (int, np.integer)) or self.max_instances < 1:
            raise ConfigError(f"Target.max_instances: expected an integer of at least 1, got {self.max_instances!r}")


@dataclass(frozen=True)
class PoseEstimate:
    """One estimated instance. T_m2c (4, 4) float64 mm; score in [0, 1], higher is better; votes:
    supporting votes (0 for methods without votes); timings: seconds per stage (the generator's, then
    the back-end's ``pipeline.STAGES``, and 'cloud'); target: the index of its target in the
    ``PoseEstimator.estimate`` call."""

    obj_id: int
    T_m2c: np.ndarray
    score: float
    votes: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    target: int = -1

    @property
    def R(self) -> np.ndarray:
        return self.T_m2c[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_m2c[:3, 3]


def verified_estimates(estimates: list[PoseEstimate], model: PoseModel, cloud: np.ndarray,
                       frame: FrameContext) -> list[PoseEstimate]:
    """The classic forms' ``estimates`` of ``model``'s object in ``cloud`` (N, 3) mm, scored by their ICP
    fitness (their ``score``), scored instead by ``pipeline.verified_score`` with it and, several,
    ``pipeline.instance_scores`` (every method's score), best first; the seconds it took added to each
    one's timings under 'verify'."""
    if not estimates:
        return []
    start = time.perf_counter()
    T = np.array([e.T_m2c for e in estimates])
    check = cloud[:: max(1, len(cloud) // (CHECK_POINTS * len(T)))]
    scores = instance_scores(model, T, verified_score(model, T, np.array([e.score for e in estimates]), frame), check)
    seconds = time.perf_counter() - start
    return [replace(estimates[i], score=float(scores[i]), timings={**estimates[i].timings, "verify": seconds})
            for i in np.argsort(-scores, kind="stable")]


@dataclass(frozen=True)
class Skip:
    """A target for which no pose was produced, and why."""

    obj_id: int
    reason: str


class PoseEstimator(abc.ABC):
    """Base of every pose estimation method. Subclasses set ``method`` (the results-file METHOD name),
    ``diameters`` (obj_id -> D mm, the objects it knows) and ``config`` (its settings, a frozen dataclass
    tree) and implement ``estimate_object``."""

    method: str = ""
    min_points: int = 50

    def __init__(self, diameters: dict[int, float], config) -> None:
        self.diameters = dict(diameters)
        self.obj_ids = frozenset(diameters)
        self.config = config
        self.skips: list[Skip] = []

    @property
    def uses_colour(self) -> bool:
        """Whether its poses are verified against the colour image too (``verify.colour_tolerance``)."""
        verify_config = getattr(self.config, "verify", None)
        return bool(verify_config and verify_config.enabled and verify_config.colour_tolerance > 0)

    def check_models(self, dataset) -> None:
        """Raise CheckpointError when this estimator was built for other CAD models than those of
        ``dataset`` (a BopDataset). The baselines read their models from a folder the user names:
        nothing to check."""

    @abc.abstractmethod
    def pose_model(self, obj_id: int) -> PoseModel:
        """The back-end's view of object ``obj_id``."""

    @abc.abstractmethod
    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext,
                        whole_scene: bool = False) -> list[PoseEstimate]:
        """Poses of up to ``max_instances`` instances of ``obj_id`` in ``cloud`` (N, 3) mm, camera
        frame, best first; ``whole_scene``: the cloud is a whole scene (``Target.whole_scene``). Raise
        EstimationError when the input cannot be used."""

    def estimate(self, depth: np.ndarray, K: np.ndarray, targets: list[Target],
                 rgb: np.ndarray | None = None) -> list[PoseEstimate]:
        """Estimate the poses of all targets of one frame.

        Args: depth (H, W) mm (0 or non-finite = missing); K (3, 3); targets; rgb (H, W, 3) uint8 or None,
        for the verification's colour factor (``verify.colour_tolerance``).
        Returns: estimates of every target that could be processed, in target order. Targets that
        could not are recorded in ``self.skips`` (cleared at each call) and logged. Whole-scene targets
        share the scene: going down all their candidate poses by score, a pose is kept unless its object
        has its ``max_instances`` or more than SHARED of the image cells where the camera sees its surface
        (``verify``'s agreeing cells) are those of a kept pose. A mask whose cloud no instance of its
        object can fill (``scale_mismatch``) is skipped as a mask of something else when another mask of
        the frame fits its object; when none does, the depth's units are wrong: raises ConfigError.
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
        if rgb is not None and np.shape(rgb) != depth.shape + (3,):
            for t in targets:
                self._skip(t.obj_id, f"rgb: expected an (H, W, 3) image like the depth {depth.shape}, got {np.shape(rgb)}")
            return []
        frame = FrameContext(depth, K, rgb)
        cut, misfits, fits = [], [], 0
        for i, t in enumerate(targets):
            try:
                start = time.perf_counter()
                cloud = self._cloud(t, depth, K)
                sized = t.cloud is None and not t.whole_scene  # a given cloud or a whole scene: no size to check
                why = scale_mismatch(cloud, self.diameters[t.obj_id], t.max_instances) if sized else None
                if why:
                    misfits.append((t, why))
                else:
                    fits += sized
                    cut.append((i, t, cloud, time.perf_counter() - start))
            except EstimationError as e:
                self._skip(t.obj_id, str(e))
        if misfits:  # one depth unit for the whole frame: wrong units make every mask misfit
            if not fits:
                raise ConfigError(f"{misfits[0][1]}. {UNITS_HINT}")
            for t, why in misfits:
                self._skip(t.obj_id, f"{why}; the frame's other masks fit their objects: a mask of something else")
        out: list[PoseEstimate] = []
        scene: list[tuple[PoseEstimate, Target]] = []
        for i, t, cloud, seconds in cut:
            try:
                found = [replace(e, target=i, timings={**e.timings, "cloud": seconds})
                         for e in self.estimate_object(t.obj_id, cloud, t.max_instances, frame, t.whole_scene)]
                if t.whole_scene:
                    scene += [(e, t) for e in found]
                else:
                    out += found[: t.max_instances]
            except EstimationError as e:
                self._skip(t.obj_id, str(e))
        return out + self._share(scene, frame)

    def _cloud(self, t: Target, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """A target's cloud (N, 3) mm: its own, or cut under its mask. Raises EstimationError."""
        if t.obj_id not in self.obj_ids:
            raise EstimationError(f"unknown object id {t.obj_id}; this estimator knows {sorted(self.obj_ids)}")
        if t.cloud is not None:
            cloud = np.asarray(t.cloud, dtype=np.float64)
            cloud = cloud[np.all(np.isfinite(cloud), axis=1)] if cloud.ndim == 2 and cloud.shape[1:] == (3,) else None
            if cloud is None or len(cloud) < self.min_points:
                raise EstimationError(f"object cloud needs at least {self.min_points} finite (N, 3) points")
            return cloud
        if t.mask is None:
            raise EstimationError("target has neither a mask nor a cloud")
        return object_cloud(depth, K, np.asarray(t.mask, dtype=bool), self.min_points)

    def _share(self, candidates: list[tuple[PoseEstimate, Target]], frame: FrameContext) -> list[PoseEstimate]:
        """The whole-scene targets' poses kept (see ``estimate``), grouped by target, best first."""
        config = getattr(self.config, "verify", None) or VerifyConfig()
        agreeing: dict[int, np.ndarray] = {}  # candidate index -> its cells, one batched verify per object
        for obj_id in {e.obj_id for e, _ in candidates}:
            mine = [i for i, (e, _) in enumerate(candidates) if e.obj_id == obj_id]
            poses = np.stack([candidates[i][0].T_m2c for i in mine])
            agreeing.update(zip(mine, verify(self.pose_model(obj_id).verify, poses, frame, config).agreeing))
        kept: list[tuple[PoseEstimate, Target]] = []
        claimed = np.zeros(0, dtype=np.int64)
        for i, (e, t) in sorted(enumerate(candidates), key=lambda c: -c[1][0].score):
            if sum(k is t for _, k in kept) >= t.max_instances:
                continue
            cells = agreeing[i]
            if len(cells) and np.isin(cells, claimed).mean() > SHARED:
                continue
            kept.append((e, t))
            claimed = np.union1d(claimed, cells)
        order = {id(t): i for i, (_, t) in enumerate(candidates)}
        return [e for e, _ in sorted(kept, key=lambda c: order[id(c[1])])]

    def _skip(self, obj_id: int, reason: str) -> None:
        self.skips.append(Skip(obj_id, reason))
        log.warning("%s: no pose for object %d: %s", self.method, obj_id, reason)


# ----------------------------------------------------------------------------------------------- 3DPVNet
@dataclass(frozen=True)
class VoteConfig:
    """per_patch: how many of a patch's M hypotheses vote, the most confident (0: all M), sharing the
    patch's unit weight by confidence; max_patch_factor: a segment gets m patches (the checkpoint's
    ``patch.patches``) times the surface it shows over one typical view of the object, at most this
    many times m per expected instance (the K-means seeds and check points grow with it);
    scene_patch_factor: the same bound for a whole scene (``Target.whole_scene``), which shows many
    objects' surface; objectness: in a whole scene, each patch's votes weighted by its objectness, the
    probability that it lies on the object (``patchvote.objectness``, when the checkpoint has the head
    of ``patchvote objectness``; checkpoints without one, and segments: weight 1)."""

    per_patch: int = 0
    max_patch_factor: float = 2.0
    scene_patch_factor: float = 12.0
    objectness: bool = True

    def __post_init__(self):
        validate(self)
        for name in ("max_patch_factor", "scene_patch_factor"):
            if getattr(self, name) < 1:
                raise ConfigError(f"votes.{name}: expected at least 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class EstimatorConfig(BackendConfig):
    """3DPVNet's settings, a section a stage: the back-end's (``BackendConfig``: rank, coarse,
    symmetries, refine, search, and the score's verify) and the generator's (votes, cluster); seed: of
    the patch sampling and of each segment's draws (estimates are deterministic)."""

    votes: VoteConfig = field(default_factory=VoteConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    seed: int = 0

    def __post_init__(self):
        validate(self)


@dataclass
class TrainedObject:
    """Everything the estimator holds for one object: the trained network and its configuration, the
    checkpoint's record, the CAD model, the back-end's view of it (``model``), the surface one view
    of it typically shows (``view_voxels``: occupied voxels of size ``VOXEL`` x r, half those of the
    whole model) and its objectness head (None when the checkpoint has none)."""

    net: PatchVoteNet
    cfg: Config
    info: CheckpointInfo
    mesh: Mesh
    model: PoseModel
    view_voxels: float
    objectness: ObjectnessHead | None = None


class PatchVoteEstimator(PoseEstimator):
    """3DPVNet: patches -> votes -> clusters (the hypotheses) -> the shared back-end; ``classic``: the
    paper's pipeline instead, the CLASSIC_CLUSTERS most voted clusters per expected instance refined by
    ICP and the best distinct ones kept by ICP fitness, scored by it times the verification (the classic
    PPF's form, method '3dpvnet-classic'). Build with ``PatchVoteEstimator.load``; ``trace`` as
    ``pipeline.Backend``'s."""

    def __init__(self, objects: dict[int, TrainedObject], config: EstimatorConfig = EstimatorConfig(),
                 trace: Trace | None = None, classic: bool = False):
        super().__init__({i: o.info.diameter for i, o in objects.items()}, config)
        self.objects = objects
        self.method = "3dpvnet-classic" if classic else "3dpvnet"
        self.backend = None if classic else Backend(config, trace)
        self.min_points = min((o.cfg.patch.min_points * 4 for o in objects.values()), default=50)

    @classmethod
    def load(cls, checkpoints: str | Path, obj_ids: list[int] | None = None, config: EstimatorConfig = EstimatorConfig(),
             trace: Trace | None = None, classic: bool = False) -> "PatchVoteEstimator":
        """Load ``checkpoints/obj_XXXXXX/`` folders (all of them, or those of ``obj_ids``)."""
        root = Path(checkpoints)
        if obj_ids is None:
            folders = sorted(p for p in root.glob("obj_*") if (p / "config.json").exists()) if root.is_dir() else []
            if not folders:
                raise CheckpointError(f"{root}: no checkpoint folders obj_XXXXXX/ with a config.json")
        else:
            folders = [checkpoint_dir(root, i) for i in obj_ids]
        objects = {}
        for folder in folders:
            net, cfg, info = load_checkpoint(folder)
            mesh = load_mesh(folder / "model.ply")
            model = PoseModel(info.obj_id, mesh, info.diameter, np.asarray(info.symmetries, dtype=np.float64), config.seed)
            voxel = VOXEL * cfg.patch.radius * info.diameter
            objects[info.obj_id] = TrainedObject(net, cfg, info, mesh, model, occupied_voxels(model.cloud.points, voxel) / 2,
                                                 load_objectness(folder, net))
        return cls(objects, config, trace, classic)

    def check_models(self, dataset) -> None:
        """Refuse a dataset whose model of an object is not the one its network was trained on: the
        same file (SHA-256), or failing that the same geometry (bounding boxes within 1 % of the
        diameter: a re-exported copy). Objects the dataset has no model of are not checked."""
        for obj_id, o in self.objects.items():
            path = dataset.model_path(obj_id)
            if not path.is_file() or file_sha256(path) == o.info.model_sha256:
                continue
            theirs, ours = load_mesh(path).vertices, o.mesh.vertices
            gap = float(np.abs(np.r_[theirs.min(0) - ours.min(0), theirs.max(0) - ours.max(0)]).max())
            if gap > 0.01 * o.info.diameter:
                raise CheckpointError(f"{path}: object {obj_id}'s network was trained on another model (SHA-256 "
                                      f"{o.info.model_sha256[:12]}...; bounding boxes differ by {gap:.1f} mm); "
                                      f"train it on this model or use the matching dataset")

    def patch_count(self, o: TrainedObject, cloud: np.ndarray, max_instances: int = 1, whole_scene: bool = False) -> int:
        """Patches for a segment (N, 3) mm: m times the surface it shows over one typical view of the
        object, at least m, at most ``votes.max_patch_factor`` m per expected instance
        (``votes.scene_patch_factor`` m for a whole scene)."""
        m = o.cfg.patch.patches
        shown = occupied_voxels(cloud, VOXEL * o.cfg.patch.radius * o.info.diameter) / o.view_voxels
        factor = self.config.votes.scene_patch_factor if whole_scene else self.config.votes.max_patch_factor
        return int(np.clip(round(m * shown), m, max(m, round(factor * m * max_instances))))

    def vote(self, obj_id: int, cloud: np.ndarray, max_instances: int = 1, timings: dict[str, float] | None = None,
             whole_scene: bool = False) -> tuple[Patches, np.ndarray, np.ndarray]:
        """Cut the cloud into patches and let every patch vote. Args: cloud (N, 3) mm camera frame;
        max_instances: instances the segment may hold (sizes the patch count); timings: if given,
        receives the seconds of 'patches' and 'network'; whole_scene: the cloud is a whole scene.
        Returns: the patches, their votes P (V, 4, 4) T_m2c (``votes.per_patch`` or M per patch, patch
        by patch) and the votes' weights (V,), summing per patch to 1, or in a whole scene to its objectness
        over that of the m most object-like patches (at most 1)."""
        o = self.objects[obj_id]
        t0 = time.perf_counter()
        m = self.patch_count(o, cloud, max_instances, whole_scene)
        patches = cut_patches(cloud, o.info.diameter, o.cfg.patch, np.random.default_rng(self.config.seed), patches=m)
        t1 = time.perf_counter()
        if len(patches) == 0:
            return patches, np.zeros((0, 4, 4)), np.zeros(0)
        f = torch.from_numpy
        with torch.inference_mode():
            fused = o.net.fused(f(patches.inputs), torch.arange(len(patches)), f(patches.neighbours), f(patches.omega),
                                f(patches.geometry))
            R, t, logits = o.net.decode(o.net.pv(fused))
            on_object = None
            if o.objectness is not None and self.config.votes.objectness and whole_scene:
                p = torch.sigmoid(o.objectness(fused)).double().numpy()
                # Relative to the m most object-like patches' mean (one view's worth): they keep whole votes.
                on_object = np.minimum(p / np.sort(p)[-o.cfg.patch.patches:].mean(), 1.0)
        M = R.shape[1]
        h = min(self.config.votes.per_patch or M, M)
        order = torch.argsort(logits, dim=1, descending=True)[:, :h]
        R = torch.take_along_dim(R, order[..., None, None], dim=1).double().numpy()
        t = torch.take_along_dim(t, order[..., None], dim=1).double().numpy()
        weights = torch.softmax(torch.take_along_dim(logits, order, dim=1).double(), dim=1).numpy()
        if on_object is not None:
            weights = weights * on_object[:, None]
        T_l2o = make_T(R.reshape(-1, 3, 3), t.reshape(-1, 3) * o.cfg.patch.radius * o.info.diameter)
        P = votes(np.repeat(patches.T_g2l, h, axis=0), T_l2o)
        if timings is not None:
            timings.update(patches=t1 - t0, network=time.perf_counter() - t1)
        return patches, P, weights.reshape(-1)

    def hypotheses(self, obj_id: int, cloud: np.ndarray, max_instances: int, timings: dict[str, float] | None = None,
                   whole_scene: bool = False) -> tuple[list[Hypothesis], float]:
        """The generator: the clusters of the segment's votes as hypotheses (support: their votes), and
        the segment's size in patches over m (more seeds and check points for a larger one). Raises
        EstimationError when no patch or no cluster comes out."""
        o = self.objects[obj_id]
        patches, P, weights = self.vote(obj_id, cloud, max_instances, timings, whole_scene)
        start = time.perf_counter()
        if len(P) == 0:
            raise EstimationError(f"no usable patch in the {len(cloud)}-point cloud: every ball of r = "
                                  f"{o.cfg.patch.radius * o.info.diameter:.0f} mm held fewer than {o.cfg.patch.min_points} "
                                  f"points or was degenerate (its points on a line or at one spot)")
        scale = len(patches) / o.cfg.patch.patches  # a segment of many instances: more seeds, more points
        cfg = self.config.cluster
        clusters = cluster_votes(P, o.info.diameter, cfg, np.random.default_rng(self.config.seed), weights,
                                 K=max(cfg.K, round(cfg.K * scale)))
        if not clusters:
            raise EstimationError(f"the votes of {len(patches)} patches formed no cluster of at least "
                                  f"{cfg.min_votes} votes (no pose agreed on)")
        if timings is not None:
            timings["clustering"] = time.perf_counter() - start
        total = sum(c.support for c in clusters)
        return [Hypothesis(c.T_m2c, c.support / total, len(c.members)) for c in clusters], scale

    def pose_model(self, obj_id: int) -> PoseModel:
        return self.objects[obj_id].model

    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext,
                        whole_scene: bool = False) -> list[PoseEstimate]:
        o = self.objects[obj_id]
        timings: dict[str, float] = {}
        hyps, scale = self.hypotheses(obj_id, cloud, max_instances, timings, whole_scene)
        if self.backend is None:
            start = time.perf_counter()
            hyps = sorted(hyps, key=lambda h: -h.score)[: CLASSIC_CLUSTERS * max_instances]
            refined = refine_icp(o.model.cloud, scene_cloud(cloud, o.info.diameter), np.stack([h.T_m2c for h in hyps]))
            kept = distinct_instances(o.model, refined, max_instances)
            timings["icp"] = time.perf_counter() - start
            return verified_estimates([PoseEstimate(obj_id, refined.T_m2c[i], float(refined.fitness[i]),
                                                    int(hyps[i].support), dict(timings)) for i in kept], o.model, cloud,
                                      frame)
        segment = Segment(cloud, max_instances, frame, o.info.diameter, scale, self.config.seed, whole_scene)
        poses = self.backend.run(o.model, hyps, segment, timings)
        return [PoseEstimate(obj_id, h.T_m2c, h.score, int(h.support), dict(timings)) for h in poses]
