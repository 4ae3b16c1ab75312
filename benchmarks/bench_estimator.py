"""3DPVNet's accuracy under several estimator settings, on the same checkpoints and frames: ADD(-S)@0.1d
of the best-scoring pose per ground-truth instance at least 10 % visible (its GT visible mask), per
object, by visibility and in all, with the median time per object and per stage. Each setting is a
space-separated list of ``section.key=value`` changes (as ``patchvote estimate --set``; '' is the
defaults); the estimator is loaded anew for each.

    python benchmarks/bench_estimator.py --checkpoints CKPTS --dataset BOP_DIR [--objects 1,6,10] [--lost] \\
        'search.enabled=false' 'cluster.tau_t=0.07 rank.hypotheses=5' ''

--lost: a line for each target missed, saying where it was lost: the share of the votes (by weight) within
0.15 d of the truth (ADD(-S)), the best coarse and the best fully refined hypothesis (ADD(-S) / d), the pose
returned with its score, and the score of the full ICP started from the truth (the pose a perfect vote
would give): no vote near the truth is a loss of the network; a right hypothesis not returned, of the
ranking; a truth-started ICP that scores lower than the pose returned, of the score.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from patchvote.bop.dataset import VISIB_GT_MIN, BopDataset
from patchvote.errors import PatchvoteError
from patchvote.estimate import FrameContext, PatchVoteEstimator
from patchvote.pipeline import Hypothesis, Segment
from patchvote.pose_error import add_or_adi
from patchvote.runner import method_config
from patchvote.segment.masks import object_cloud
from patchvote.workers import use_threads

VISIBILITY_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.01)
NEAR = 0.15  # a vote within this ADD(-S) / d of the truth is near it


def votes_near(P: np.ndarray, weights: np.ndarray, error, diameter: float) -> float:
    """The share (by weight) of the votes P (V, 4, 4) T_m2c whose ``error`` (T_m2c -> ADD(-S) mm from the
    truth) is within NEAR x ``diameter`` mm; 0 without votes."""
    near = np.array([error(T) for T in P]) < NEAR * diameter
    return float(weights[near].sum() / max(weights.sum(), 1e-12)) if len(P) else 0.0


class TracedEstimator(PatchVoteEstimator):
    """The estimator, keeping the last target's votes (``vote``), and through the back-end's trace hook
    its hypotheses before the full ICP and its refined poses."""

    def vote(self, *args, **kwargs):
        patches, P, weights = super().vote(*args, **kwargs)
        self.traced = {"votes": P, "weights": weights}
        return patches, P, weights

    def record(self, stage, hyps, segment) -> None:
        if stage in ("coarse", "symmetries"):
            self.traced["coarse"] = [h.T_m2c for h in hyps]
        elif stage in ("refine", "search"):
            self.traced["refined"] = [h.T_m2c for h in hyps]


def lost_line(est: TracedEstimator, inst, cloud, frame: FrameContext, pose, error) -> str:
    """Where a missed target was lost (see the module's docstring)."""
    o, tr = est.objects[inst.obj_id], est.traced
    D = o.info.diameter
    best = {k: min((error(T) for T in tr.get(k, [])), default=np.inf) / D for k in ("coarse", "refined")}
    [truth] = est.backend.refined(o.model, [Hypothesis(inst.T_m2c)], Segment(cloud, 1, frame, D))
    got = f"returned {error(pose.T_m2c) / D:.2f} d, score {pose.score:.2f}" if pose is not None else "no pose"
    return (f"  obj {inst.obj_id} visib {inst.info.visib_fract:.2f} ({len(cloud)} points): votes near the truth "
            f"{100 * votes_near(tr['votes'], tr['weights'], error, D):4.1f} %; best coarse {best['coarse']:.2f} d, refined "
            f"{best['refined']:.2f} d; {got}; truth-started ICP score {truth.score:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", required=True)
    ap.add_argument("--dataset", required=True, help="BOP dataset with GT visible masks")
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: all checkpoints)")
    ap.add_argument("--lost", action="store_true", help="say where each missed target was lost")
    ap.add_argument("settings", nargs="+", help="space-separated section.key=value changes, one setting each ('': the defaults)")
    a = ap.parse_args()
    use_threads(1)
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    frames = list(BopDataset(a.dataset).frames())
    for setting in a.settings:
        est = TracedEstimator.load(a.checkpoints, ids, method_config("3dpvnet", tuple(setting.split())))
        est.backend.trace = est.record
        stages: dict[str, list[float]] = {}
        right: dict[int, list[bool]] = {}
        by_visib: dict[int, list[bool]] = {}
        seconds, lost = [], []
        for f in frames:
            frame = FrameContext(f.depth, f.K)
            for inst in (i for i in f.instances if i.obj_id in est.objects and i.info.visib_fract >= VISIB_GT_MIN):
                o, G = est.objects[inst.obj_id], inst.T_m2c
                error = lambda T: add_or_adi(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], o.model.points,  # noqa: E731
                                             len(o.model.symmetries) > 1)
                ok, cloud, pose = False, None, None
                est.traced = {}
                try:
                    cloud = object_cloud(f.depth, f.K, inst.mask_visib, est.min_points)
                    t0 = time.perf_counter()
                    pose = est.estimate_object(inst.obj_id, cloud, 1, frame)[0]
                    seconds.append(time.perf_counter() - t0)
                    for k, v in pose.timings.items():
                        stages.setdefault(k, []).append(v)
                    ok = error(pose.T_m2c) < 0.1 * o.info.diameter
                except PatchvoteError:  # no usable cloud or no pose: a miss
                    pass
                right.setdefault(inst.obj_id, []).append(ok)
                by_visib.setdefault(int(np.digitize(inst.info.visib_fract, VISIBILITY_BINS)) - 1, []).append(ok)
                if a.lost and not ok:
                    lost.append(lost_line(est, inst, cloud, frame, pose, error) if "votes" in est.traced else
                                f"  obj {inst.obj_id} visib {inst.info.visib_fract:.2f}: no vote (no usable cloud)")
        n_ok, n = sum(sum(v) for v in right.values()), sum(len(v) for v in right.values())
        per = "  ".join(f"{o}: {sum(v)}/{len(v)}" for o, v in sorted(right.items()))
        print(f"{setting:50s} {n_ok:4d}/{n} = {100 * n_ok / max(n, 1):5.1f} %   median {1000 * np.median(seconds):5.1f} ms   {per}",
              flush=True)
        print("  median ms by stage: " + "  ".join(f"{k} {1000 * np.median(v):.1f}" for k, v in stages.items()))
        print("  by visibility: " + "  ".join(f"{VISIBILITY_BINS[b]:.1f}-{min(VISIBILITY_BINS[b + 1], 1):.1f}: {sum(v)}/{len(v)}"
                                             for b, v in sorted(by_visib.items())))
        print("\n".join(lost), flush=True)


if __name__ == "__main__":
    main()
