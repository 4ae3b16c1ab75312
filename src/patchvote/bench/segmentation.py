"""Stage 2b, segmentation: the Mask R-CNN whose predicted masks the ``lmo-predicted`` run uses, so
the report shows what a user without ground-truth masks gets.

``--segmenter CKPT[,CKPT...]`` takes checkpoints of ``patchvote segment train`` (several: their
ensemble, ``maskrcnn.Segmenter``); ``--segmenter train`` trains
one here (EfficientNet-Lite0-FPN from ImageNet, RGB) on ``SEGMENTER_SCENES`` x 4 random-layout
synthetic frames of the benchmarked objects (``OUT/data/segment-train``, another seed than the test
frames), for ``segmenter_minutes`` of wall time at most (``OUT/segmenter``, resumed when
interrupted, reused once finished). Its masks for a dataset's frames are written once to
``ROOT/predicted_masks-HASH.json`` (HASH: the checkpoints' weights).
"""
from __future__ import annotations

from pathlib import Path

from patchvote.bench.config import BenchConfig, config_hash, say
from patchvote.bop.dataset import BopDataset
from patchvote.errors import ConfigError

__all__ = ["SEGMENTER_SCENES", "SEGMENTER_TRAIN", "ensure_segmenter", "predicted_masks"]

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


def predicted_masks(root: Path, checkpoints: list[Path], flip: bool = True) -> Path:
    """ROOT/predicted_masks-HASH.json, the checkpoints' (fused) detections on every frame of the dataset
    (flip: of the mirror images too; checked against their templates if they have any; written once;
    atomically)."""
    from patchvote.segment.maskrcnn import predict_dataset
    from patchvote.segment.templates import TEMPLATES_FILE
    from patchvote.train.checkpoint import file_sha256

    weights = [file_sha256(Path(c) / "weights.safetensors") for c in checkpoints]
    templates = [file_sha256(Path(c) / TEMPLATES_FILE) if (Path(c) / TEMPLATES_FILE).is_file() else None for c in checkpoints]
    path = root / f"predicted_masks-{config_hash({'weights': weights, 'flip': flip, 'templates': templates})}.json"
    if not path.is_file():
        say(f"segment {root} with {', '.join(map(str, checkpoints))} -> {path}")
        predict_dataset(BopDataset(root), checkpoints, path, flip=flip)
    return path
