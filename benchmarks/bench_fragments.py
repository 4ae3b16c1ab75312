"""How right 3DPVNet's votes are when only part of the object is seen: noisy views rendered as the
training views are (the checkpoint's distances and noise, other poses), each cut by a random plane to a
share of its points, voted on by the estimator (its patch count, every hypothesis). Per object and
share kept: the share of the votes (by weight) within 0.15 d of the truth (ADD(-S), as
``bench_estimator.py --lost``), the views where under 1 % is, and the median point count of the cut view.
Several checkpoint roots are compared on the same views.

    python benchmarks/bench_fragments.py --checkpoints CKPTS [CKPTS2 ...] [--objects 1,6] [--views 40] \\
        [--kept 1,0.5,0.35,0.2]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from patchvote.estimate import PatchVoteEstimator
from patchvote.pose_error import add_or_adi
from patchvote.train.data import render_views
from patchvote.workers import use_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_estimator import NEAR, votes_near  # noqa: E402


def cut_to(points: np.ndarray, kept: float, rng: np.random.Generator) -> np.ndarray:
    """The ``kept`` share of ``points`` (N, 3) on one side of a plane of random direction."""
    if kept >= 1:
        return points
    s = points @ rng.normal(size=3)
    return points[s >= np.quantile(s, 1 - kept)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", required=True, help="checkpoint roots, compared on the same views")
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: those of the first root)")
    ap.add_argument("--views", type=int, default=40, help="views per object")
    ap.add_argument("--kept", default="1,0.5,0.35,0.2", help="shares of each view's points kept")
    ap.add_argument("--seed", type=int, default=123)
    a = ap.parse_args()
    use_threads(1)
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    roots = {root: PatchVoteEstimator.load(root, ids) for root in a.checkpoints}
    first = next(iter(roots.values()))
    kept = [float(k) for k in a.kept.split(",")]
    print(f"votes within {NEAR} d of the truth (by weight), mean over {a.views} views; in brackets the views with under 1 %")
    print(f"{'object':>6} {'kept':>5} {'points':>6}  " + "  ".join(f"{Path(r).name:>24}" for r in roots))
    for obj_id in sorted(first.objects):
        o = first.objects[obj_id]
        views = render_views(o.mesh, o.cfg, a.views, np.random.default_rng([a.seed, obj_id]))
        for k in kept:
            rng = np.random.default_rng([a.seed, obj_id, round(1000 * k)])
            clouds = [(cut_to(v.points, k, rng), v.T_m2c) for v in views]
            clouds = [(c, G) for c, G in clouds if len(c) >= first.min_points]
            cells = []
            for est in roots.values():
                if obj_id not in est.objects:
                    cells.append("-")
                    continue
                share = []
                for cloud, G in clouds:
                    _, P, w = est.vote(obj_id, cloud)
                    error = lambda T: add_or_adi(T[:3, :3], T[:3, 3], G[:3, :3], G[:3, 3], o.model.points, len(o.model.symmetries) > 1)
                    share.append(votes_near(P, w, error, o.info.diameter))
                share = np.array(share)
                cells.append(f"{100 * share.mean():5.1f} % ({100 * np.mean(share < 0.01):3.0f} % < 1 %)")
            points = np.median([len(c) for c, _ in clouds])
            print(f"{obj_id:>6} {k:>5.2f} {points:>6.0f}  " + "  ".join(f"{c:>24}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
