"""Stage 2b, segmentation: the Mask R-CNN whose predicted masks the ``lmo-predicted`` run uses, so
the report shows what a user without ground-truth masks gets.

``--segmenter CKPT[,CKPT...]`` takes checkpoints of ``patchvote segment train`` (several: their
ensemble, ``maskrcnn.Segmenter``); ``--segmenter train`` trains
one here (EfficientNet-Lite0-FPN from ImageNet, RGB) on ``SEGMENTER_SCENES`` x 4 random-layout
synthetic frames of the benchmarked objects (``OUT/data/segment-train``, another seed than the test
frames), for ``segmenter_minutes`` of wall time at most (``OUT/segmenter``, resumed when
interrupted, reused once finished). Its masks for a dataset's frames are written once to
``ROOT/predicted_masks-HASH.json`` (HASH: the checkpoints' content, templates included, and the score
threshold).
With ``--real-images``, its detections on real images with ground truth are scored as well
(:func:`real_segmentation`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from patchvote.bench.config import BenchConfig, config_hash, say
from patchvote.bop.dataset import BopDataset
from patchvote.errors import ConfigError

__all__ = ["SEGMENTER_SCENES", "SEGMENTER_TRAIN", "ensure_segmenter", "predicted_masks", "real_segmentation"]

SEGMENTER_SCENES = 200
SEGMENTER_SEED = 11
DONE = "bench_done"  # written when --segmenter train has finished, so a re-run does not train on
# The network and schedule of --segmenter train (docs/DECISIONS.md, "Mask R-CNN from ImageNet weights").
SEGMENTER_TRAIN = dict(min_size=400, max_size=533, roi_batch=64, epochs=8, lr_steps=(6,))


def ensure_segmenter(cfg: BenchConfig, obj_ids: tuple[int, ...], out: Path) -> dict:
    """The checkpoint folders of the bench's segmenter, trained first when ``cfg.segmenter`` is 'train'.
    Returns: what the page says of it (checkpoints, backbone, inputs, obj_ids, steps, ...; per network).
    Raises ConfigError when it does not segment every benchmarked object."""
    from patchvote.segment.maskrcnn import MaskRCNNConfig, Segmenter
    from patchvote.segment.training import TrainOptions, train_segmenter
    from patchvote.synth.scenes import SynthConfig, generate_dataset

    trained_here = cfg.segmenter == "train"
    folder = out / "segmenter"
    if trained_here and not (folder / DONE).is_file():
        data = out / "data" / "segment-train"
        if not data.is_dir():
            generate_dataset(cfg.models, data, SynthConfig(scenes=2 if cfg.tiny else SEGMENTER_SCENES, images=4,
                                                           objects=obj_ids, seed=SEGMENTER_SEED))
        t = SEGMENTER_TRAIN
        config = MaskRCNNConfig("efficientnet_lite0", obj_ids, min_size=t["min_size"], max_size=t["max_size"], frozen_bn=True,
                                trainable_layers=3, roi_batch=t["roi_batch"])
        opts = TrainOptions(epochs=1 if cfg.tiny else t["epochs"], lr_steps=() if cfg.tiny else t["lr_steps"],
                            time_limit_s=60 * cfg.segmenter_minutes)
        resume = (folder / "config.json").exists()
        say(f"segmenter: Mask R-CNN on {data}, at most {cfg.segmenter_minutes:g} min -> {folder}")
        train_segmenter(BopDataset(data), folder, None if resume else config, opts, weights=None if resume else "imagenet",
                        resume=resume)
        (folder / DONE).write_text("training finished: its epochs or its time limit\n")
    segmenter = Segmenter.load([folder] if trained_here else cfg.segmenter.split(","))
    config = segmenter.config
    missing = sorted(set(obj_ids) - set(config.obj_ids))
    if missing:
        raise ConfigError(f"bench: --segmenter {cfg.segmenter} segments objects {list(config.obj_ids)}, not {missing}")
    return {"checkpoints": [str(f) for f in segmenter.folders], "backbone": config.backbone, "inputs": config.inputs,
            "obj_ids": list(config.obj_ids), "steps": [s.step for s in segmenter.states],
            "images_seen": [s.step * s.batch for s in segmenter.states], "trained_here": trained_here,
            "appearance": segmenter.templates is not None}


def predicted_masks(root: Path, checkpoints: list[Path], folder: Path | None = None,
                    score_threshold: float | None = None) -> Path:
    """FOLDER/predicted_masks-HASH.json (FOLDER: ROOT), the checkpoints' detections on every frame of the
    dataset ROOT, of the mirror images too, fused, checked against their templates if they have any,
    scoring at least ``score_threshold`` (None: ``maskrcnn.SCORE_THRESHOLD``); written once, atomically."""
    from patchvote.runner import content_fingerprint
    from patchvote.segment.maskrcnn import SCORE_THRESHOLD, predict_dataset

    threshold = SCORE_THRESHOLD if score_threshold is None else score_threshold
    key = {"checkpoints": content_fingerprint(checkpoints), "score_threshold": threshold}
    path = (folder or root) / f"predicted_masks-{config_hash(key)}.json"
    if not path.is_file():
        say(f"segment {root} with {', '.join(map(str, checkpoints))} -> {path}")
        path.parent.mkdir(parents=True, exist_ok=True)
        predict_dataset(BopDataset(root), checkpoints, path, score_threshold=threshold)
    return path


def real_segmentation(real: Path, models: Path, checkpoints: list[Path], obj_ids: list[int], out: Path) -> dict:
    """The segmenter on REAL, a BOP dataset of real RGB images with ground truth: its detections at every
    score (OUT/real/predicted_masks-HASH.json, written once) scored by
    ``segment.evaluation.evaluate_segmentations`` (MODELS: the objects' models; obj_ids: the objects
    scored, those the segmenter knows). Returns {"dataset", "images",
    "seconds_per_image" (median of the images' prediction times), "detections" (the file), "report"
    (objects keyed by str(obj_id))}."""
    from patchvote.segment.coco import read_segmentations
    from patchvote.segment.evaluation import evaluate_segmentations

    path = predicted_masks(real, checkpoints, folder=out / "real", score_threshold=0.0)
    segs = read_segmentations(path)
    report = evaluate_segmentations(BopDataset(real, models_dir=str(Path(models).resolve())), segs, source=path,
                                    objects=set(obj_ids))
    times = {(s.scene_id, s.image_id): s.time for s in segs if s.time >= 0}
    return {"dataset": str(real), "images": report["settings"]["images"], "detections": str(path),
            "seconds_per_image": float(np.median(list(times.values()))) if times else None,
            "report": {**report, "objects": {str(o): r for o, r in report["objects"].items()}}}
