"""3DPVNet training figures: wall time of a checkpoint's training (from its metrics log) and the vote
error distribution — on the held-out rendered views logged at the last epoch, on patches of the
complete model, and on patches cut from the segments of a synthetic dataset (GT visible masks).

    python benchmarks/bench_train.py --checkpoints CKPTS --dataset BOP_DIR [--objects 1,6,10]

To train first: ``patchvote train --models DIR --obj-id N --out CKPTS`` (its wall time is printed).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from patchvote.bop.dataset import BopDataset
from patchvote.estimate import EstimatorConfig, PatchVoteEstimator, VoteConfig
from patchvote.geometry.mesh import sample_surface
from patchvote.geometry.se3 import make_T
from patchvote.patches import cut_patches
from patchvote.segment.masks import object_cloud
from patchvote.train.loop import vote_errors
from patchvote.voting import votes


def _stats(rot: np.ndarray, trans: np.ndarray, diameter: float) -> str:
    ok = (rot < 15) & (trans < 0.1 * diameter)
    return (f"n {len(rot):5d}  rotation median {np.median(rot):6.1f} deg  translation median {np.median(trans):6.1f} mm  "
            f"within 15 deg & 0.1 d: {100 * ok.mean():5.1f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", required=True)
    ap.add_argument("--dataset", required=True, help="synthetic BOP dataset with GT masks")
    ap.add_argument("--objects", default=None)
    a = ap.parse_args()
    est = PatchVoteEstimator.load(a.checkpoints, [int(x) for x in a.objects.split(",")] if a.objects else None,
                         EstimatorConfig(votes=VoteConfig(per_patch=1)))  # each patch's most confident hypothesis
    ds = BopDataset(a.dataset)
    for obj_id, o in sorted(est.objects.items()):
        log_path = Path(a.checkpoints) / f"obj_{obj_id:06d}" / "metrics.jsonl"
        log = [json.loads(line) for line in log_path.read_text().splitlines()]
        d = o.info.diameter
        print(f"object {obj_id} (D = {d:.1f} mm): {len(log)} epochs, training wall time {log[-1]['seconds']:.0f} s")
        val = log[-1]["val_views"]
        if val:
            print(f"  held-out views  : rotation median {val['rot_median_deg']:6.1f} deg  translation median "
                  f"{val['trans_median_mm']:6.1f} mm  within 15 deg & 0.1 d: {100 * val['within_15deg_0.1d']:5.1f} %")
        pts, nrm = sample_surface(o.mesh, 60_000, np.random.default_rng(0))
        p = cut_patches(pts, d, dataclasses.replace(o.cfg.patch, patches=600), np.random.default_rng(1), normals=nrm)
        f = torch.from_numpy
        with torch.inference_mode():
            R, t, logits = o.net.decode(o.net(f(p.inputs), torch.arange(len(p)), f(p.neighbours), f(p.omega), f(p.geometry)))
        top = logits.argmax(dim=1)  # each patch's most confident hypothesis: its vote
        R, t = R[torch.arange(len(p)), top], t[torch.arange(len(p)), top]
        P = votes(p.T_g2l, make_T(R.double().numpy(), t.double().numpy() * o.cfg.patch.radius * d))
        print("  model patches   : " + _stats(*vote_errors(P, np.eye(4), o.model.symmetries), d))
        rot, trans = [], []
        for frame in ds.frames():
            for inst in frame.instances:
                if inst.obj_id == obj_id and inst.info.visib_fract > 0.3:
                    _, P, _ = est.vote(obj_id, object_cloud(frame.depth, frame.K, inst.mask_visib))
                    r, tr = vote_errors(P, inst.T_m2c, o.model.symmetries)
                    rot.append(r)
                    trans.append(tr)
        if rot:
            print("  scene patches   : " + _stats(np.concatenate(rot), np.concatenate(trans), d))


if __name__ == "__main__":
    main()
