"""The command line: ``patchvote SUBCOMMAND`` (also ``python -m patchvote``). Thin: it parses, calls the
library and prints. Errors of the PatchvoteError family are printed without a traceback (exit 2)."""
from __future__ import annotations

import argparse
import sys

from patchvote import __version__
from patchvote.errors import PatchvoteError


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None


# Each command: a function adding its parser to ``sub``; its ``run`` imports what it needs lazily.
COMMANDS: list = []


def command(fn):
    COMMANDS.append(fn)
    return fn


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="patchvote", description="6D pose estimation by patch-level 3D Hough voting (3DPVNet).")
    parser.add_argument("--version", action="version", version=f"patchvote {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except PatchvoteError as e:
        print(f"patchvote {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"patchvote {args.command}: interrupted", file=sys.stderr)
        return 130


@command
def _segment(sub) -> None:
    p = sub.add_parser("segment", help="Mask R-CNN segmentation: train on a BOP dataset, predict masks")
    seg = p.add_subparsers(dest="segment_command", required=True, metavar="ACTION")
    t = seg.add_parser("train", help="train (or fine-tune, or resume) Mask R-CNN on a dataset's RGB frames")
    t.add_argument("--dataset", required=True, help="BOP dataset folder")
    t.add_argument("--out", required=True, help="checkpoint folder (weights.safetensors + config.json)")
    t.add_argument("--split", default="test", help="split folder to train on (default: test)")
    t.add_argument("--scenes", type=_int_list, help="comma-separated scene ids (default: all)")
    t.add_argument("--backbone", choices=["mobilenet", "resnet50"], default="mobilenet",
                   help="mobilenet: MobileNetV3-Large-FPN (CPU); resnet50: ResNet-50-FPN (the paper's)")
    t.add_argument("--epochs", type=int, default=10, help="total epochs (a resumed run continues up to this)")
    t.add_argument("--batch", type=int, default=2, help="images per step")
    t.add_argument("--lr", type=float, default=3e-4, help="AdamW learning rate")
    t.add_argument("--min-size", type=int, default=480, help="short image side the network sees, px")
    t.add_argument("--max-size", type=int, default=None, help="long-side cap, px (default 4/3 of --min-size)")
    t.add_argument("--weights", help="torchvision-compatible Mask R-CNN state dict (.pth/.safetensors) to fine-tune from")
    t.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(run=_segment_train)
    q = seg.add_parser("predict", help="segment a dataset's frames, writing a BOP/COCO segmentation JSON")
    q.add_argument("--dataset", required=True, help="BOP dataset folder")
    q.add_argument("--checkpoint", required=True, help="checkpoint folder of `segment train`")
    q.add_argument("--out", required=True, help="results file to write (JSON)")
    q.add_argument("--split", default="test")
    q.add_argument("--scenes", type=_int_list, help="comma-separated scene ids (default: all)")
    q.add_argument("--score-threshold", type=float, default=0.5, help="drop detections scoring below (default 0.5)")
    q.set_defaults(run=_segment_predict)


def _segment_train(args) -> int:
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import ConfigError
    from patchvote.segment.maskrcnn import MaskRCNNConfig
    from patchvote.segment.training import TrainOptions, train

    dataset = BopDataset(args.dataset, args.split)
    config = None
    if not args.resume:
        obj_ids = tuple(sorted(dataset.models_info))
        if not obj_ids:
            raise ConfigError(f"{dataset.models_dir / 'models_info.json'}: no objects")
        config = MaskRCNNConfig(args.backbone, obj_ids, args.min_size, args.max_size or args.min_size * 4 // 3,
                                frozen_bn=bool(args.weights), trainable_layers=3 if args.weights else None)
    state = train(dataset, args.out, config, TrainOptions(epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed),
                  weights=args.weights, resume=args.resume, scene_ids=args.scenes)
    print(f"checkpoint {args.out}: {state.epoch} epochs, {state.step} steps")
    return 0


def _segment_predict(args) -> int:
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import ConfigError
    from patchvote.segment.maskrcnn import predict_dataset

    if not 0 <= args.score_threshold <= 1:
        raise ConfigError(f"--score-threshold: expected a value in [0, 1], got {args.score_threshold}")
    n = predict_dataset(BopDataset(args.dataset, args.split), args.checkpoint, args.out, args.score_threshold, args.scenes)
    print(f"{args.out}: {n} detections")
    return 0
