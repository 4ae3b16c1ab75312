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
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from patchvote.config import Config
from patchvote.errors import CheckpointError, ConfigError, EstimationError, PatchvoteError
from patchvote.geometry.camera import check_K, project
from patchvote.geometry.mesh import Mesh, load_mesh, sample_surface
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import invert, make_T, transform_points
from patchvote.geometry.symmetry import near_symmetries
from patchvote.model.net import PatchVoteNet
from patchvote.patches import Patches, cut_patches, occupied_voxels
from patchvote.refine import IcpResult, ModelCloud, refine_icp, scene_cloud
from patchvote.segment.masks import object_cloud
from patchvote.train.checkpoint import CheckpointInfo, checkpoint_dir, file_sha256, load_checkpoint
from patchvote.voting import ClusterConfig, cluster_votes, votes

__all__ = ["Target", "PoseEstimate", "Skip", "FrameContext", "PoseEstimator", "EstimatorConfig", "PatchVoteEstimator"]

log = logging.getLogger(__name__)

COARSE_SCHEDULE = (0.1,)  # correspondence distance / D of the coarse ICP that ranks the hypotheses
VOXEL = 0.25  # voxel size / r of the surface measure that sizes a segment's patch count


@dataclass(frozen=True)
class Target:
    """What to find: obj_id, and either its mask (H, W) bool or its cloud (N, 3) mm camera frame.
    max_instances: at most this many poses are returned for it (BOP ``inst_count``)."""

    obj_id: int
    mask: np.ndarray | None = None
    cloud: np.ndarray | None = None
    max_instances: int = 1

    def __post_init__(self):
        if not isinstance(self.max_instances, (int, np.integer)) or self.max_instances < 1:
            raise ConfigError(f"Target.max_instances: expected an integer of at least 1, got {self.max_instances!r}")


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

    def check_models(self, dataset) -> None:
        """Raise CheckpointError when this estimator was built for other CAD models than those of
        ``dataset`` (a BopDataset). The baselines read their models from a folder the user names:
        nothing to check."""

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


# ----------------------------------------------------------------------------------------------- 3DPVNet
@dataclass(frozen=True)
class EstimatorConfig:
    """cluster: vote aggregation; votes_per_patch: how many of a patch's M hypotheses vote, the most
    confident (0: all M), sharing the patch's unit weight by confidence; max_patch_factor: a segment
    gets m patches (the checkpoint's ``patch.patches``) times the surface it shows over one typical
    view of the object, at most this many times m per expected instance (the K-means seeds and
    check points grow with it); hypotheses: cluster centres per expected instance, the best by how
    much of the segment they explain, given a coarse ICP (one stage at 0.1 D, coarse_iterations) and
    scored; near_symmetries: the model's near-symmetries (``geometry.symmetry``, ADD-S within
    near_symmetry_tolerance x D) applied to each instance's best coarse hypothesis, each one more
    coarse hypothesis (a flat part upside down, a shaft turned about its axis); refined: poses per
    expected instance given the full ICP: its best coarse hypothesis and the next best alternatives,
    whose poses differ (ADD up to the symmetries above ``duplicate`` x D); alternative_overlap: a coarse
    hypothesis is an alternative of a chosen one when at least this share of the check points that the
    fewer of the two explains is explained by both (the same points, however far apart the poses);
    inlier: distance / D within which a segment point counts as explained; check_points: segment points
    used for that; model_points: dense model samples for ICP; score_tolerance: depth agreement / D for
    the depth-consistency score; fit_tolerance, coarse_fit_tolerance: / D, of the soft fit that scores
    the fully refined poses and the coarse hypotheses (0: ICP's share of segment points within its last
    correspondence distance); search_below, search_rounds, search_starts, search_angle, search_shift: a
    local search for the basins ICP alone does not reach: while the best fully refined pose of a
    segment of one expected instance scores below search_below, for at most search_rounds rounds, its
    ``refined`` best poses so far get search_starts more full ICPs each, from the pose moved by a random
    rotation of RMS angle search_angle (degrees) about the segment points it explains and a random
    shift of RMS search_shift x D (search_rounds 0: none; a segment of several instances has none, as
    each pose there fits only its instance's share of the points); duplicate: refined poses closer
    than this (ADD-S / D) are one instance;
    seed: of the patch sampling and, with the object id, of each model's samples (estimates are
    deterministic, and an object's do not depend on the objects loaded beside it)."""

    cluster: ClusterConfig = field(default_factory=lambda: ClusterConfig())
    votes_per_patch: int = 0
    max_patch_factor: float = 2.0
    hypotheses: int = 10
    coarse_iterations: int = 10
    refined: int = 3
    alternative_overlap: float = 0.5
    near_symmetries: int = 8
    near_symmetry_tolerance: float = 0.05
    inlier: float = 0.05
    check_points: int = 200
    model_points: int = 3000
    score_tolerance: float = 0.05
    fit_tolerance: float = 0.025
    coarse_fit_tolerance: float = 0.1
    search_below: float = 0.85
    search_rounds: int = 2
    search_starts: int = 16
    search_angle: float = 30.0
    search_shift: float = 0.1
    duplicate: float = 0.1
    seed: int = 0


@dataclass
class TrainedObject:
    """Everything the estimator holds for one object: the trained network and its configuration,
    the checkpoint's record, the CAD model, its dense cloud (ICP, scoring) with normals and KD-tree,
    a subset of it for comparing poses, its symmetries, and the surface one view of it typically
    shows (``view_voxels``: occupied voxels of size ``VOXEL`` x r, half those of the whole model)."""

    net: PatchVoteNet
    cfg: Config
    info: CheckpointInfo
    mesh: Mesh
    cloud: ModelCloud
    normals: np.ndarray
    points: np.ndarray
    symmetries: np.ndarray
    tree: cKDTree
    view_voxels: float
    near_symmetries: np.ndarray


class PatchVoteEstimator(PoseEstimator):
    """3DPVNet: patches -> votes -> clustering -> ICP -> scored poses. Build with ``PatchVoteEstimator.load``."""

    method = "3dpvnet"

    def __init__(self, objects: dict[int, TrainedObject], config: EstimatorConfig = EstimatorConfig()):
        super().__init__()
        self.objects = objects
        self.obj_ids = frozenset(objects)
        self.config = config
        self.min_points = min((o.cfg.patch.min_points * 4 for o in objects.values()), default=50)

    @classmethod
    def load(cls, checkpoints: str | Path, obj_ids: list[int] | None = None, config: EstimatorConfig = EstimatorConfig()) -> "PatchVoteEstimator":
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
            # seeded by the object: its samples do not depend on the objects loaded beside it
            pts, nrm = sample_surface(mesh, config.model_points, np.random.default_rng([config.seed, info.obj_id]))
            symmetries = np.asarray(info.symmetries, dtype=np.float64).reshape(-1, 4, 4)
            voxel = VOXEL * cfg.patch.radius * info.diameter
            near = near_symmetries(pts, info.diameter, config.near_symmetry_tolerance, config.near_symmetries, symmetries)
            objects[info.obj_id] = TrainedObject(net, cfg, info, mesh, ModelCloud(pts, nrm, info.diameter), nrm,
                                               pts[:500], symmetries, cKDTree(pts), occupied_voxels(pts, voxel) / 2, near)
        return cls(objects, config)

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

    # ------------------------------------------------------------------------------------ stages
    def patch_count(self, o: TrainedObject, cloud: np.ndarray, max_instances: int = 1) -> int:
        """Patches for a segment (N, 3) mm: m times the surface it shows over one typical view of the
        object, at least m, at most ``max_patch_factor`` m per expected instance."""
        m = o.cfg.patch.patches
        shown = occupied_voxels(cloud, VOXEL * o.cfg.patch.radius * o.info.diameter) / o.view_voxels
        return int(np.clip(round(m * shown), m, max(m, round(self.config.max_patch_factor * m * max_instances))))

    def vote(self, obj_id: int, cloud: np.ndarray, max_instances: int = 1,
             timings: dict[str, float] | None = None) -> tuple[Patches, np.ndarray, np.ndarray]:
        """Cut the cloud into patches and let every patch vote. Args: cloud (N, 3) mm camera frame;
        max_instances: instances the segment may hold (sizes the patch count); timings: if given,
        receives the seconds of 'patches' and 'network'.
        Returns: the patches, their votes P (V, 4, 4) T_m2c (``votes_per_patch`` or M per patch, patch
        by patch) and the votes' weights (V,), summing to 1 per patch."""
        o = self.objects[obj_id]
        t0 = time.perf_counter()
        m = self.patch_count(o, cloud, max_instances)
        patches = cut_patches(cloud, o.info.diameter, o.cfg.patch, np.random.default_rng(self.config.seed), patches=m)
        t1 = time.perf_counter()
        if len(patches) == 0:
            return patches, np.zeros((0, 4, 4)), np.zeros(0)
        f = torch.from_numpy
        with torch.inference_mode():
            raw = o.net(f(patches.inputs), torch.arange(len(patches)), f(patches.neighbours), f(patches.omega), f(patches.geometry))
            R, t, logits = o.net.decode(raw)
        M = R.shape[1]
        h = min(self.config.votes_per_patch or M, M)
        order = torch.argsort(logits, dim=1, descending=True)[:, :h]
        R = torch.take_along_dim(R, order[..., None, None], dim=1).double().numpy()
        t = torch.take_along_dim(t, order[..., None], dim=1).double().numpy()
        weights = torch.softmax(torch.take_along_dim(logits, order, dim=1).double(), dim=1).numpy()
        T_l2o = make_T(R.reshape(-1, 3, 3), t.reshape(-1, 3) * o.cfg.patch.radius * o.info.diameter)
        P = votes(np.repeat(patches.T_g2l, h, axis=0), T_l2o)
        if timings is not None:
            timings.update(patches=t1 - t0, network=time.perf_counter() - t1)
        return patches, P, weights.reshape(-1)

    def explained(self, o: TrainedObject, points: np.ndarray, T_m2c: np.ndarray) -> np.ndarray:
        """Fraction of ``points`` (S, 3) mm camera frame within ``inlier`` x D of the model surface
        placed at each pose T_m2c (H, 4, 4): a cheap first ranking of hypotheses before ICP.
        Returns: (H,)."""
        return self.inliers(o, points, T_m2c).mean(axis=-1)

    def inliers(self, o: TrainedObject, points: np.ndarray, T_m2c: np.ndarray) -> np.ndarray:
        """Which of ``points`` (S, 3) mm lie within ``inlier`` x D of the model at each pose T_m2c
        (H, 4, 4). Returns: (H, S) bool."""
        tol = self.config.inlier * o.info.diameter
        d, _ = o.tree.query(transform_points(invert(T_m2c), points[None]), distance_upper_bound=tol)
        return d < tol

    def soft_fit(self, o: TrainedObject, points: np.ndarray, T_m2c: np.ndarray, tolerance: float) -> np.ndarray:
        """How closely the model at each pose T_m2c (H, 4, 4) fits ``points`` (S, 3) mm: the mean over the
        points of 1 - (e / tol)^2, clipped at 0 (MSAC's truncated quadratic), e their point-to-plane
        distance to the nearest model sample and tol ``tolerance`` x D. Returns: (H,) in [0, 1]."""
        tol = tolerance * o.info.diameter
        p = transform_points(invert(T_m2c), points[None])
        d, i = o.tree.query(p, distance_upper_bound=3 * tol)  # a point farther from every sample fits not at all
        near = np.isfinite(d)
        i = np.where(near, i, 0)
        e = np.einsum("hsi,hsi->hs", p - o.cloud.points[i], o.normals[i])
        return np.where(near, np.clip(1 - (e / tol) ** 2, 0, None), 0.0).sum(axis=1) / max(len(points), 1)

    def score(self, o: TrainedObject, res: IcpResult, frame: FrameContext, segment: np.ndarray, tolerance: float) -> np.ndarray:
        """Hypotheses' scores after ICP: their fit to the segment (S, 3) mm times their depth consistency.
        The fit is the soft fit at ``tolerance`` (/ D), or with 0 ICP's share of segment points within
        its last correspondence distance. Returns: (H,) in [0, 1]."""
        fit = self.soft_fit(o, segment, res.T_m2c, tolerance) if tolerance > 0 else res.fitness
        return fit * self.depth_consistency(o, res.T_m2c, frame)

    def depth_consistency(self, o: TrainedObject, T_m2c: np.ndarray, frame: FrameContext) -> np.ndarray:
        """Fraction of the model's camera-facing surface points, projected into the image, whose
        observed depth agrees with them or lies in front of them (an occluder), at each pose T_m2c
        (H, 4, 4): a pose whose model would hide what the camera sees behind it scores low.
        Returns: (H,) in [0, 1]."""
        p = transform_points(T_m2c, o.cloud.points[None])  # (H, N, 3)
        facing = (np.einsum("hij,hnj,hni->hn", T_m2c[:, :3, :3], o.normals[None], p) < 0) & (p[..., 2] > 0)
        h, w = frame.depth.shape
        uv = np.round(project(np.where(facing[..., None], p, 1.0), frame.K)).astype(np.int64)
        inside = facing & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
        observed = np.where(inside, frame.depth[np.where(inside, uv[..., 1], 0), np.where(inside, uv[..., 0], 0)], 0)
        seen = observed > 0
        tol = self.config.score_tolerance * o.info.diameter
        agree = seen & (observed <= p[..., 2] + tol)
        return agree.sum(axis=1) / np.maximum(seen.sum(axis=1), 1)

    def _refined(self, o: TrainedObject, scene: np.ndarray, frame: FrameContext, starts: list[tuple[np.ndarray, int]],
                 coarse: bool = False) -> list[tuple[float, np.ndarray, int]]:
        """(score, T_m2c, support) of each (T_m2c, support) start after the full ICP, or with ``coarse``
        the coarse one (one stage at 0.1 D, ``coarse_iterations``), scored on the segment ``scene`` (S, 3) mm."""
        if not starts:
            return []
        T = np.array([T for T, _ in starts])
        if coarse:
            res = refine_icp(o.cloud, scene, T, schedule=COARSE_SCHEDULE, iterations=self.config.coarse_iterations)
        else:
            res = refine_icp(o.cloud, scene, T)
        tolerance = self.config.coarse_fit_tolerance if coarse else self.config.fit_tolerance
        return [(float(score), T, support) for score, T, (_, support)
                in zip(self.score(o, res, frame, scene, tolerance), res.T_m2c, starts)]

    def estimate_object(self, obj_id: int, cloud: np.ndarray, max_instances: int, frame: FrameContext) -> list[PoseEstimate]:
        o = self.objects[obj_id]
        timings: dict[str, float] = {}
        patches, P, weights = self.vote(obj_id, cloud, max_instances, timings)
        t1 = time.perf_counter()
        if len(P) == 0:
            raise EstimationError(f"no usable patch in the {len(cloud)}-point cloud: every ball of r = "
                                  f"{o.cfg.patch.radius * o.info.diameter:.0f} mm held fewer than {o.cfg.patch.min_points} "
                                  f"points or was degenerate (its points on a line or at one spot)")
        scale = len(patches) / o.cfg.patch.patches  # a segment of many instances: more seeds, more points
        clusters = cluster_votes(P, o.info.diameter, self.config.cluster, np.random.default_rng(self.config.seed),
                                 weights, K=max(self.config.cluster.K, round(self.config.cluster.K * scale)))
        if not clusters:
            raise EstimationError(f"the votes of {len(patches)} patches formed no cluster of at least "
                                  f"{self.config.cluster.min_votes} votes (no pose agreed on)")
        rng = np.random.default_rng(self.config.seed)
        n_check = max(self.config.check_points, round(self.config.check_points * scale))
        check = cloud[rng.choice(len(cloud), min(len(cloud), n_check), replace=False)]
        explained = self.explained(o, check, np.array([cl.T_m2c for cl in clusters]).reshape(-1, 4, 4))
        t2 = time.perf_counter()
        scene = scene_cloud(cloud, o.info.diameter)
        top = np.argsort(explained)[::-1][: self.config.hypotheses * max_instances]
        coarse = self._refined(o, scene, frame, [(clusters[i].T_m2c, len(clusters[i].members)) for i in top], coarse=True)
        chosen = self._distinct(o, coarse, max_instances, check)
        # the model's near-symmetries: poses that fit a partial view almost as well
        coarse += self._refined(o, scene, frame, [(T @ S, support) for _, T, support in chosen
                                                  for S in o.near_symmetries[: self.config.near_symmetries]], coarse=True)
        hyps = self._refined(o, scene, frame, [(T, support) for _, T, support in self._alternatives(o, coarse, chosen, check)])
        for _ in range(self.config.search_rounds if max_instances == 1 else 0):
            best = sorted(hyps, key=lambda h: -h[0])[: self.config.refined]
            if best[0][0] >= self.config.search_below:
                break
            hyps += self._refined(o, scene, frame, self._search_starts(o, best, check, rng))
        t3 = time.perf_counter()
        timings.update(clustering=t2 - t1, icp=t3 - t2)
        return [PoseEstimate(obj_id, T, score, support, dict(timings))
                for score, T, support in self._distinct(o, hyps, max_instances, check)]

    def _distinct(self, o: TrainedObject, hyps: list[tuple[float, np.ndarray, int]], n: int,
                  check: np.ndarray) -> list[tuple[float, np.ndarray, int]]:
        """Up to ``n`` (score, T_m2c, support) hypotheses of distinct instances, best first: the best
        score, then each time the best score discounted by the share of its inliers among ``check``
        (S, 3) mm that the chosen poses already explain (a second instance must explain other points)."""
        if not hyps:
            return []
        inl = self.inliers(o, check, np.array([h[1] for h in hyps]))
        covered = np.zeros(len(check), bool)
        out: list[tuple[float, np.ndarray, int]] = []
        left = list(range(len(hyps)))
        while left and len(out) < n:
            gain = [hyps[i][0] * ((inl[i] & ~covered).sum() + 1e-9) / (inl[i].sum() + 1e-9) for i in left]
            i = left.pop(int(np.argmax(gain)))
            if any(self._same_instance(o, hyps[i][1], e[1]) for e in out):
                continue
            out.append(hyps[i])
            covered |= inl[i]
        return out

    def _alternatives(self, o: TrainedObject, hyps: list[tuple[float, np.ndarray, int]],
                      chosen: list[tuple[float, np.ndarray, int]], check: np.ndarray) -> list[tuple[float, np.ndarray, int]]:
        """Each chosen hypothesis followed by the best-scoring others that explain the same points of
        ``check`` (S, 3) mm (``alternative_overlap``) with a pose that differs from those already taken
        (a flat part upside down, or a pose slid along a face the view shows): ``refined`` poses per
        instance at most."""
        ranked = sorted(hyps, key=lambda h: -h[0])
        inl = self.inliers(o, check, np.array([h[1] for h in ranked]).reshape(-1, 4, 4))
        out = []
        for c in chosen:
            taken = [c]
            mine = self.inliers(o, check, c[1][None])[0]
            both = (inl & mine).sum(axis=1)
            fewer = np.maximum(np.minimum(inl.sum(axis=1), mine.sum()), 1)
            for h in (h for h, same in zip(ranked, both >= self.config.alternative_overlap * fewer) if same):
                if len(taken) >= self.config.refined:
                    break
                if not any(self._same_pose(o, h[1], t[1]) for t in taken):
                    taken.append(h)
            out += taken
        return out

    def _search_starts(self, o: TrainedObject, hyps: list[tuple[float, np.ndarray, int]], check: np.ndarray,
                       rng: np.random.Generator) -> list[tuple[np.ndarray, int]]:
        """(T_m2c, support) starts of a round of the local search: ``search_starts`` random moves of each
        fully refined (score, T_m2c, support) of ``hyps`` (``EstimatorConfig``), turned about the centroid
        of the points of ``check`` (S, 3) mm that its pose explains."""
        cfg = self.config
        starts: list[tuple[np.ndarray, int]] = []
        for _, T, support in hyps:
            explained = check[self.inliers(o, check, T[None])[0]]
            pivot = explained.mean(axis=0) if len(explained) else T[:3, 3]
            R = axis_angle_to_matrix(rng.normal(size=(cfg.search_starts, 3)) * np.radians(cfg.search_angle) / np.sqrt(3))
            t = pivot - R @ pivot + rng.normal(size=(cfg.search_starts, 3)) * cfg.search_shift * o.info.diameter / np.sqrt(3)
            starts += [(U @ T, support) for U in make_T(R, t)]
        return starts

    def _same_pose(self, o: TrainedObject, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """ADD up to the object's symmetries below ``duplicate`` x D."""
        d = np.linalg.norm(transform_points(T_a @ o.symmetries, o.points) - transform_points(T_b, o.points), axis=-1)
        return float(d.mean(axis=-1).min()) < self.config.duplicate * o.info.diameter

    def _same_instance(self, o: TrainedObject, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        a = transform_points(T_a, o.points)
        b = transform_points(T_b, o.points)
        d, _ = cKDTree(b).query(a)
        return float(d.mean()) < self.config.duplicate * o.info.diameter
