"""Mask R-CNN (light backbone) trained from scratch on CPU within a wall-clock budget, evaluated on
held-out synthetic frames: mean mask IoU and detection recall of the instances with visib_fract > 0.3.

Data: benchmarks/synthetic_scenes.py (LM-O models, ../shared/data/lmo); training scene 1, held-out
scene 2 (other seed). Training runs epoch by epoch (each epoch checkpointed) and stops before an
epoch that would overrun the budget. Definitions, per held-out GT instance (visib_fract > 0.3):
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
from patchvote.segment.maskrcnn import MaskRCNNConfig, load_checkpoint, predict
from patchvote.segment.training import TrainOptions, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic_scenes import LMO, write_scenes  # noqa: E402


def evaluate(dataset: BopDataset, ckpt: Path, scene_id: int, score_threshold: float, min_visib: float = 0.3) -> dict:
    model, config, state, _ = load_checkpoint(ckpt)
    ious, times = [], []
    for frame in dataset.frames([scene_id]):
        t = time.perf_counter()
        dets = predict(model, config, frame.rgb, score_threshold)
        times.append(time.perf_counter() - t)
        for inst in frame.instances:
            if inst.info.visib_fract <= min_visib:
                continue
            best = 0.0
            for obj_id, _, m in dets:
                if obj_id == inst.obj_id:
                    inter = np.logical_and(m, inst.mask_visib).sum()
                    best = max(best, inter / np.logical_or(m, inst.mask_visib).sum())
            ious.append(best)
    ious = np.array(ious)
    return {"instances": len(ious), "mean_mask_iou": float(ious.mean()), "recall_iou50": float((ious >= 0.5).mean()),
            "recall_iou75": float((ious >= 0.75).mean()), "predict_s_per_image": float(np.mean(times)),
            "epochs": state.epoch, "steps": state.step}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_bench_segment"))
    p.add_argument("--budget-min", type=float, default=45.0)
    p.add_argument("--train-frames", type=int, default=240)
    p.add_argument("--test-frames", type=int, default=60)
    p.add_argument("--objects", default="1,5,6,9")
    p.add_argument("--min-size", type=int, default=480)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--score-threshold", type=float, default=0.5)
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
    config = MaskRCNNConfig("mobilenet", tuple(obj_ids), min_size=a.min_size, max_size=a.min_size * 4 // 3)
    budget, start, last = a.budget_min * 60, time.time(), 0.0
    epoch = load_checkpoint(ckpt)[2].epoch if (ckpt / "config.json").exists() else 0
    while time.time() - start + last <= budget:
        t = time.time()
        train(dataset, ckpt, config, TrainOptions(epochs=epoch + 1, batch=a.batch, lr=a.lr), resume=epoch > 0, scene_ids=[1])
        epoch, last = epoch + 1, time.time() - t
        print(f"epoch {epoch}: {last / 60:.1f} min", flush=True)
    wall = time.time() - start
    res = evaluate(dataset, ckpt, 2, a.score_threshold)
    res.update({"train_wall_min": wall / 60, "budget_min": a.budget_min, "train_frames": a.train_frames,
                "test_frames": a.test_frames, "objects": obj_ids, "min_size": a.min_size, "batch": a.batch, "lr": a.lr,
                "threads": a.threads})
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
