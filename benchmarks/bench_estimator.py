"""3DPVNet's accuracy under several estimator settings, on the same checkpoints and frames: ADD(-S)@0.1d
of the best-scoring pose per ground-truth instance at least 10 % visible (its GT visible mask), per
object and in all, with the median time per object. Each setting is a JSON object of EstimatorConfig
fields; the estimator is loaded anew for each (the near-symmetries are computed at load).

    python benchmarks/bench_estimator.py --checkpoints CKPTS --dataset BOP_DIR [--objects 1,6,10] \\
        '{"coarse_iterations": 3}' '{}'

ICP (Open3D's threaded reductions) is not bit-reproducible: single targets can change from run to run.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from patchvote.bop.dataset import VISIB_GT_MIN, BopDataset
from patchvote.errors import PatchvoteError
from patchvote.estimate import EstimatorConfig, FrameContext, PatchVoteEstimator
from patchvote.pose_error import add_or_adi
from patchvote.segment.masks import object_cloud


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", required=True)
    ap.add_argument("--dataset", required=True, help="BOP dataset with GT visible masks")
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: all checkpoints)")
    ap.add_argument("settings", nargs="+", help="EstimatorConfig fields as JSON, one setting each ('{}': the defaults)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    frames = list(BopDataset(a.dataset).frames())
    for setting in a.settings:
        est = PatchVoteEstimator.load(a.checkpoints, ids, dataclasses.replace(EstimatorConfig(), **json.loads(setting)))
        right: dict[int, list[bool]] = {}
        seconds = []
        for f in frames:
            frame = FrameContext(f.depth, f.K)
            for inst in (i for i in f.instances if i.obj_id in est.objects and i.info.visib_fract >= VISIB_GT_MIN):
                o = est.objects[inst.obj_id]
                ok = False
                try:
                    cloud = object_cloud(f.depth, f.K, inst.mask_visib, est.min_points)
                    t0 = time.perf_counter()
                    pose = est.estimate_object(inst.obj_id, cloud, 1, frame)[0]
                    seconds.append(time.perf_counter() - t0)
                    G = inst.T_m2c
                    ok = add_or_adi(pose.R, pose.t, G[:3, :3], G[:3, 3], o.points, o.symmetries.shape[0] > 1) < 0.1 * o.info.diameter
                except PatchvoteError:  # no usable cloud or no pose: a miss
                    pass
                right.setdefault(inst.obj_id, []).append(ok)
        n_ok, n = sum(sum(v) for v in right.values()), sum(len(v) for v in right.values())
        per = "  ".join(f"{o}: {sum(v)}/{len(v)}" for o, v in sorted(right.items()))
        print(f"{setting:50s} {n_ok:4d}/{n} = {100 * n_ok / max(n, 1):5.1f} %   median {1000 * np.median(seconds):5.1f} ms   {per}",
              flush=True)


if __name__ == "__main__":
    main()
