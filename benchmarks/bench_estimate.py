"""Time per object of 3DPVNet estimation, split into its stages (cloud, patches, network, clustering and
the back-end's, ``pipeline.STAGES``; p50, p95), and the network's achieved GFLOP/s against a plain torch
matmul measured in the same run.

    python benchmarks/bench_estimate.py --checkpoints CKPTS --dataset BOP_DIR [--objects 1,6,10] \
        [--set symmetries.enabled=false --set refine.poses=1]

Uses the ground-truth visible masks of instances with visib_fract > 0.3.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from patchvote.bop.dataset import BopDataset
from patchvote.estimate import PatchVoteEstimator, Target
from patchvote.pipeline import STAGES
from patchvote.runner import method_config
from patchvote.segment.masks import object_cloud


def network_gflops(est: PatchVoteEstimator, obj_id: int, cloud: np.ndarray, repeats: int = 30) -> tuple[float, float, float]:
    """(GFLOP per pass, achieved GFLOP/s, seconds per pass) of one network pass on a segment's patches."""
    from patchvote.patches import cut_patches

    o = est.objects[obj_id]
    p = cut_patches(cloud, o.info.diameter, o.cfg.patch, np.random.default_rng(0))
    f = torch.from_numpy
    args = (f(p.inputs), torch.arange(len(p)), f(p.neighbours), f(p.omega), f(p.geometry))
    with torch.inference_mode():
        with FlopCounterMode(display=False) as counter:
            o.net(*args)
        flops = counter.get_total_flops()
        o.net(*args)
        start = time.perf_counter()
        for _ in range(repeats):
            o.net(*args)
        seconds = (time.perf_counter() - start) / repeats
    return flops / 1e9, flops / seconds / 1e9, seconds


def matmul_gflops(n: int = 512, repeats: int = 30) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 / ((time.perf_counter() - start) / repeats) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--objects", default=None, help="comma-separated ids (default: all checkpoints)")
    ap.add_argument("--max-targets", type=int, default=60, help="per object")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting of the estimator, as patchvote estimate --set (repeatable)")
    a = ap.parse_args()
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    est = PatchVoteEstimator.load(a.checkpoints, ids, method_config("3dpvnet", tuple(a.set)))
    ds = BopDataset(a.dataset)
    stages = ("cloud", "patches", "network", "clustering", *STAGES)
    per: dict[int, list[dict]] = {o: [] for o in est.obj_ids}
    sample_cloud = {}
    for frame in ds.frames():
        for inst in frame.instances:
            if inst.obj_id not in est.obj_ids or inst.info.visib_fract <= 0.3 or len(per[inst.obj_id]) >= a.max_targets:
                continue
            start = time.perf_counter()
            out = est.estimate(frame.depth, frame.K, [Target(inst.obj_id, mask=inst.mask_visib)])
            total = time.perf_counter() - start
            if out:
                per[inst.obj_id].append(dict(out[0].timings, total=total))
                sample_cloud.setdefault(inst.obj_id, object_cloud(frame.depth, frame.K, inst.mask_visib))
    print(f"torch threads: {torch.get_num_threads()}")
    print(f"{'object':>6s} {'n':>4s} " + " ".join(f"{s + ' p50/p95 ms':>22s}" for s in (*stages, "total")))
    everything = []
    for obj_id, rows in sorted(per.items()):
        everything += rows
        cells = [f"{1000 * np.median([r.get(s, 0.0) for r in rows]):9.1f} / {1000 * np.percentile([r.get(s, 0.0) for r in rows], 95):7.1f}"
                 for s in (*stages, "total")] if rows else ["-"] * 6
        print(f"{obj_id:6d} {len(rows):4d} " + " ".join(f"{c:>22s}" for c in cells))
    if everything:
        print(f"{'all':>6s} {len(everything):4d} " + " ".join(
            f"{1000 * np.median([r.get(s, 0.0) for r in everything]):9.1f} / {1000 * np.percentile([r.get(s, 0.0) for r in everything], 95):7.1f}".rjust(22)
            for s in (*stages, "total")))
    for obj_id, cloud in sorted(sample_cloud.items()):
        gf, rate, sec = network_gflops(est, obj_id, cloud)
        mm = matmul_gflops()
        print(f"network obj {obj_id}: {gf:.3f} GFLOP per pass in {1000 * sec:.1f} ms = {rate:.1f} GFLOP/s; "
              f"torch matmul 512x512 in the same run: {mm:.1f} GFLOP/s ({100 * rate / mm:.0f} %)")


if __name__ == "__main__":
    main()
