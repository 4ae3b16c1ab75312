"""Scores of 6D object pose estimation over a BOP dataset, as the BOP toolkit computes them, and
their tables. The pose errors themselves are in :mod:`patchvote.pose_error`; the average recall AR is
the BOP Challenge 2019's.

Dataset-level scores (:func:`evaluate`) follow bop_toolkit's ``eval_calc_errors`` / ``eval_calc_scores``
(localization task, ``n_top = -1``): per target (scene, image, object, inst_count) the ``inst_count``
best-scored estimates are matched greedily, by descending score, to the ground truths of that object
that are *valid* (the object is a target of the image and its visib_fract >= 0.1); a match needs an error
below the threshold, each ground truth is matched at most once, and the match is made anew at every
threshold. Invalid ground truths neither count nor penalise.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from patchvote.bop import io
from patchvote.bop.dataset import VISIB_GT_MIN, BopDataset
from patchvote.bop.results import ResultRow
from patchvote.errors import BopFormatError, ConfigError
from patchvote.pose_error import (BOP19_THRESHOLDS, add_or_adi, depth_to_distance, mspd, mssd, sphere_projections_overlap,
                                  vsd_from_distances)
from patchvote.synth.render import Renderer

__all__ = [
    "match_greedy", "precision_recall_f1", "wilson_interval", "mcnemar", "auc", "auroc", "precision_threshold",
    "score_separation", "check_rows",
    "EvalSettings", "METRICS", "evaluate", "format_table",
]

METRICS = ("add", "f1", "bop")


# ------------------------------------------------------------------------------- matching and scores
def match_greedy(errors: np.ndarray, scores: np.ndarray, threshold: float,
                 gt_valid: np.ndarray | None = None) -> np.ndarray:
    """Match estimates to ground truths (bop_toolkit ``match_poses``): in the order of decreasing score
    (ties: input order), each estimate takes the not yet matched valid ground truth with the lowest
    error, provided that error is below ``threshold``.

    Args: errors (E, G); scores (E,); gt_valid (G,) bool or None (all valid).
    Returns: (E,) int, the matched ground-truth index per estimate, -1 for none.
    """
    free = np.ones(np.shape(errors)[-1], dtype=bool) if gt_valid is None else np.array(gt_valid, dtype=bool)
    errors = np.asarray(errors, dtype=np.float64).reshape(len(scores), len(free))
    match = np.full(len(scores), -1)
    for e in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"):
        cand = np.where(free & (errors[e] < threshold), errors[e], np.inf)
        if np.isfinite(cand).any():
            match[e] = int(np.argmin(cand))
            free[match[e]] = False
    return match


def precision_recall_f1(tp: int, fp: int, fn: int) -> dict[str, float]:
    """Precision tp/(tp+fp), recall tp/(tp+fn) and F1, their harmonic mean; 0 where undefined."""
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0}


def wilson_interval(successes: float, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """The Wilson score interval of a proportion, successes / n (95 % at z = 1.96); None if n = 0."""
    if n <= 0:
        return None
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(min(p, max(0.0, centre - half))), float(max(p, min(1.0, centre + half)))  # p inside, despite rounding


def mcnemar(hits_a, hits_b) -> dict:
    """Two methods scored on the same ground truths, paired: ``only_a`` / ``only_b``, how many each
    gets right that the other misses, and ``p``, the exact two-sided McNemar test of their being
    equally often right (the binomial test of the discordant pairs). hits_*: (G,) 0/1 in one order."""
    a, b = np.asarray(hits_a, dtype=bool), np.asarray(hits_b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"mcnemar: {a.shape[0]} against {b.shape[0]} ground truths; the two must be scored on the same")
    only_a, only_b = int((a & ~b).sum()), int((b & ~a).sum())
    n = only_a + only_b
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2 ** n
    return {"only_a": only_a, "only_b": only_b, "p": min(1.0, 2 * tail)}


def auc(errors: np.ndarray, max_threshold: float) -> float:
    """Area under the accuracy-vs-threshold curve for thresholds in [0, max_threshold], normalised to
    [0, 1]: accuracy(t) is the fraction of errors below t; computed exactly as the mean of
    max(0, 1 - error / max_threshold). Args: errors (M,) (inf for a miss). Returns: 0 when M = 0."""
    errors = np.asarray(errors, dtype=np.float64)
    return float(np.clip(1.0 - errors / max_threshold, 0.0, 1.0).mean()) if errors.size else 0.0


def auroc(score: np.ndarray, right: np.ndarray) -> float:
    """The probability that a right estimate outscores a wrong one (ties count half); NaN without both.
    Args: score (N,); right (N,) bool."""
    from scipy.stats import rankdata

    score, right = np.asarray(score, dtype=np.float64), np.asarray(right, dtype=bool)
    n1, n0 = int(right.sum()), int((~right).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    return float((rankdata(score)[right].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def precision_threshold(score: np.ndarray, right: np.ndarray, precision: float = 0.95) -> tuple[float, float]:
    """The lowest score threshold whose estimates scoring at least it are right with ``precision``, and
    the share of the right estimates kept there. Args: score (N,); right (N,) bool. Returns:
    (threshold, recall); (inf, 0) when no threshold reaches ``precision``."""
    score, right = np.asarray(score, dtype=np.float64), np.asarray(right, dtype=bool)
    if not right.any():
        return float("inf"), 0.0
    order = np.argsort(-score, kind="stable")
    s, hits = score[order], np.cumsum(right[order])
    cut = np.flatnonzero(np.r_[s[1:] < s[:-1], True])  # the last estimate of each group of equal scores
    ok = cut[hits[cut] >= precision * (cut + 1)]
    if not len(ok):
        return float("inf"), 0.0
    return float(s[ok[-1]]), float(hits[ok[-1]] / right.sum())


def score_separation(score: np.ndarray, right: np.ndarray, precision: float = 0.95) -> dict:
    """How well scores tell right estimates from wrong ones: counts, ``auroc`` (None without both kinds),
    the ``threshold`` of ``precision`` and the ``recall`` of the right estimates there
    (:func:`precision_threshold`; threshold None when none reaches it)."""
    right = np.asarray(right, dtype=bool)
    a = auroc(score, right)
    th, rec = precision_threshold(score, right, precision)
    return {"right": int(right.sum()), "wrong": int((~right).sum()), "auroc": None if math.isnan(a) else a,
            "precision": precision, "threshold": None if math.isinf(th) else th, "recall": rec}


# ------------------------------------------------------------------------------ dataset evaluation
@dataclass(frozen=True)
class EvalSettings:
    """The evaluation's thresholds, BOP19 defaults. Fractions of the object diameter d unless noted.

    add_th: ADD(-S) correct below add_th·d (also the F1 criterion); its AUC spans [0, add_th·d].
    vsd_delta mm; vsd_taus, vsd_ths, mssd_ths: ·d (VSD thresholds are on its [0, 1] value);
    mspd_ths: px for a 640 px wide image (errors are scaled by 640 / width); visib_gt_min: ground truths
    less visible than this are ignored; max_sym_disc_step: the discretisation of continuous symmetries
    (see :meth:`patchvote.bop.io.ModelInfo.symmetry_transforms`).
    """

    add_th: float = 0.1
    vsd_delta: float = 15.0
    vsd_taus: tuple[float, ...] = BOP19_THRESHOLDS
    vsd_ths: tuple[float, ...] = BOP19_THRESHOLDS
    mssd_ths: tuple[float, ...] = BOP19_THRESHOLDS
    mspd_ths: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))
    visib_gt_min: float = VISIB_GT_MIN
    max_sym_disc_step: float = 0.01


@dataclass
class _Tally:
    """Running counts of one object (or of all): valid ground truths; ADD(-S)/d of each valid ground
    truth's match (inf for none); F1 counts and each counted estimate's (score, right); true positives
    per VSD (tau, threshold), MSSD and MSPD threshold."""

    n_gt: int
    add_errors: list
    scored: list
    tp: int
    fp: int
    fn: int
    ignored: int
    vsd_tp: np.ndarray
    mssd_tp: np.ndarray
    mspd_tp: np.ndarray

    @classmethod
    def empty(cls, s: EvalSettings) -> "_Tally":
        return cls(0, [], [], 0, 0, 0, 0, np.zeros((len(s.vsd_taus), len(s.vsd_ths)), dtype=int),
                   np.zeros(len(s.mssd_ths), dtype=int), np.zeros(len(s.mspd_ths), dtype=int))

    def __iadd__(self, o: "_Tally") -> "_Tally":
        self.n_gt += o.n_gt
        self.add_errors += o.add_errors
        self.scored += o.scored
        self.tp, self.fp, self.fn, self.ignored = self.tp + o.tp, self.fp + o.fp, self.fn + o.fn, self.ignored + o.ignored
        self.vsd_tp, self.mssd_tp, self.mspd_tp = self.vsd_tp + o.vsd_tp, self.mssd_tp + o.mssd_tp, self.mspd_tp + o.mspd_tp
        return self


def check_rows(dataset: BopDataset, rows: list[ResultRow], obj_ids: set[int], where: Path) -> dict:
    """Group results rows by (scene, image, object) -> rows, after checking every id against the dataset.
    Args: rows; obj_ids: the known objects; where: the results file, named in errors. Raises:
    BopFormatError naming the first row whose object, scene or image the dataset lacks."""
    scenes = set(dataset.scene_ids())
    images: dict[int, set[int]] = {}
    grouped: dict[tuple[int, int, int], list[ResultRow]] = defaultdict(list)
    for i, r in enumerate(rows):
        ids = f"scene {r.scene_id}, image {r.im_id}, object {r.obj_id}"
        if r.obj_id not in obj_ids:
            raise BopFormatError(where, f"{ids}: object {r.obj_id} is not in the dataset (objects: "
                                        f"{sorted(obj_ids)})", f"row {i + 1}")
        if r.scene_id not in scenes:
            raise BopFormatError(where, f"{ids}: scene {r.scene_id} is not in split '{dataset.split}' "
                                        f"(scenes: {sorted(scenes)})", f"row {i + 1}")
        if r.scene_id not in images:
            images[r.scene_id] = set(dataset.scene_camera(r.scene_id))
        if r.im_id not in images[r.scene_id]:
            raise BopFormatError(where, f"{ids}: image {r.im_id} is not in scene {r.scene_id} of split "
                                        f"'{dataset.split}'", f"row {i + 1}")
        grouped[(r.scene_id, r.im_id, r.obj_id)].append(r)
    return grouped


def _time_per_image(rows: list[ResultRow]) -> float:
    """bop19_average_time_per_image: the mean over images of the image's time; -1 if any is missing."""
    times = {(r.scene_id, r.im_id): r.time for r in rows}
    if not times or min(times.values()) < 0:
        return -1.0
    return float(np.mean(list(times.values())))


class _DistanceRenders:
    """The distance images (H, W) mm of one frame: the scene's, and of each object rendered alone at a
    pose, each pose rendered once."""

    def __init__(self, renderer: Renderer, depth: np.ndarray, K: np.ndarray):
        self.renderer, self.K, self.shape = renderer, K, depth.shape
        self._per_mm_depth = depth_to_distance(np.ones(depth.shape), K)  # distance = depth x this
        self.scene = depth * self._per_mm_depth
        self._cache: dict[tuple[int, bytes], np.ndarray] = {}

    def __call__(self, obj_id: int, T_m2c: np.ndarray) -> np.ndarray:
        key = (obj_id, T_m2c.tobytes())
        if key not in self._cache:
            h, w = self.shape
            self._cache[key] = self.renderer.render(self.K, w, h, [(obj_id, T_m2c)]).depth * self._per_mm_depth
        return self._cache[key]


def _ad_errors(ests: list[ResultRow], insts: list, info: io.ModelInfo, pts: np.ndarray) -> np.ndarray:
    """(E, G) ADD(-S) / d; infinite where the bounding spheres do not overlap (bop_toolkit's "ad")."""
    d = info.diameter
    e = [[add_or_adi(r.R, r.t, x.T_m2c[:3, :3], x.T_m2c[:3, 3], pts, info.symmetric) / d
          if np.linalg.norm(r.t - x.T_m2c[:3, 3]) < d else np.inf for x in insts] for r in ests]
    return np.array(e, dtype=np.float64).reshape(len(ests), len(insts))


def _bop_errors(top: list[ResultRow], insts: list, obj_id: int, info: io.ModelInfo, pts: np.ndarray,
                syms: np.ndarray, renders: _DistanceRenders, width: int, s: EvalSettings):
    """(E, G, n_tau) VSD, (E, G) MSSD / d and (E, G) MSPD x 640 / width of the top estimates, with
    bop_toolkit's shortcuts: VSD 1 where the bounding spheres' projections do not overlap, MSSD inf
    where the spheres do not."""
    d = info.diameter
    e_vsd = np.ones((len(top), len(insts), len(s.vsd_taus)))
    e_mssd = np.full((len(top), len(insts)), np.inf)
    e_mspd = np.zeros((len(top), len(insts)))
    for a, r in enumerate(top):
        for b, x in enumerate(insts):
            R_g, t_g = x.T_m2c[:3, :3], x.T_m2c[:3, 3]
            if sphere_projections_overlap(0.5 * d, r.t, t_g):
                e_vsd[a, b] = vsd_from_distances(renders.scene, renders(obj_id, x.T_m2c), renders(obj_id, r.T_m2c),
                                                 s.vsd_delta, s.vsd_taus, d)
            if np.linalg.norm(r.t - t_g) < d:
                e_mssd[a, b] = mssd(r.R, r.t, R_g, t_g, pts, syms) / d
            e_mspd[a, b] = mspd(r.R, r.t, R_g, t_g, renders.K, pts, syms) * 640.0 / width
    return e_vsd, e_mssd, e_mspd


def _n_matched(errors: np.ndarray, scores: np.ndarray, ths: tuple[float, ...], valid: np.ndarray) -> np.ndarray:
    """(len(ths),) true positives: valid ground truths matched at each threshold."""
    return np.array([int((match_greedy(errors, scores, th, valid) >= 0).sum()) for th in ths])


def _tally_image_object(ests: list[ResultRow], insts: list, inst_count: int, obj_id: int, info: io.ModelInfo,
                        pts: np.ndarray, syms: np.ndarray | None, renders: _DistanceRenders | None, width: int,
                        metrics: tuple[str, ...], s: EvalSettings) -> _Tally:
    """The counts of one object in one image. ests: its estimates sorted by decreasing score; insts: its
    ground-truth Instances; inst_count: its target's (0 if it is not a target)."""
    t = _Tally.empty(s)
    valid = np.array([inst_count > 0 and x.info.visib_fract >= s.visib_gt_min for x in insts], dtype=bool)
    t.n_gt = int(valid.sum())
    scores = np.array([r.score for r in ests])
    top, top_scores = ests[:inst_count], scores[:inst_count]
    if "add" in metrics or "f1" in metrics:
        e_ad = _ad_errors(ests, insts, info, pts)
    if "add" in metrics and valid.any():
        m = match_greedy(e_ad[:inst_count], top_scores, s.add_th, valid)
        err = np.full(len(insts), np.inf)
        err[m[m >= 0]] = e_ad[:inst_count][m >= 0, m[m >= 0]]
        t.add_errors = err[valid].tolist()
    if "f1" in metrics:  # every estimate; one matched to an ignored ground truth is left out
        match = match_greedy(e_ad, scores, s.add_th)
        counted = np.array([m < 0 or valid[m] for m in match], dtype=bool)
        t.scored = [(float(sc), bool(m >= 0)) for sc, m in zip(scores[counted], match[counted])]
        hit = match[match >= 0]
        t.tp, t.ignored = int(valid[hit].sum()), int((~valid[hit]).sum())
        t.fp, t.fn = len(ests) - len(hit), t.n_gt - t.tp
    if "bop" in metrics and valid.any():
        e_vsd, e_mssd, e_mspd = _bop_errors(top, insts, obj_id, info, pts, syms, renders, width, s)
        t.vsd_tp = np.stack([_n_matched(e_vsd[..., k], top_scores, s.vsd_ths, valid) for k in range(len(s.vsd_taus))])
        t.mssd_tp = _n_matched(e_mssd, top_scores, s.mssd_ths, valid)
        t.mspd_tp = _n_matched(e_mspd, top_scores, s.mspd_ths, valid)
    return t


def evaluate(dataset: BopDataset, rows: list[ResultRow], metrics: tuple[str, ...] = METRICS,
             settings: EvalSettings = EvalSettings(), models_dir: str | None = None,
             results_path: str | Path | None = None, progress: bool = True) -> dict:
    """Score pose estimates against a BOP dataset's ground truth.

    Args:
        dataset: the dataset and split; its scenes need scene_gt.json and scene_gt_info.json, and depth
            images for VSD.
        rows: the estimates (a results CSV, :func:`patchvote.bop.results.read_results`). Only those of
            the target images are scored.
        metrics: any of "add" (ADD(-S) accuracy at add_th·d and its AUC, of the top inst_count estimates),
            "f1" (precision, recall and F1 of all estimates, matched under ADD(-S) < add_th·d; estimates
            matched to an ignored ground truth are left out; with ``score``, how well the scores tell
            the matched estimates from the others, :func:`score_separation`, and in ``all`` every
            estimate's ``scored`` [score, right]), "bop" (BOP19 AR_VSD, AR_MSSD, AR_MSPD and AR, their
            mean).
        models_dir: the models to score with; default ``models_eval`` when the dataset has it (as BOP
            does), else ``models``. Their vertices are the points of ADD, MSSD and MSPD.
        results_path: named in the errors about bad rows.
    Returns:
        A JSON-able dict: ``objects`` (per object id), ``mean`` (mean over the objects that have valid
        ground truths) and ``all`` (pooled over every ground truth; its AR is bop_toolkit's
        ``bop19_average_recall``), with the counts and settings used. Fractions in [0, 1]. ``add``'s
        ``hits`` say which valid ground truths are right, in an order fixed by the dataset alone
        (images, then instances), so that two methods compare ground truth by ground truth (mcnemar).
    Raises:
        ConfigError for an unknown metric; BopFormatError for rows naming unknown objects, scenes or
        images, or for missing ground-truth files or depth images.
    """
    from tqdm import tqdm

    if not metrics or set(metrics) - set(METRICS):
        raise ConfigError(f"metrics: expected some of {', '.join(METRICS)}, got {', '.join(metrics) or 'none'}")
    models_dir = models_dir or ("models_eval" if (dataset.root / "models_eval").is_dir() else dataset.models_dir.name)
    models = BopDataset(dataset.root, dataset.split, models_dir=models_dir)
    infos = models.models_info
    grouped = check_rows(dataset, rows, set(infos), Path(results_path or "results"))
    targets, targets_source = dataset.targets(visib_min=settings.visib_gt_min)
    by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in targets:
        if t["obj_id"] not in infos:
            raise BopFormatError(dataset.root / "test_targets_bop19.json", f"object {t['obj_id']} is not in "
                                 f"{models_dir}/models_info.json", f"scene {t['scene_id']} image {t['im_id']}")
        by_image[(t["scene_id"], t["im_id"])][t["obj_id"]] = t["inst_count"]
    ests_by_image: dict[tuple[int, int], dict[int, list[ResultRow]]] = defaultdict(dict)
    for (scene_id, im_id, obj_id), ests in grouped.items():
        if (scene_id, im_id) in by_image:
            ests_by_image[(scene_id, im_id)][obj_id] = sorted(ests, key=lambda r: -r.score)  # stable, as BOP

    obj_ids = sorted({o for objs in by_image.values() for o in objs} | {o for e in ests_by_image.values() for o in e})
    meshes = {o: models.model(o) for o in obj_ids}
    bop = "bop" in metrics
    syms = {o: infos[o].symmetry_transforms(settings.max_sym_disc_step) if bop else None for o in obj_ids}
    renderer = Renderer(meshes) if bop else None
    width = dataset.camera.width if bop else 0
    tallies = {o: _Tally.empty(settings) for o in obj_ids}

    scene_files: dict[int, tuple] = {}
    for scene_id, im_id in tqdm(sorted(by_image), desc="evaluate", unit="image", disable=not progress):
        if scene_id not in scene_files:
            if not (dataset.scene_dir(scene_id) / "scene_gt_info.json").exists():
                raise BopFormatError(dataset.scene_dir(scene_id) / "scene_gt_info.json",
                                     "missing; evaluation needs each ground truth's visib_fract")
            scene_files = {scene_id: (dataset.scene_camera(scene_id), dataset.scene_gt(scene_id),
                                      dataset.scene_gt_info(scene_id))}
        cams, gts, gt_infos = scene_files[scene_id]
        if im_id not in cams or im_id not in gts or im_id not in gt_infos:
            raise BopFormatError(dataset.scene_dir(scene_id), f"image {im_id} is a target but lacks a camera, "
                                 "ground-truth or ground-truth info entry")
        frame = dataset.frame(scene_id, im_id, cams[im_id], gts[im_id], gt_infos[im_id], load_rgb=False, load_masks=False)
        if bop and frame.depth is None:
            raise BopFormatError(dataset.scene_dir(scene_id) / "depth" / f"{im_id:06d}.png",
                                 "depth image needed for VSD not found")
        renders = _DistanceRenders(renderer, frame.depth, frame.K) if bop else None
        inst_counts, ests = by_image[(scene_id, im_id)], ests_by_image[(scene_id, im_id)]
        for obj_id in sorted(set(inst_counts) | set(ests)):
            insts = [x for x in frame.instances if x.obj_id == obj_id]
            tallies[obj_id] += _tally_image_object(ests.get(obj_id, []), insts, inst_counts.get(obj_id, 0), obj_id,
                                                   infos[obj_id], meshes[obj_id].vertices, syms[obj_id], renders,
                                                   width, metrics, settings)

    total = _Tally.empty(settings)
    for t in tallies.values():
        total += t
    n_top = sum(min(len(e), by_image[k].get(o, 0)) for k, objs in ests_by_image.items() for o, e in objs.items())
    out = {
        "dataset": str(dataset.root), "split": dataset.split, "models": models_dir, "targets": targets_source,
        "metrics": [m for m in METRICS if m in metrics], "settings": asdict(settings),
        "counts": {"estimates": len(rows), "estimates_in_target_images": sum(len(e) for o in ests_by_image.values() for e in o.values()),
                   "estimates_top_n": n_top, "images": len(by_image), "targets": len(targets), "gt_valid": total.n_gt},
        "multi_instance": any(t["inst_count"] > 1 for t in targets),
        "time_per_image_s": _time_per_image(rows),
        "objects": {str(o): _scores(tallies[o], metrics, settings, infos[o]) for o in obj_ids},
    }
    out["mean"] = _mean(out["objects"])
    out["all"] = _scores(total, metrics, settings, None)
    return out


def _scores(t: _Tally, metrics: tuple[str, ...], settings: EvalSettings, info: io.ModelInfo | None) -> dict:
    """One object's (or the pooled) numbers. ADD errors are kept relative to the diameter."""
    out: dict = {"n_gt": t.n_gt}
    if info is not None:
        out.update(diameter=info.diameter, symmetric=info.symmetric)
    if "add" in metrics:
        errors = np.array(t.add_errors)
        right = int((errors < settings.add_th).sum())
        out["add"] = None if t.n_gt == 0 else {
            **({"error": "ADD-S" if info.symmetric else "ADD"} if info is not None else {}),
            "accuracy": right / t.n_gt, "ci95": wilson_interval(right, t.n_gt), "auc": auc(errors, settings.add_th),
            "hits": (errors < settings.add_th).astype(int).tolist()}
    if "f1" in metrics:
        out["f1"] = None if t.tp + t.fp + t.fn == 0 else {
            "tp": t.tp, "fp": t.fp, "fn": t.fn, "ignored": t.ignored, **precision_recall_f1(t.tp, t.fp, t.fn),
            "precision_ci95": wilson_interval(t.tp, t.tp + t.fp), "recall_ci95": wilson_interval(t.tp, t.tp + t.fn)}
        scored = np.array(t.scored, dtype=np.float64).reshape(-1, 2)
        out["score"] = {**score_separation(scored[:, 0], scored[:, 1] > 0),
                        **({"scored": [[float(a), int(b)] for a, b in t.scored]} if info is None else {})}
    if "bop" in metrics:
        if t.n_gt == 0:
            out["bop"] = None
        else:
            rec = {"vsd": t.vsd_tp / t.n_gt, "mssd": t.mssd_tp / t.n_gt, "mspd": t.mspd_tp / t.n_gt}
            ar = {f"ar_{k}": float(v.mean()) for k, v in rec.items()}
            out["bop"] = {**ar, "ar": float(np.mean(list(ar.values()))),
                          **{f"recall_{k}": v.tolist() for k, v in rec.items()}}
    return out


def _mean(objects: dict) -> dict:
    """Mean over the objects that have the number (objects without valid ground truth are left out)."""
    out: dict = {}
    for metric, keys in (("add", ("accuracy", "auc")), ("f1", ("precision", "recall", "f1")),
                         ("bop", ("ar_vsd", "ar_mssd", "ar_mspd", "ar"))):
        blocks = [o[metric] for o in objects.values() if o.get(metric)]
        if any(metric in o for o in objects.values()):
            out[metric] = {k: float(np.mean([b[k] for b in blocks])) for k in keys} if blocks else None
    return out


def format_table(result: dict) -> str:
    """The per-object table of an :func:`evaluate` result, in percent: ADD(-S) accuracy at add_th·d and
    AUC, F1 (when some target has several instances), AR_VSD, AR_MSSD, AR_MSPD and AR."""
    metrics = result["metrics"]
    th = result["settings"]["add_th"]
    cols: list[tuple[str, str, str]] = [("add", "accuracy", f"ADD(-S)@{th:g}d"), ("add", "auc", "AUC")]
    if result["multi_instance"] or set(metrics) == {"f1"}:
        cols.append(("f1", "f1", "F1"))
    cols += [("bop", "ar_vsd", "AR_VSD"), ("bop", "ar_mssd", "AR_MSSD"), ("bop", "ar_mspd", "AR_MSPD"), ("bop", "ar", "AR")]
    cols = [c for c in cols if c[0] in metrics]
    head = ["object", "n_gt", "error"] + [c[2] for c in cols]

    def cells(name: str, block: dict) -> list[str]:
        err = (block.get("add") or {}).get("error", "")
        row = [name, str(block["n_gt"]) if "n_gt" in block else "", err]
        for metric, key, _ in cols:
            v = (block.get(metric) or {}).get(key)
            row.append("-" if v is None else f"{100 * v:.1f}")
        return row

    lines = [cells(o, b) for o, b in result["objects"].items()]
    lines += [cells("mean", result["mean"]), cells("all", result["all"])]
    widths = [max(len(r[i]) for r in [head] + lines) for i in range(len(head))]

    def fmt(r: list[str]) -> str:
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))

    rule = "-" * len(fmt(head))
    body = [fmt(head), rule] + [fmt(r) for r in lines[:-2]] + [rule] + [fmt(r) for r in lines[-2:]]
    note = (f"{result['split']} of {result['dataset']}: {result['counts']['gt_valid']} ground truths "
            f"(visib_fract >= {result['settings']['visib_gt_min']:g}), {result['counts']['estimates']} estimates; "
            "percent; 'mean' over objects, 'all' over instances (BOP's AR)")
    return "\n".join(body + [note])
