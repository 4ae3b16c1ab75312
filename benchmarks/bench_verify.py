"""Pose verification (patchvote.verify): its cost, and how well its score tells right poses from wrong ones.

1. Cost: ``verify`` for 1, 10, 100 and 500 hypotheses of an LM-O model on a 640 x 480 frame (the median
   of repeated calls), beside the estimator's current score on the same hypotheses (the soft fit on the
   GT segment times the depth consistency, ``PoseModel.soft_fit`` and ``depth_consistency``).
2. Separation: synthetic frames with the real poses of LM-O test scene 2 (``synth --layout lmo-gt``,
   three distractors, the structured-light sensor model). For each target (visible fraction >= 0.1),
   hypotheses of four kinds: ``near`` (the truth turned by up to 5 deg and moved by up to 0.03 D),
   ``random`` (up to 180 deg and 0.5 D), ``icp`` (the random ones after the estimator's ICP on the
   target's segment: wrong poses that fit the points) and ``elsewhere`` (ICP onto another object's or a
   distractor's segment: a pose on the clutter). Right: ADD(-S) < 0.1 D, and, stricter for the symmetric
   objects (ADD-S also accepts poses turned off the symmetry, e.g. a flat part turned about its long
   axis), ADD up to the model's symmetries < 0.1 D. Per object: the AUROC of ``verify``'s score, with
   its colour factor, of the current score (on the segment each hypothesis was fitted to, as the
   estimator scores it) and of verify's score times the soft fit; the pooled threshold of precision
   >= 0.95 and the recall there.

    python benchmarks/bench_verify.py [--models ../shared/data/lmo/models] [--frames 10] [--seed 0]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from patchvote.bop import io
from patchvote.errors import EstimationError
from patchvote.metrics import auroc, precision_threshold
from patchvote.pipeline import FrameContext, PoseModel, RefineConfig
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import transform_points
from patchvote.pose_error import add_or_adi
from patchvote.refine import refine_icp, scene_cloud
from patchvote.segment.masks import object_cloud
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.render import Renderer
from patchvote.synth.scenes import SynthConfig, render_views
from patchvote.verify import VerifyConfig, VerifyModel, verify

MODELS = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo" / "models"
SAMPLES = 3000  # model samples, as the estimator's EstimatorConfig.model_points


def perturb(T: np.ndarray, rng: np.random.Generator, max_deg: float, max_shift: float, n: int) -> np.ndarray:
    """n poses: T turned about its origin by angles uniform in [0, max_deg] about random axes and moved by
    distances uniform in [0, max_shift] mm in random directions. Returns: (n, 4, 4)."""
    def unit(k):
        v = rng.normal(size=(k, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    out = np.repeat(T[None], n, axis=0)
    out[:, :3, :3] = axis_angle_to_matrix(unit(n) * np.radians(rng.uniform(0, max_deg, (n, 1)))) @ T[:3, :3]
    out[:, :3, 3] += unit(n) * rng.uniform(0, max_shift, (n, 1))
    return out


class Object:
    """One model prepared for both scores: verify's model and the estimator's (points, normals, tree)."""

    def __init__(self, obj_id: int, mesh, info, seed: int):
        self.verify = VerifyModel.from_mesh(mesh, info.diameter, SAMPLES, np.random.default_rng([seed, 1]))
        self.model = PoseModel(obj_id, mesh, info.diameter, info.symmetry_transforms(), seed, SAMPLES)
        self.cloud = self.model.cloud
        pick = np.random.default_rng(seed).choice(len(mesh.vertices), min(1000, len(mesh.vertices)), replace=False)
        self.points = mesh.vertices[pick]  # for the pose errors
        self.info = info
        self.symmetries = info.symmetry_transforms()

    def errors(self, T_e: np.ndarray, T_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ADD(-S) and ADD up to the symmetries of the poses T_e (H, 4, 4) against T_g (4, 4), / D: (H,) each."""
        add_s = [add_or_adi(T[:3, :3], T[:3, 3], T_g[:3, :3], T_g[:3, 3], self.points, self.info.symmetric) for T in T_e]
        gt = transform_points(T_g @ self.symmetries, self.points)  # (S, N, 3)
        est = transform_points(T_e, self.points)  # (H, N, 3)
        sym = np.linalg.norm(est[:, None] - gt[None], axis=-1).mean(axis=-1).min(axis=1)
        return np.array(add_s) / self.info.diameter, sym / self.info.diameter


def current_score(o: Object, T: np.ndarray, segment: np.ndarray, frame: FrameContext) -> tuple[np.ndarray, np.ndarray]:
    """The former score of fully refined poses (``verify.enabled=false``), the soft fit on the segment
    times the depth consistency, and the soft fit alone. Returns: both (H,)."""
    fit = o.model.soft_fit(segment, T, RefineConfig().fit_tolerance)
    return fit * o.model.depth_consistency(T, frame), fit


def timing(objects: dict[int, Object], view, depth: np.ndarray, rng: np.random.Generator) -> None:
    i = next(i for i, p in enumerate(view.placements) if p.gt)
    p = view.placements[i]
    o = objects[p.key]
    T = view.T_w2c @ p.T_m2w
    segment = scene_cloud(object_cloud(depth, view.K, view.visible == i), o.info.diameter)
    frame = FrameContext(depth, view.K)
    print(f"\ncost on a {depth.shape[1]} x {depth.shape[0]} frame, object {p.key} (D = {o.info.diameter:.0f} mm, "
          f"{SAMPLES} samples), median ms per call")
    print(f"{'H':>5} {'verify':>8} {'current':>8}")
    for H in (1, 10, 100, 500):
        Ts = perturb(T, rng, 30, 0.1 * o.info.diameter, H)
        row = []
        for fn in (lambda: verify(o.verify, Ts, frame), lambda: current_score(o, Ts, segment, frame)):
            fn()
            runs = []
            while sum(runs) < 1.0 or len(runs) < 3:
                t0 = time.perf_counter()
                fn()
                runs.append(time.perf_counter() - t0)
            row.append(1000 * float(np.median(runs)))
        print(f"{H:>5} {row[0]:>8.1f} {row[1]:>8.1f}")


def ablation(rows: list, right: np.ndarray) -> None:
    """The pooled AUROC of verify's score with each of its factors alone and left out (default settings).
    rows: the rows whose last three columns are explained, violation and agree; right: (len(rows),) bool."""
    cfg = VerifyConfig()
    explained, violation, agree = np.array([r[-3:] for r in rows], dtype=float).T
    factors = {"explained": explained, "(1 - violation)^k": (1 - violation) ** cfg.violation_power,
               "min(1, agree / min_agree)": np.minimum(1, agree / cfg.min_agree)}
    print(f"  verify's factors, pooled AUROC: all three {auroc(np.prod(list(factors.values()), axis=0), right):.3f}")
    for k, v in factors.items():
        rest = np.prod([w for j, w in factors.items() if j != k], axis=0)
        print(f"    {k:>26}: alone {auroc(v, right):.3f}, left out {auroc(rest, right):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, default=MODELS)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-kind", type=int, default=12, help="hypotheses of each kind per target")
    args = ap.parse_args()
    scene_gt = args.models.resolve().parent / "test" / "000002" / "scene_gt.json"
    if not (args.models / "models_info.json").is_file() or not scene_gt.is_file():
        print(f"skipped: no LM-O models and scene_gt.json at {args.models} (../test/000002/scene_gt.json)")
        return
    infos = io.load_models_info(args.models / "models_info.json")
    gt_ids = sorted({g.obj_id for lst in io.load_scene_gt(scene_gt).values() for g in lst} & set(infos))
    meshes = {o: io.load_model(args.models / f"obj_{o:06d}.ply") for o in gt_ids}
    objects = {o: Object(o, meshes[o], infos[o], args.seed) for o in gt_ids}
    renderer = Renderer(meshes)
    cfg = SynthConfig(scenes=1, images=args.frames, objects=tuple(gt_ids), layout="lmo-gt", layout_file=str(scene_gt),
                      distractors=3, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    colour = VerifyConfig(colour_tolerance=15)
    # (kind, right by ADD(-S), right by ADD up to the symmetries, verify, verify+colour, current, verify x fit,
    # verify's explained, violation, agree)
    rows: dict[int, list] = {o: [] for o in gt_ids}
    t_start = time.perf_counter()
    for k, view in enumerate(render_views(args.models, cfg)):
        depth = apply_depth_noise(view.depth, view.normals, view.K, DepthNoise(), np.random.default_rng([args.seed, k]))
        if k == 0:
            timing(objects, view, depth, rng)
        frame, coloured = FrameContext(depth, view.K), FrameContext(depth, view.K, view.rgb)
        segments = {}
        for i in range(len(view.placements)):
            try:
                seg = object_cloud(depth, view.K, view.visible == i, 50)
            except EstimationError:
                continue
            segments[i] = seg
        for i, p in enumerate(view.placements):
            if not p.gt or i not in segments:
                continue
            o = objects[p.key]
            D = o.info.diameter
            T = view.T_w2c @ p.T_m2w
            silhouette = renderer.silhouette(p.key, T, view.K, depth.shape[1], depth.shape[0]).sum()
            if (view.visible == i).sum() < 0.1 * silhouette:
                continue
            own = scene_cloud(segments[i], D)
            near = perturb(T, rng, 5, 0.03 * D, args.per_kind)
            rand = perturb(T, rng, 180, 0.5 * D, args.per_kind)
            icp = refine_icp(o.cloud, own, rand).T_m2c
            others = [j for j in segments if j != i]
            starts, on = [], []
            for j in rng.choice(others, args.per_kind) if others else []:
                S = perturb(T, rng, 180, 0, 1)[0]
                S[:3, 3] = segments[j].mean(axis=0) + S[:3, :3] @ (-o.points.mean(axis=0))
                starts.append(S)
                on.append(j)
            kinds = [("near", near, own), ("random", rand, own), ("icp", icp, own)]
            for S, j in zip(starts, on):
                kinds.append(("elsewhere", refine_icp(o.cloud, scene_cloud(segments[j], D), S[None]).T_m2c, scene_cloud(segments[j], D)))
            for kind, Ts, seg in kinds:
                add_s, add_sym = o.errors(Ts, T)
                res = verify(o.verify, Ts, frame)
                v = res.score
                vc = verify(o.verify, Ts, coloured, colour).score
                c, fit = current_score(o, Ts, seg, frame)
                rows[p.key] += list(zip([kind] * len(Ts), add_s < 0.1, add_sym < 0.1, v, vc, c, v * fit,
                                        res.explained, res.violation, res.agree))
        print(f"frame {k + 1}/{args.frames} done ({time.perf_counter() - t_start:.0f} s)", flush=True)

    names = ("verify", "verify+colour", "current", "verify x fit")
    header = f"{'obj':>10} {'right':>6} {'wrong':>6} " + " ".join(f"{n:>14}" for n in names)
    for label, col in (("ADD(-S)", 1), ("ADD up to the symmetries", 2)):
        print(f"\nAUROC, right = {label} < 0.1 D; {args.frames} synthetic LM-O frames (structured-light noise)\n{header}")

        def line(name, lst):
            right = np.array([r[col] for r in lst], dtype=bool)
            scores = np.array([r[3:7] for r in lst], dtype=float).T
            print(f"{name:>10} {right.sum():>6} {(~right).sum():>6} " + " ".join(f"{auroc(s, right):>14.3f}" for s in scores))
            return right, scores

        for o in gt_ids:
            if rows[o]:
                line(str(o), rows[o])
        pooled = [r for o in gt_ids for r in rows[o]]
        right, scores = line("all", pooled)
        for k in ("random", "icp", "elsewhere"):  # every right pose against this kind's wrong ones
            line(k, [r for r in pooled if r[col] or r[0] == k])
        for n, s in zip(names, scores):
            th, rec = precision_threshold(s, right)
            print(f"  {n}: precision >= 0.95 from score {th:.3f}, recall there {rec:.3f}")
        ablation(pooled, right)


if __name__ == "__main__":
    main()
