"""3DPVNet's accuracy under several estimator settings, on the same checkpoints and frames: ADD(-S)@0.1d
of the best-scoring pose per ground-truth instance at least 10 % visible (its GT visible mask), per
object, by visibility and in all, with the median time per object. Each setting is a JSON object of
EstimatorConfig fields (``cluster``: an object of ClusterConfig fields); the estimator is loaded anew for
each (the near-symmetries are computed at load).

    python benchmarks/bench_estimator.py --checkpoints CKPTS --dataset BOP_DIR [--objects 1,6,10] [--lost] \\
        '{"coarse_iterations": 3}' '{"cluster": {"tau_t": 0.07}}' '{}'

--lost: a line for each target missed, saying where it was lost: the share of the votes (by weight) within
0.15 d of the truth (ADD(-S)), the best coarse and the best fully refined hypothesis (ADD(-S) / d), the pose
returned with its score, and the score of the full ICP started from the truth (the pose a perfect vote
would give): no vote near the truth is a loss of the network; a right hypothesis not returned, of the
ranking; a truth-started ICP that scores lower than the pose returned, of the score.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from patchvote.bop.dataset import VISIB_GT_MIN, BopDataset
from patchvote.errors import PatchvoteError
from patchvote.estimate import EstimatorConfig, FrameContext, PatchVoteEstimator
from patchvote.pose_error import add_or_adi
from patchvote.refine import refine_icp, scene_cloud
from patchvote.segment.masks import object_cloud
from patchvote.voting import ClusterConfig
from patchvote.workers import use_threads

VISIBILITY_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.01)
NEAR = 0.15  # a vote within this ADD(-S) / d of the truth is near it


def votes_near(P: np.ndarray, weights: np.ndarray, error, diameter: float) -> float:
    """The share (by weight) of the votes P (V, 4, 4) T_m2c whose ``error`` (T_m2c -> ADD(-S) mm from the
    truth) is within NEAR x ``diameter`` mm; 0 without votes."""
    near = np.array([error(T) for T in P]) < NEAR * diameter
    return float(weights[near].sum() / max(weights.sum(), 1e-12)) if len(P) else 0.0


class TracedEstimator(PatchVoteEstimator):
    """The estimator, keeping the last target's votes, coarse hypotheses and refined poses."""

    def vote(self, *args, **kwargs):
        patches, P, weights = super().vote(*args, **kwargs)
        self.trace = {"votes": P, "weights": weights}
        return patches, P, weights

    def _alternatives(self, o, hyps, chosen, check):
        self.trace["coarse"] = [h[1] for h in hyps]
        return super()._alternatives(o, hyps, chosen, check)

    def _distinct(self, o, hyps, n, check):
        self.trace["refined"] = [h[1] for h in hyps]  # the last call's: the fully refined poses
        return super()._distinct(o, hyps, n, check)


def lost_line(est: TracedEstimator, inst, cloud, frame: FrameContext, pose, error) -> str:
    """Where a missed target was lost (see the module's docstring)."""
    o, tr = est.objects[inst.obj_id], est.trace
    D = o.info.diameter
    best = {k: min((error(T) for T in tr.get(k, [])), default=np.inf) / D for k in ("coarse", "refined")}
    scene = scene_cloud(cloud, D)
    truth = est.score(o, refine_icp(o.cloud, scene, inst.T_m2c[None]), frame, scene, est.config.fit_tolerance)[0]
    got = f"returned {error(pose.T_m2c) / D:.2f} d, score {pose.score:.2f}" if pose is not None else "no pose"
    return (f"  obj {inst.obj_id} visib {inst.info.visib_fract:.2f} ({len(cloud)} points): votes near the truth "
            f"{100 * votes_near(tr['votes'], tr['weights'], error, D):4.1f} %; best coarse {best['coarse']:.2f} d, refined "
            f"{best['refined']:.2f} d; {got}; truth-started ICP score {truth:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", required=True)
    ap.add_argument("--dataset", required=True, help="BOP dataset with GT visible masks")
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: all checkpoints)")
    ap.add_argument("--lost", action="store_true", help="say where each missed target was lost")
    ap.add_argument("settings", nargs="+", help="EstimatorConfig fields as JSON, one setting each ('{}': the defaults)")
    a = ap.parse_args()
    use_threads(1)
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    frames = list(BopDataset(a.dataset).frames())
    for setting in a.settings:
        fields = json.loads(setting)
        if "cluster" in fields:
            fields["cluster"] = ClusterConfig(**fields["cluster"])
        est = TracedEstimator.load(a.checkpoints, ids, dataclasses.replace(EstimatorConfig(), **fields))
        right: dict[int, list[bool]] = {}
        by_visib: dict[int, list[bool]] = {}
        seconds, lost = [], []
        for f in frames:
            frame = FrameContext(f.depth, f.K)
            for inst in (i for i in f.instances if i.obj_id in est.objects and i.info.visib_fract >= VISIB_GT_MIN):
                o, G = est.objects[inst.obj_id], inst.T_m2c
                error = lambda T: add_or_adi(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], o.points, o.symmetries.shape[0] > 1)
                ok, cloud, pose = False, None, None
                est.trace = {}
                try:
                    cloud = object_cloud(f.depth, f.K, inst.mask_visib, est.min_points)
                    t0 = time.perf_counter()
                    pose = est.estimate_object(inst.obj_id, cloud, 1, frame)[0]
                    seconds.append(time.perf_counter() - t0)
                    ok = error(pose.T_m2c) < 0.1 * o.info.diameter
                except PatchvoteError:  # no usable cloud or no pose: a miss
                    pass
                right.setdefault(inst.obj_id, []).append(ok)
                by_visib.setdefault(int(np.digitize(inst.info.visib_fract, VISIBILITY_BINS)) - 1, []).append(ok)
                if a.lost and not ok:
                    lost.append(lost_line(est, inst, cloud, frame, pose, error) if "votes" in est.trace else
                                f"  obj {inst.obj_id} visib {inst.info.visib_fract:.2f}: no vote (no usable cloud)")
        n_ok, n = sum(sum(v) for v in right.values()), sum(len(v) for v in right.values())
        per = "  ".join(f"{o}: {sum(v)}/{len(v)}" for o, v in sorted(right.items()))
        print(f"{setting:50s} {n_ok:4d}/{n} = {100 * n_ok / max(n, 1):5.1f} %   median {1000 * np.median(seconds):5.1f} ms   {per}",
              flush=True)
        print("  by visibility: " + "  ".join(f"{VISIBILITY_BINS[b]:.1f}-{min(VISIBILITY_BINS[b + 1], 1):.1f}: {sum(v)}/{len(v)}"
                                             for b, v in sorted(by_visib.items())))
        print("\n".join(lost), flush=True)


if __name__ == "__main__":
    main()
