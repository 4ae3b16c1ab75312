"""The back-end every method shares: a segment's pose hypotheses -> verified, refined, distinct poses.

A method is a hypothesis generator (3DPVNet's clustered votes, PPF's detector, FPFH's RANSAC) followed
by these named stages, run in this order, each switched and set by its section of ``BackendConfig``:

    rank        keep the hypotheses that explain most of the segment (``rank.hypotheses`` per instance)
    coarse      a short ICP (one stage at 0.1 D) of each, scored
    symmetries  the model's near-symmetries of each instance's best hypothesis, each one more (where
                that scores below ``symmetries.below``)
    refine      the full ICP of each instance's best hypothesis and, where that scores below
                ``refine.below``, its alternatives, scored
    search      a local search around the refined poses of a place whose best pose scores low (a whole
                scene's; a mask's segment too with ``search.masks``)
    select      the best poses of distinct instances, at most the segment's expected count, each
                scored on the segment less the points the others explain (``instance_scores``)

A whole scene (``Segment.whole_scene``: no mask, the object searched for everywhere) is first split into
places: its hypotheses grouped by where they put the object. The best-supported ``PLACES`` per expected
instance are each a segment of their own (the scene points near the group's posed models) and go
through rank and coarse; the ``REFINED_PLACES`` best-scoring then through symmetries and refine, the
best ``max_instances`` of those through the search; their poses are ranked as one segment's
(``PoseEstimator.estimate`` shares the places among the objects of a frame).

A pose's score (``verified_score``) is its soft fit to the segment times its consistency with the whole
depth image (both in [0, 1]): the verification of ``patchvote.verify`` (surface explained, free space
violated), or with ``verify.enabled`` off the share of its visible samples the observed depth does not
lie behind. The classic forms (which run none of the stages) score their poses so too, with their ICP
fitness as the fit, and several instances of a segment as ``select`` does.
Every stage's seconds are recorded and a trace hook sees each stage's output.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from patchvote.config import validate
from patchvote.errors import ConfigError
from patchvote.geometry.camera import project
from patchvote.geometry.mesh import Mesh, sample_surface
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import invert, make_T, transform_points
from patchvote.geometry.symmetry import near_symmetries
from patchvote.pose_error import same_pose, same_surface
from patchvote.refine import IcpResult, ModelCloud, refine_icp, scene_cloud
from patchvote.verify import FrameContext, VerifyConfig, VerifyModel, verify

__all__ = ["Hypothesis", "PoseModel", "Segment", "FrameContext", "RankConfig", "CoarseConfig", "SymmetryConfig",
           "RefineConfig", "SearchConfig", "BackendConfig", "Backend", "STAGES", "verified_score", "instance_scores",
           "distinct_instances"]

# Knobs nobody varies, as named constants (lengths / D).
MODEL_POINTS = 3000           # dense model samples for ICP and scoring
COMPARE_POINTS = 500          # of them, for comparing two poses
CHECK_POINTS = 200            # segment points sampled to rank hypotheses, per expected instance
INLIER = 0.05                 # a segment point within this of the model is explained
DEPTH_TOLERANCE = 0.05        # depth agreement of the depth-consistency score
DUPLICATE = 0.1               # poses closer than this (ADD up to symmetries; surfaces: ADD-S) are one
COARSE_SCHEDULE = (0.1,)      # the coarse ICP's correspondence distance
COARSE_ITERATIONS = 10
ALTERNATIVE_OVERLAP = 0.5     # share of the fewer's explained points that both explain
NEAR_SYMMETRY_TOLERANCE = 0.05
PLACE = 0.5                   # hypotheses putting the model's centre closer than this are one place of a scene
CROP = 0.2                    # a place's segment: the scene points within this of its posed models
CROP_POSES = 4                # of a place's hypotheses, the most confident this many cut its segment
PLACES = 8                    # places of a whole scene tried (to the coarse ICP) per expected instance
REFINED_PLACES = 3            # of them, the best-scoring refined per expected instance
MIN_PLACE_POINTS = 20         # a place whose segment holds fewer points is not searched


@dataclass(frozen=True)
class Hypothesis:
    """One pose hypothesis: T_m2c (4, 4) mm; score in [0, 1], higher is better; support: the
    generator's evidence for it (summed vote weight, detector votes; 0 when it has none)."""

    T_m2c: np.ndarray
    score: float = 0.0
    support: float = 0.0


class PoseModel:
    """One object as the back-end uses it, seeded by the object alone (its estimates do not depend on
    the objects loaded beside it): the dense surface samples with normals and their ICP table
    (``cloud``, with its KD-tree), verification view (``verify``), a subset for comparing poses (``points``), the declared symmetries
    (S, 4, 4, identity first) and the near-symmetries (K, 4, 4, ``geometry.symmetry``).

    Args: obj_id; mesh (mm); diameter mm; symmetries (S, 4, 4) or None; seed.
    """

    def __init__(self, obj_id: int, mesh: Mesh, diameter: float, symmetries: np.ndarray | None = None,
                 seed: int = 0, model_points: int = MODEL_POINTS):
        self.obj_id, self.diameter = int(obj_id), float(diameter)
        pts, nrm = sample_surface(mesh, model_points, np.random.default_rng([seed, obj_id]))
        self.cloud = ModelCloud(pts, nrm, diameter, reach=CROP)  # the table serves ICP and the places' crop
        colours = None if mesh.vertex_colors is None else mesh.vertex_colors[cKDTree(mesh.vertices).query(pts)[1]]
        self.verify = VerifyModel(pts, nrm, diameter, colours)
        self.points = pts[:COMPARE_POINTS]
        self.symmetries = np.eye(4)[None] if symmetries is None or not len(symmetries) else \
            np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
        self.near_symmetries = near_symmetries(pts, diameter, NEAR_SYMMETRY_TOLERANCE, SymmetryConfig.count,
                                               self.symmetries)

    @property
    def normals(self) -> np.ndarray:
        return self.cloud.normals

    def inliers(self, points: np.ndarray, T_m2c: np.ndarray, tolerance: float = INLIER) -> np.ndarray:
        """Which of ``points`` (S, 3) mm lie within ``tolerance`` x D of the model at each pose T_m2c
        (H, 4, 4). Returns: (H, S) bool."""
        return self.cloud.within(transform_points(invert(T_m2c), points[None]), tolerance * self.diameter)

    def soft_fit(self, points: np.ndarray, T_m2c: np.ndarray, tolerance: float) -> np.ndarray:
        """How closely the model at each pose T_m2c (H, 4, 4) fits ``points`` (S, 3) mm: the mean over the
        points of 1 - (e / tol)^2, clipped at 0 (MSAC's truncated quadratic), e their point-to-plane
        distance to the nearest model sample, tol = ``tolerance`` x D. Returns: (H,) in [0, 1]."""
        tol = tolerance * self.diameter
        p = transform_points(invert(T_m2c), points[None])
        d, i = self.cloud.tree.query(p, distance_upper_bound=3 * tol)  # a point farther from every sample fits not at all
        near = np.isfinite(d)
        i = np.where(near, i, 0)
        e = np.einsum("hsi,hsi->hs", p - self.cloud.points[i], self.normals[i])
        return np.where(near, np.clip(1 - (e / tol) ** 2, 0, None), 0.0).sum(axis=1) / max(len(points), 1)

    def depth_consistency(self, T_m2c: np.ndarray, frame: FrameContext) -> np.ndarray:
        """Fraction of the model's camera-facing surface points, projected into the image, whose observed
        depth agrees with them or lies in front of them (an occluder), at each pose T_m2c (H, 4, 4): a
        pose whose model would hide what the camera sees behind it scores low. Returns: (H,) in [0, 1]."""
        p = transform_points(T_m2c, self.cloud.points[None])  # (H, N, 3)
        facing = (np.einsum("hij,hnj,hni->hn", T_m2c[:, :3, :3], self.normals[None], p) < 0) & (p[..., 2] > 0)
        h, w = frame.depth.shape
        uv = np.round(project(np.where(facing[..., None], p, 1.0), frame.K)).astype(np.int64)
        inside = facing & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
        observed = np.where(inside, frame.depth[np.where(inside, uv[..., 1], 0), np.where(inside, uv[..., 0], 0)], 0)
        seen = observed > 0
        agree = seen & (observed <= p[..., 2] + DEPTH_TOLERANCE * self.diameter)
        return agree.sum(axis=1) / np.maximum(seen.sum(axis=1), 1)

    def same_pose(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """One pose up to the object's symmetries (ADD below DUPLICATE x D)."""
        return same_pose(T_a, T_b, self.points, DUPLICATE * self.diameter, self.symmetries)

    def same_instance(self, T_a: np.ndarray, T_b: np.ndarray) -> bool:
        """One instance: the two posed surfaces coincide (ADD-S below DUPLICATE x D)."""
        return same_surface(T_a, T_b, self.points, DUPLICATE * self.diameter)


@dataclass
class Segment:
    """What the stages know of one segment: cloud (N, 3) mm camera frame; max_instances it may hold;
    frame; diameter of the object sought, mm; scale: its size in typical views (more check points);
    seed; whole_scene: the cloud is a whole scene, not the object's segment (split into places first).
    Derived: rng, the segment's seeded generator; check, points sampled from it to rank hypotheses
    (CHECK_POINTS x scale); scene, its ICP form."""

    cloud: np.ndarray
    max_instances: int
    frame: FrameContext
    diameter: float
    scale: float = 1.0
    seed: int = 0
    whole_scene: bool = False
    rng: np.random.Generator = field(init=False)
    check: np.ndarray = field(init=False)
    scene: np.ndarray = field(init=False)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        n = max(CHECK_POINTS, round(CHECK_POINTS * self.scale))
        self.check = self.cloud[self.rng.choice(len(self.cloud), min(len(self.cloud), n), replace=False)]
        self.scene = scene_cloud(self.cloud, self.diameter)


# ------------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class RankConfig:
    """enabled; hypotheses: kept per expected instance, the most explaining (INLIER) check points."""

    enabled: bool = True
    hypotheses: int = 10

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class CoarseConfig:
    """enabled; fit_tolerance: / D, of the soft fit that scores the coarse hypotheses (0: ICP's share
    of segment points within its correspondence distance)."""

    enabled: bool = True
    fit_tolerance: float = 0.1

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class SymmetryConfig:
    """enabled; count: near-symmetries tried on each instance's best hypothesis (at most 8, those the
    model has); below: only on a best hypothesis whose coarse score is below this (1: every one short of a
    perfect fit; 0.9: faster, D55)."""

    enabled: bool = True
    count: int = 8
    below: float = 1.0

    def __post_init__(self):
        validate(self)
        if self.count > SymmetryConfig.count:
            raise ConfigError(f"symmetries.count: expected at most {SymmetryConfig.count}, got {self.count}")
        if self.below > 1:
            raise ConfigError(f"symmetries.below: expected a score in [0, 1], got {self.below}")


@dataclass(frozen=True)
class RefineConfig:
    """enabled; poses: fully refined per expected instance, its best hypothesis and the best
    alternatives (hypotheses explaining the same points with another pose); fit_tolerance: / D, of the
    soft fit that scores them (0: ICP's share of inliers); below: alternatives only for a best
    hypothesis whose coarse score is below this (1: every one short of a perfect fit; 0.9: faster, D55)."""

    enabled: bool = True
    poses: int = 3
    fit_tolerance: float = 0.025
    below: float = 1.0

    def __post_init__(self):
        validate(self)
        if self.poses < 1:
            raise ConfigError(f"refine.poses: expected at least 1, got {self.poses}")
        if self.below > 1:
            raise ConfigError(f"refine.below: expected a score in [0, 1], got {self.below}")


@dataclass(frozen=True)
class SearchConfig:
    """A local search for the basins ICP alone does not reach: while the best refined pose of a segment
    of one expected instance scores below ``below``, for at most ``rounds`` rounds, the ``refine.poses``
    best poses so far get ``starts`` more full ICPs each, from the pose moved by a random rotation of
    RMS ``angle`` degrees about the segment points it explains and a random shift of RMS ``shift`` x D.
    It searches a whole scene's places; a mask's segment only with ``masks``."""

    enabled: bool = True
    masks: bool = False
    below: float = 0.85
    rounds: int = 2
    starts: int = 16
    angle: float = 30.0
    shift: float = 0.1

    def __post_init__(self):
        validate(self)
        if self.below > 1:
            raise ConfigError(f"search.below: expected a score in [0, 1], got {self.below}")


@dataclass(frozen=True)
class BackendConfig:
    """The back-end's stages' settings, one section a stage (see the module's docstring), and the score's
    (``verify``)."""

    rank: RankConfig = field(default_factory=RankConfig)
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    symmetries: SymmetryConfig = field(default_factory=SymmetryConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)


STAGES = ("rank", "coarse", "symmetries", "refine", "search", "select")

Trace = Callable[[str, list[Hypothesis], Segment], None]


# ------------------------------------------------------------------------------------------ back-end
class Backend:
    """The stages of the module's docstring, over one segment's hypotheses. ``trace(stage, hypotheses,
    segment)``, if given, sees each stage's output."""

    def __init__(self, config: BackendConfig = BackendConfig(), trace: Trace | None = None):
        self.config = config
        self.trace = trace

    def run(self, model: PoseModel, hyps: list[Hypothesis], segment: Segment,
            timings: dict[str, float] | None = None) -> list[Hypothesis]:
        """The distinct poses of ``segment``, best first, from the generator's ``hyps``, at most its
        ``max_instances`` (a whole scene: the best pose of each place, for the caller to share the places
        among objects); ``timings``, if given, receives each stage's seconds (a whole scene's: summed over
        its places, and 'places')."""
        timings = {} if timings is None else timings
        if not segment.whole_scene:
            names = STAGES if self.config.search.masks else tuple(n for n in STAGES if n != "search")
            return self.stages(model, hyps, segment, timings, names)
        start = time.perf_counter()
        places = self.places(model, hyps, segment)
        timings["places"] = time.perf_counter() - start
        # Every place to the coarse ICP, the best-scoring there on, the search only at the best one per instance.
        n, best = segment.max_instances, lambda r: -max((h.score for h in r[0]), default=0.0)
        coarse = sorted(((self.stages(model, h, place, timings, STAGES[:2]), place) for h, place in places), key=best)
        refined = sorted(((self.stages(model, h, place, timings, STAGES[2:4]), place)
                          for h, place in coarse[: REFINED_PLACES * n]), key=best)
        found = [h for i, (h, place) in enumerate(refined) for h in
                 self.stages(model, h, place, timings, STAGES[4:] if i < n else STAGES[5:])]
        return self.distinct(model, found, len(refined), segment.check)

    def stages(self, model: PoseModel, hyps: list[Hypothesis], segment: Segment, timings: dict[str, float],
               names: tuple[str, ...] = STAGES) -> list[Hypothesis]:
        """The stages ``names`` (of STAGES) over one segment's hypotheses, their seconds added to ``timings``."""
        for name in names:
            section = getattr(self.config, name, None)
            if section is not None and not section.enabled:
                continue
            start = time.perf_counter()
            hyps = getattr(self, name)(model, hyps, segment)
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - start
            if self.trace is not None:
                self.trace(name, hyps, segment)
        return hyps

    def places(self, model: PoseModel, hyps: list[Hypothesis], scene: Segment) -> list[tuple[list[Hypothesis], Segment]]:
        """A whole scene's hypotheses grouped by place (model centres within PLACE x D of the group's
        first), most confident first (the generator's score), the PLACES x ``max_instances`` groups of
        most summed score, each with its segment: the scene points within CROP x D of its CROP_POSES
        first posed models."""
        d = model.diameter
        centre = (model.cloud.points.min(axis=0) + model.cloud.points.max(axis=0)) / 2
        reach = float(np.linalg.norm(model.cloud.points - centre, axis=1).max()) + CROP * d
        groups: list[tuple[np.ndarray, list[Hypothesis]]] = []
        for h in sorted(hyps, key=lambda h: -h.score):
            c = h.T_m2c[:3, :3] @ centre + h.T_m2c[:3, 3]
            near = next((g for lead, g in groups if np.linalg.norm(c - lead) < PLACE * d), None)
            if near is None:
                groups.append((c, [h]))
            else:
                near.append(h)
        groups.sort(key=lambda g: -sum(h.score for h in g[1]))
        out = []
        for lead, group in groups[: PLACES * scene.max_instances]:
            around = scene.cloud[np.linalg.norm(scene.cloud - lead, axis=1) < reach]
            T = np.array([h.T_m2c for h in group[:CROP_POSES]])
            cut = around[model.inliers(around, T, CROP).any(axis=0)] if len(around) else around
            if len(cut) >= MIN_PLACE_POINTS:
                out.append((group, Segment(cut, 1, scene.frame, d, seed=scene.seed)))
        return out

    # -------------------------------------------------------------------------------------- stages
    def rank(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        if not hyps:
            return hyps
        explained = model.inliers(seg.check, np.array([h.T_m2c for h in hyps])).mean(axis=-1)
        top = np.argsort(explained)[::-1][: self.config.rank.hypotheses * seg.max_instances]
        return [replace(hyps[i], score=float(explained[i])) for i in top]

    def coarse(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        return self.refined(model, hyps, seg, coarse=True)

    def symmetries(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        cfg = self.config.symmetries
        near = model.near_symmetries[: cfg.count]
        turned = [replace(h, T_m2c=h.T_m2c @ S) for h in self.distinct(model, hyps, seg.max_instances, seg.check)
                  if h.score < cfg.below for S in near]
        return hyps + self.refined(model, turned, seg, coarse=True)

    def refine(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        chosen = self.distinct(model, hyps, seg.max_instances, seg.check)
        return self.refined(model, self.alternatives(model, hyps, chosen, seg.check), seg)

    def search(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        cfg = self.config.search
        for _ in range(cfg.rounds if seg.max_instances == 1 and hyps else 0):
            best = sorted(hyps, key=lambda h: -h.score)[: self.config.refine.poses]
            if best[0].score >= cfg.below:
                break
            hyps = hyps + self.refined(model, self.search_starts(model, best, seg.check, seg.rng), seg)
        return hyps

    def select(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment) -> list[Hypothesis]:
        chosen = self.distinct(model, hyps, seg.max_instances, seg.check)
        scores = instance_scores(model, np.array([h.T_m2c for h in chosen]).reshape(-1, 4, 4),
                                 np.array([h.score for h in chosen]), seg.check)
        return [replace(chosen[i], score=float(scores[i])) for i in np.argsort(-scores, kind="stable")]

    # ------------------------------------------------------------------------------------- helpers
    def score(self, model: PoseModel, T_m2c: np.ndarray, fitness: np.ndarray, seg: Segment,
              tolerance: float) -> np.ndarray:
        """Scores of poses T_m2c (H, 4, 4) after ICP: their soft fit to the segment (its ICP form) at
        ``tolerance`` (/ D; 0: ICP's ``fitness`` (H,)) times their consistency with the whole depth image
        (the depth consistency, or the verification with ``verify.enabled``). Returns: (H,) in [0, 1]."""
        fit = model.soft_fit(seg.scene, T_m2c, tolerance) if tolerance > 0 else fitness
        return verified_score(model, T_m2c, fit, seg.frame, self.config.verify)

    def refined(self, model: PoseModel, hyps: list[Hypothesis], seg: Segment, coarse: bool = False) -> list[Hypothesis]:
        """``hyps`` after the full ICP, or with ``coarse`` the coarse one, scored on the segment."""
        if not hyps:
            return []
        T = np.array([h.T_m2c for h in hyps])
        if coarse:
            res = refine_icp(model.cloud, seg.scene, T, schedule=COARSE_SCHEDULE, iterations=COARSE_ITERATIONS)
        else:
            res = refine_icp(model.cloud, seg.scene, T)
        tolerance = self.config.coarse.fit_tolerance if coarse else self.config.refine.fit_tolerance
        scores = self.score(model, res.T_m2c, res.fitness, seg, tolerance)
        return [Hypothesis(T, float(s), h.support) for T, s, h in zip(res.T_m2c, scores, hyps)]

    def distinct(self, model: PoseModel, hyps: list[Hypothesis], n: int, check: np.ndarray) -> list[Hypothesis]:
        """Up to ``n`` hypotheses of distinct instances, best first: the best score, then each time the
        best score discounted by the share of its inliers among ``check`` (S, 3) mm that the chosen poses
        already explain (a second instance must explain other points)."""
        if not hyps:
            return []
        inl = model.inliers(check, np.array([h.T_m2c for h in hyps]))
        covered = np.zeros(len(check), bool)
        out: list[Hypothesis] = []
        left = list(range(len(hyps)))
        while left and len(out) < n:
            gain = [hyps[i].score * ((inl[i] & ~covered).sum() + 1e-9) / (inl[i].sum() + 1e-9) for i in left]
            i = left.pop(int(np.argmax(gain)))
            if any(model.same_instance(hyps[i].T_m2c, e.T_m2c) for e in out):
                continue
            out.append(hyps[i])
            covered |= inl[i]
        return out

    def alternatives(self, model: PoseModel, hyps: list[Hypothesis], chosen: list[Hypothesis],
                     check: np.ndarray) -> list[Hypothesis]:
        """Each chosen hypothesis followed by the best-scoring others that explain the same points of
        ``check`` (S, 3) mm (ALTERNATIVE_OVERLAP) with a pose that differs from those already taken (a
        flat part upside down, or a pose slid along a face the view shows): ``refine.poses`` per
        instance at most, none for one scoring ``refine.below`` or more."""
        if all(c.score >= self.config.refine.below for c in chosen):
            return list(chosen)
        ranked = sorted(hyps, key=lambda h: -h.score)
        inl = model.inliers(check, np.array([h.T_m2c for h in ranked]).reshape(-1, 4, 4))
        out = []
        for c in chosen:
            if c.score >= self.config.refine.below:
                out.append(c)
                continue
            taken = [c]
            mine = model.inliers(check, c.T_m2c[None])[0]
            both = (inl & mine).sum(axis=1)
            fewer = np.maximum(np.minimum(inl.sum(axis=1), mine.sum()), 1)
            for h in (h for h, same in zip(ranked, both >= ALTERNATIVE_OVERLAP * fewer) if same):
                if len(taken) >= self.config.refine.poses:
                    break
                if not any(model.same_pose(h.T_m2c, t.T_m2c) for t in taken):
                    taken.append(h)
            out += taken
        return out

    def search_starts(self, model: PoseModel, hyps: list[Hypothesis], check: np.ndarray,
                      rng: np.random.Generator) -> list[Hypothesis]:
        """The starts of a round of the local search: ``search.starts`` random moves of each of ``hyps``,
        turned about the centroid of the points of ``check`` (S, 3) mm that its pose explains."""
        cfg = self.config.search
        starts: list[Hypothesis] = []
        for h in hyps:
            explained = check[model.inliers(check, h.T_m2c[None])[0]]
            pivot = explained.mean(axis=0) if len(explained) else h.T_m2c[:3, 3]
            R = axis_angle_to_matrix(rng.normal(size=(cfg.starts, 3)) * np.radians(cfg.angle) / np.sqrt(3))
            t = pivot - R @ pivot + rng.normal(size=(cfg.starts, 3)) * cfg.shift * model.diameter / np.sqrt(3)
            starts += [replace(h, T_m2c=U @ h.T_m2c) for U in make_T(R, t)]
        return starts


def verified_score(model: PoseModel, T_m2c: np.ndarray, fit: np.ndarray, frame: FrameContext,
                   config: VerifyConfig = VerifyConfig()) -> np.ndarray:
    """Every method's score of poses T_m2c (H, 4, 4) mm: their ``fit`` (H,) in [0, 1] to the segment (the
    classic forms: their ICP fitness) times their consistency with the whole depth image, the verification
    of ``patchvote.verify`` at ``config`` (with it disabled, the depth consistency). Returns: (H,) in [0, 1]."""
    whole = verify(model.verify, T_m2c, frame, config).score if config.enabled else \
        model.depth_consistency(T_m2c, frame)
    return np.clip(fit, 0.0, 1.0) * whole


def instance_scores(model: PoseModel, T_m2c: np.ndarray, scores: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The scores (n,) of n distinct instances at poses T_m2c (n, 4, 4) found in one segment, sampled
    as ``points`` (S, 3) mm, each divided by the share of the points that none of the others explains
    (INLIER), at most 1: its fit is a mean over the segment, and the others' points are not its to
    explain. One instance: its score. Returns: (n,) in [0, 1]."""
    if len(T_m2c) < 2:
        return np.asarray(scores, dtype=np.float64)
    inl = model.inliers(points, T_m2c)
    left = 1 - ((inl.sum(axis=0)[None] - inl) > 0).mean(axis=1)
    return np.minimum(1.0, scores / np.maximum(left, 1e-9))


def distinct_instances(model: PoseModel, refined: IcpResult, max_instances: int) -> list[int]:
    """The classic forms' selection instead of the back-end's: the refined hypotheses of distinct
    instances (``PoseModel.same_instance``), best (highest ICP fitness) first, at most
    ``max_instances``. Returns: indices into ``refined``."""
    kept: list[int] = []
    for i in np.argsort(-refined.fitness, kind="stable"):
        if not any(model.same_instance(refined.T_m2c[i], refined.T_m2c[k]) for k in kept):
            kept.append(int(i))
            if len(kept) == max_instances:
                break
    return kept
