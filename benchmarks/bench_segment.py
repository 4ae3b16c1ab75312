"""The segmentation stage end to end: a Mask R-CNN trained on a CPU within a wall-clock budget, then, on held-out frames, mean mask IoU and detection recall (instances with
visib_fract > 0.3), the outliers of the clouds cut from predicted vs GT masks (erosion 0 / 1 / 2 px)
and, given 3DPVNet checkpoints of the objects, ADD(-S)@0.1d of the full pipeline with predicted vs
GT masks on the same targets.

Data: ``patchvote.synth.generate_dataset`` with the LM-O models (../shared/data/lmo): random layouts
of the objects with 3 distractors on a textured table, structured-light depth noise, the LineMOD
camera; training set --train-scenes x 4 images (seed 11; --randomise-appearance: SynthConfig's), held-out set
15 x 4 images (seed 12).
Training stops at --epochs or at the budget (mid-epoch, resumable), whichever comes first; re-running
the command reuses the data and the finished checkpoint (WORK/maskrcnn-NAME, one per --name, so
variants share the data).
Per held-out GT instance: IoU = best mask IoU with a detection of the same object scoring at least
--score-threshold (0 if none); detected = IoU >= 0.5. Outlier: a cloud point > 5 mm from the
GT-posed model surface. 3DPVNet checkpoints: ``patchvote train`` or ``patchvote bench`` output,
e.g. bench_out/checkpoints/<hash>.

    python benchmarks/bench_segment.py [--work DIR] [--checkpoints DIR] [--budget-min 60] [--name NAME]
        [--backbone efficientnet_lite0] [--weights imagenet|coco|none|PATH] [--inputs rgb|rgbd] ...
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import read_results
from patchvote.errors import EstimationError
from patchvote.metrics import evaluate
from patchvote.runner import MethodSpec, estimate_dataset
from patchvote.segment.maskrcnn import MaskRCNNConfig, load_segmenter, predict_dataset
from patchvote.segment.masks import object_cloud
from patchvote.segment.sources import SegmentationFile
from patchvote.segment.training import TrainOptions, train_segmenter
from patchvote.synth.scenes import SynthConfig, generate_dataset
from patchvote.workers import use_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from surface_distance import SurfaceDistance  # noqa: E402

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"
MIN_VISIB = 0.3
OUTLIER_MM = 5.0


def mask_quality(dataset: BopDataset, segm: Path, obj_ids: list[int]) -> dict:
    """Mask IoU and recall of the held-out instances (visib_fract > MIN_VISIB), and the outlier fraction
    of the clouds cut from the matched predicted masks (IoU >= 0.5) and from the GT masks."""
    detections = SegmentationFile(segm)
    distance = SurfaceDistance(dataset, obj_ids)
    ious, objects, false_positives, n_dets = [], [], 0, 0
    clouds = {(src, e): [0, 0] for src in ("pred", "gt") for e in (0, 1, 2)}
    for frame in dataset.frames():
        dets = detections.masks(frame, obj_ids)
        n_dets += len(dets)
        matched = set()
        for inst in frame.instances:
            if inst.obj_id not in obj_ids or inst.info.visib_fract <= MIN_VISIB:
                continue
            best, best_i = 0.0, None
            for i, d in enumerate(dets):
                if d.obj_id == inst.obj_id:
                    iou = np.logical_and(d.mask, inst.mask_visib).sum() / np.logical_or(d.mask, inst.mask_visib).sum()
                    if iou > best:
                        best, best_i = float(iou), i
            ious.append(best)
            objects.append(inst.obj_id)
            if best < 0.5:
                continue
            matched.add(best_i)
            for src, mask in (("pred", dets[best_i].mask), ("gt", inst.mask_visib)):
                for e in (0, 1, 2):
                    try:
                        dist = distance(inst.obj_id, inst.T_m2c, object_cloud(frame.depth, frame.K, mask, 1, erode_px=e))
                    except EstimationError:
                        continue
                    clouds[(src, e)][0] += int((dist > OUTLIER_MM).sum())
                    clouds[(src, e)][1] += len(dist)
        false_positives += sum(1 for i, d in enumerate(dets) if i not in matched and not any(
            inst.obj_id == d.obj_id and np.logical_and(d.mask, inst.mask_visib).sum() > 0.5 * d.mask.sum()
            for inst in frame.instances if inst.mask_visib is not None))
    ious, objects = np.array(ious), np.array(objects)
    out = {"instances": len(ious), "mean_mask_iou": float(ious.mean()), "recall_iou50": float((ious >= 0.5).mean()),
           "recall_iou75": float((ious >= 0.75).mean()), "detections": n_dets,
           "false_detections": false_positives,
           "per_object": {int(o): {"instances": int((objects == o).sum()), "mean_mask_iou": float(ious[objects == o].mean()),
                                   "recall_iou50": float((ious[objects == o] >= 0.5).mean())} for o in np.unique(objects)}}
    for (src, e), (n_out, n) in clouds.items():
        out[f"outliers_{src}_masks_erode{e}"] = n_out / max(n, 1)
    return out


def pose_accuracy(root: Path, checkpoints: Path, segm: Path, obj_ids: list[int], out: Path) -> dict:
    """ADD(-S)@0.1d (per object and mean) of 3DPVNet with GT masks and with the predicted masks, on
    the dataset's BOP19 targets; and the median time per object."""
    dataset = BopDataset(root)
    res = {}
    for name, masks in (("gt", "gt"), ("predicted", str(segm))):
        csv = out / f"3dpvnet-{name}-{segm.stem.replace('_', '-')}_synth-test.csv"
        estimate_dataset(root, MethodSpec("3dpvnet", str(checkpoints), tuple(obj_ids)), masks, csv)
        ev = evaluate(dataset, read_results(csv), metrics=("add",), progress=False)
        res[name] = {"mean": ev["mean"]["add"]["accuracy"], "pooled": ev["all"]["add"]["accuracy"],
                     "per_object": {o: v["add"]["accuracy"] for o, v in ev["objects"].items()}, "targets": ev["all"]["n_gt"]}
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_bench_segment"))
    p.add_argument("--checkpoints", type=Path, help="3DPVNet checkpoints of the objects (adds the ADD(-S) comparison)")
    p.add_argument("--objects", default="1,5,6,8,9,10,11,12")
    p.add_argument("--name", default="default", help="the checkpoint is WORK/maskrcnn-NAME")
    p.add_argument("--backbone", default="efficientnet_lite0")
    p.add_argument("--weights", default="imagenet", help="imagenet | coco | none | a state dict file")
    p.add_argument("--inputs", default="rgb", help="rgb | rgbd")
    p.add_argument("--randomise-appearance", action="store_true",
                   help="train on frames with randomised colours and light (WORK/train-randomised)")
    p.add_argument("--trainable-layers", type=int, default=None,
                   help="backbone stages trained (default: 3 with pretrained weights, all otherwise)")
    p.add_argument("--train-scenes", type=int, default=100)
    p.add_argument("--budget-min", type=float, default=60.0)
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--lr-steps", default="9")
    p.add_argument("--lr", type=float, default=6e-4)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--min-size", type=int, default=400)
    p.add_argument("--roi-batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--score-threshold", type=float, default=0.5)
    a = p.parse_args()
    if not LMO.is_dir():
        sys.exit(f"needs the LM-O models at {LMO}")
    use_threads(a.threads)
    obj_ids = [int(x) for x in a.objects.split(",")]
    a.work.mkdir(parents=True, exist_ok=True)
    train = "train-randomised" if a.randomise_appearance else "train"
    data = {train: (a.train_scenes, 11, a.randomise_appearance), "test": (15, 12, False)}
    for name, (scenes, seed, randomise) in data.items():
        if not (a.work / name).is_dir():
            generate_dataset(LMO / "models", a.work / name, SynthConfig(scenes=scenes, images=4, objects=tuple(obj_ids), seed=seed,
                                                                        randomise_appearance=randomise))
    ckpt = a.work / f"maskrcnn-{a.name}"
    weights = None if a.weights == "none" else a.weights
    layers = a.trainable_layers if a.trainable_layers is not None else (3 if weights and a.inputs == "rgb" else None)
    config = MaskRCNNConfig(a.backbone, tuple(obj_ids), min_size=a.min_size, max_size=a.min_size * 4 // 3, roi_batch=a.roi_batch,
                            frozen_bn=weights is not None, trainable_layers=layers, inputs=a.inputs)
    opt = TrainOptions(epochs=a.epochs, batch=a.batch, lr=a.lr, lr_steps=tuple(int(x) for x in a.lr_steps.split(",") if x),
                       time_limit_s=a.budget_min * 60)
    start = time.time()
    if (ckpt / "bench_done").is_file():  # finished: its epochs or its budget
        state = load_segmenter(ckpt)[2]
    else:
        state = train_segmenter(BopDataset(a.work / train), ckpt, config, opt, weights=weights,
                                resume=(ckpt / "config.json").exists())
        (ckpt / "bench_done").write_text("training finished\n")
    wall = time.time() - start
    test = BopDataset(a.work / "test")
    segm = a.work / f"segm_test-{a.name}.json"
    start = time.time()
    predict_dataset(test, ckpt, segm, a.score_threshold)
    n_images = len(list(test.frames(load_rgb=False, load_masks=False)))
    res = {"train_wall_min_this_run": wall / 60, "epochs": state.epoch + state.epoch_images / (4 * a.train_scenes),
           "steps": state.step, "predict_s_per_image": (time.time() - start) / n_images,
           **mask_quality(test, segm, obj_ids)}
    if a.checkpoints:
        res["add_0.1d"] = pose_accuracy(a.work / "test", a.checkpoints, segm, obj_ids, a.work)
    res["settings"] = {**vars(a), "work": str(a.work), "checkpoints": str(a.checkpoints), "train_images": 4 * a.train_scenes,
                       "test_images": n_images, "network": load_segmenter(ckpt)[1].__dict__ | {"obj_ids": obj_ids}}
    (a.work / f"results-{a.name}.json").write_text(json.dumps(res, indent=2, default=str))
    print(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
