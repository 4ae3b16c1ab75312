"""Mask R-CNN (light backbone) trained from scratch on CPU within a wall-clock budget, evaluated on
held-out synthetic frames: mean mask IoU and detection recall of the instances with visib_fract > 0.3.

Data: benchmarks/synthetic_scenes.py (LM-O models, ../shared/data/lmo); training scene 1, held-out
scene 2 (other seed). Training stops at the budget (TrainOptions.time_limit_s), mid-epoch if need be.
Definitions, per held-out GT instance (visib_fract > 0.3):
IoU = best mask IoU with a prediction of the same object (0 if none); detected = that IoU >= 0.5.

    python benchmarks/bench_segment.py [--work DIR] [--budget-min 45] [--train-frames 240] ...
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from patchvote.bop.dataset import BopDataset
from patchvote.errors import EstimationError
from patchvote.segment.maskrcnn import MaskRCNNConfig, load_checkpoint, predict
from patchvote.segment.masks import object_cloud
from patchvote.segment.training import TrainOptions, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic_scenes import LMO, SurfaceDistance, write_scenes  # noqa: E402


def evaluate(dataset: BopDataset, ckpt: Path, scene_id: int, score_threshold: float, obj_ids: list[int],
             min_visib: float = 0.3, outlier_mm: float = 5.0) -> dict:
    """Mask IoU / recall, and the outlier fraction (points > outlier_mm from the GT model surface) of
    the clouds cut from matched predicted masks (IoU >= 0.5) and from the GT masks, erosion 0 vs 2 px."""
    model, config, state, _ = load_checkpoint(ckpt)
    distance = SurfaceDistance(dataset, obj_ids)
    ious, times = [], []
    clouds = {(src, e): [0, 0] for src in ("pred", "gt") for e in (0, 1, 2)}
    for frame in dataset.frames([scene_id]):
        t = time.perf_counter()
        dets = predict(model, config, frame.rgb, score_threshold)
        times.append(time.perf_counter() - t)
        for inst in frame.instances:
            if inst.info.visib_fract <= min_visib:
                continue
            best, best_mask = 0.0, None
            for obj_id, _, m in dets:
                if obj_id == inst.obj_id:
                    iou = np.logical_and(m, inst.mask_visib).sum() / np.logical_or(m, inst.mask_visib).sum()
                    if iou > best:
                        best, best_mask = iou, m
            ious.append(best)
            if best < 0.5:
                continue
            for src, mask in (("pred", best_mask), ("gt", inst.mask_visib)):
                for e in (0, 1, 2):
                    try:
                        d = distance(inst.obj_id, inst.T_m2c, object_cloud(frame.depth, frame.K, mask, 1, erode_px=e))
                    except EstimationError:
                        continue
                    clouds[(src, e)][0] += int((d > outlier_mm).sum())
                    clouds[(src, e)][1] += len(d)
    ious = np.array(ious)
    out = {"instances": len(ious), "mean_mask_iou": float(ious.mean()), "recall_iou50": float((ious >= 0.5).mean()),
           "recall_iou75": float((ious >= 0.75).mean()), "predict_s_per_image": float(np.mean(times)),
           "epochs": state.epoch + state.epoch_images / max(len(dataset.scene_gt(1)), 1), "steps": state.step}
    for (src, e), (n_out, n) in clouds.items():
        out[f"outliers_{src}_masks_erode{e}"] = n_out / max(n, 1)
        out[f"points_{src}_masks_erode{e}"] = n
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_bench_segment"))
    p.add_argument("--budget-min", type=float, default=45.0)
    p.add_argument("--train-frames", type=int, default=240)
    p.add_argument("--test-frames", type=int, default=60)
    p.add_argument("--objects", default="1,5,6,9")
    p.add_argument("--min-size", type=int, default=320)
    p.add_argument("--roi-batch", type=int, default=64)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--lr", type=float, default=6e-4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--score-threshold", type=float, default=0.5)
    p.add_argument("--eval-only", action="store_true", help="evaluate the checkpoint in --work, no training")
    a = p.parse_args()
    if not LMO.is_dir():
        sys.exit(f"needs the LM-O models at {LMO}")
    torch.set_num_threads(a.threads)
    obj_ids = [int(x) for x in a.objects.split(",")]
    root = a.work / "data"
    if not (root / "test" / "000002" / "scene_gt_info.json").exists():
        write_scenes(root, obj_ids, a.train_frames, seed=1, scene_id=1)
        write_scenes(root, obj_ids, a.test_frames, seed=2, scene_id=2)
    dataset = BopDataset(root)
    ckpt = a.work / "ckpt"
    config = MaskRCNNConfig("mobilenet", tuple(obj_ids), min_size=a.min_size, max_size=a.min_size * 4 // 3,
                            roi_batch=a.roi_batch)
    start = time.time()
    resume = (ckpt / "config.json").exists()
    if not a.eval_only:
        train(dataset, ckpt, config, TrainOptions(epochs=100, batch=a.batch, lr=a.lr, time_limit_s=a.budget_min * 60),
              resume=resume, scene_ids=[1])
    wall = time.time() - start
    res = evaluate(dataset, ckpt, 2, a.score_threshold, obj_ids)
    if not a.eval_only:
        res.update({"train_wall_min": wall / 60, "budget_min": a.budget_min, "lr": a.lr, "batch": a.batch})
    res.update({"train_frames": a.train_frames, "test_frames": a.test_frames, "objects": obj_ids,
                "min_size": a.min_size, "roi_batch": a.roi_batch, "threads": a.threads})
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
