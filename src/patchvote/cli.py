"""The command line: ``patchvote SUBCOMMAND`` (also ``python -m patchvote``). Thin: it parses, calls the
library and prints. Errors of the PatchvoteError family, and the system's (OSError: permissions, a
full disk), are printed without a traceback (exit 2). SIGTERM stops a command as Ctrl-C does (exit
130): its worker processes are stopped with it, and what it wrote is whole, so it resumes."""
from __future__ import annotations

import argparse
import signal
import sys

from patchvote import __version__
from patchvote.errors import PatchvoteError
from patchvote.methods import METHODS


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None


def _set_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="change one of the method's settings, e.g. search.enabled=false or cluster.K=32 "
                        "(repeatable; the sections: docs/ARCHITECTURE.md)")


def _plane_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("plane masks (--masks plane, none)",
                             "Class-agnostic masks: the dominant support plane (Open3D RANSAC) and the connected "
                             "components standing on it (Euclidean clustering in 3D). Lengths in units of d, the "
                             "diameter of the (smallest) object asked for. --masks none: the whole scene less the "
                             "plane (d: the largest object's diameter).")
    g.add_argument("--plane-distance", type=float, help="RANSAC inlier distance to the plane, x d (default 0.04)")
    g.add_argument("--plane-min-height", type=float, help="lowest foreground point above the plane, x d (default 0.06)")
    g.add_argument("--plane-max-height", type=float, help="highest foreground point above the plane, x d (default 2.5)")
    g.add_argument("--plane-cluster-tol", type=float,
                   help="clustering distance: points closer are one component, x d (default 0.06; at least 3 px)")
    g.add_argument("--plane-min-pixels", type=int, help="smallest component kept, px (default 150)")
    g.add_argument("--plane-wall-extent", type=float,
                   help="planes among the foreground whose connected part is wider are walls (a bin's) and left "
                        "out, x d (default 1.5)")
    g.add_argument("--plane-targets", choices=["auto", "whole", "components"], default="auto",
                   help="whole: the whole foreground is one target per object (a one-part bin); components: each "
                        "component is a target, tried against every object; auto (default): whole for one object, "
                        "components for several")


def _masks_spec(args) -> str:
    """The ``--masks`` value, with the plane options for 'plane' and 'none' ('plane:...', 'none:...')."""
    from patchvote.errors import ConfigError

    if args.masks not in ("plane", "none"):
        return args.masks
    if args.masks == "none" and args.plane_targets != "auto":
        raise ConfigError("--plane-targets: an option of --masks plane; --masks none searches the whole scene")
    names = {"plane_distance": "plane_distance", "plane_min_height": "min_height", "plane_max_height": "max_height",
             "plane_cluster_tol": "cluster_tolerance", "plane_min_pixels": "min_pixels",
             "plane_wall_extent": "wall_extent"}
    items = [f"{field}={getattr(args, arg)}" for arg, field in names.items() if getattr(args, arg) is not None]
    items += [] if args.plane_targets == "auto" else [f"whole={int(args.plane_targets == 'whole')}"]
    return args.masks + (":" + ",".join(items) if items else "")


def _min_score_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--min-score", type=float, default=0.0,
                   help="leave out poses scoring less (fewer poses rather than wrong ones; the object's skip says "
                        "so); default 0: every pose, as BOP's evaluation expects")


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
    args.argv = list(sys.argv[1:] if argv is None else argv)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return int(args.run(args) or 0)
    except PatchvoteError as e:
        print(f"patchvote {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a read-only or full disk, a folder where a file should be, ...
        where = e.filename or getattr(args, "out", None)  # a failed write names no file: the output's
        where = f"{where}: " if where else ""
        print(f"patchvote {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"patchvote {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _lock(args, output: str):
    """The exclusive lock of a command's output (``patchvote.lock``), recording its command line."""
    import shlex

    from patchvote.lock import output_lock

    return output_lock(output, " ".join(shlex.quote(a) for a in ["patchvote", *args.argv]))


# ------------------------------------------------------------------------------------------------ train
@command
def _train(sub) -> None:
    p = sub.add_parser("train", help="train 3DPVNet for one object, or a catalogue, from the CAD models",
                       description="Train 3DPVNet from a BOP models folder (models_info.json + obj_XXXXXX.ply). "
                                   "Writes CKPTS/obj_XXXXXX/{weights.safetensors, config.json, model.ply, metrics.jsonl} "
                                   "for each object.")
    p.add_argument("--models", required=True, help="BOP models folder")
    p.add_argument("--obj-id", required=True, help="an object id, several (1,5,6) or 'all' (every model of the folder)")
    p.add_argument("--out", required=True, help="checkpoints root folder")
    p.add_argument("--preset", choices=["fast", "paper"], default="fast")
    p.add_argument("--epochs", type=int, help="training epochs (the preset's learning-rate steps move in proportion)")
    p.add_argument("--minutes", type=float, help="wall-clock budget per object: the schedule is scaled to the epochs "
                                                 "that fit, measured on the first epoch")
    p.add_argument("--views", type=int, help="rendered training views (data.views)")
    p.add_argument("--source", choices=["views", "model", "both"], help="training patches (data.source)")
    p.add_argument("--fusion", choices=["wnff", "concat", "none"])
    p.add_argument("--neighbours", type=int, help="k (paper: 8)")
    p.add_argument("--rotation", choices=["rot6d", "axis-angle"])
    p.add_argument("--hypotheses", type=int, help="poses each patch votes for, M (paper: 1)")
    p.add_argument("--seed", type=int)
    p.add_argument("--workers", type=int, default=1, help="objects trained at once, one process and one thread each")
    p.add_argument("--ray-address", help="train the objects as tasks of a Ray cluster ('local' starts one here)")
    p.add_argument("--resume", action="store_true", help="continue interrupted objects; complete ones are kept")
    p.add_argument("--model-scale", type=float, default=1.0,
                   help="factor from the models' units to mm, applied to the meshes and models_info.json and recorded "
                        "in the checkpoint (e.g. 1000 for models in metres; default 1: models in mm)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_train)


def _run_train(args) -> int:
    from pathlib import Path

    from patchvote.bop.io import load_models_info
    from patchvote.config import Config
    from patchvote.errors import ConfigError
    from patchvote.train.catalog import train_objects

    models = Path(args.models)
    if not args.model_scale > 0:
        raise ConfigError(f"--model-scale: expected a positive factor to mm, got {args.model_scale:g}")
    infos = load_models_info(models / "models_info.json", args.model_scale)
    if args.obj_id.strip() == "all":
        obj_ids = sorted(o for o in infos if (models / f"obj_{o:06d}.ply").is_file())
    else:
        try:
            obj_ids = _int_list(args.obj_id)
        except argparse.ArgumentTypeError as e:
            raise ConfigError(f"--obj-id: {e}; or 'all'") from None
    unknown = [o for o in obj_ids if o not in infos]
    if not obj_ids or unknown:
        raise ConfigError(f"--obj-id {args.obj_id}: not in {models / 'models_info.json'} (known: {sorted(infos)})")
    if args.workers < 1:
        raise ConfigError(f"--workers: expected at least 1, got {args.workers}")
    pick = lambda **kw: {k: v for k, v in kw.items() if v is not None}
    cfg = Config.preset(args.preset).replace(
        train=pick(seed=args.seed), data=pick(views=args.views, source=args.source),
        net=pick(fusion=args.fusion, rotation=args.rotation, hypotheses=args.hypotheses), patch=pick(neighbours=args.neighbours))
    if args.epochs is not None:
        cfg = cfg.with_epochs(args.epochs)
    with _lock(args, args.out):
        runs = train_objects(models, infos, obj_ids, args.out, cfg, workers=args.workers, ray_address=args.ray_address,
                             resume=args.resume, minutes=args.minutes, progress=not args.quiet,
                             model_scale=args.model_scale)
    for r in runs:
        v = r.metrics.get("val_views") or r.metrics.get("val_model")
        if r.error:
            print(f"obj {r.obj_id}: failed: {r.error}", file=sys.stderr)
        elif v:
            print(f"obj {r.obj_id}: {r.epochs} epochs in {r.seconds:.0f} s -> {r.folder}; validation votes: "
                  f"median {v['rot_median_deg']:.1f} deg / {v['trans_median_mm']:.1f} mm, "
                  f"{100 * v['within_15deg_0.1d']:.0f}% within 15 deg & 0.1 d")
        else:
            print(f"obj {r.obj_id}: complete already -> {r.folder}")
    return 2 if any(r.error for r in runs) else 0


@command
def _add_objectness(sub) -> None:
    p = sub.add_parser("objectness", help="train each checkpoint's objectness head (whole scenes: --masks none)",
                       description="Train a small head on each trained network's patch features that tells the "
                                   "object's patches from clutter's, on rendered scenes of the object among random "
                                   "shapes before a plane; the network stays as it is. Writes "
                                   "CKPTS/obj_XXXXXX/objectness.safetensors; estimation then weights each patch's votes "
                                   "by it (votes.objectness).")
    p.add_argument("--checkpoints", required=True, help="checkpoints root folder (obj_XXXXXX/ from patchvote train)")
    p.add_argument("--obj-id", type=_int_list, help="object ids (default: every checkpoint of the folder)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--scenes", type=int, help="rendered scenes per object (default 1000: the same head on any "
                                                   "machine)")
    budget.add_argument("--minutes", type=float, help="a wall-clock budget per object instead (the scenes it fits)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_objectness)


def _run_objectness(args) -> int:
    from pathlib import Path

    from patchvote.errors import CheckpointError
    from patchvote.objectness import train_objectness
    from patchvote.train.checkpoint import checkpoint_dir

    root = Path(args.checkpoints)
    if args.obj_id:
        folders = [checkpoint_dir(root, o) for o in args.obj_id]
    else:
        folders = sorted(p for p in root.glob("obj_*") if (p / "config.json").is_file()) if root.is_dir() else []
        if not folders:
            raise CheckpointError(f"{root}: no checkpoint folders obj_XXXXXX/ with a config.json")
    with _lock(args, root):
        for folder in folders:
            r = train_objectness(folder, args.scenes, args.minutes, args.seed, progress=not args.quiet)
            print(f"{folder}: objectness head, {r['steps']} scenes in {r['seconds']:.0f} s; AUROC on held-out "
                  f"scenes {r['auroc']:.3f}")
    return 0


def _synth_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--models", required=True, help="BOP models folder (obj_XXXXXX.ply, models_info.json)")
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes (default 1)")
    p.add_argument("--images", type=int, default=4, help="images per scene (default 4)")
    p.add_argument("--objects", type=_int_list, default=None, help="obj ids to place, e.g. 1,5,6 (default: all)")
    p.add_argument("--instances", type=int, default=1, help="copies of each object per scene (default 1)")
    p.add_argument("--distractors", type=int, default=3, help="random boxes/cylinders per scene (default 3)")
    p.add_argument("--noise", default="structured-light", choices=["none", "structured-light", "structured-light-noisy"], help="depth noise model")
    p.add_argument("--randomise-appearance", action="store_true",
                   help="a colour cast per instance, a coloured light, a wider ambient range (for training a segmenter)")
    p.add_argument("--clutter", default="plain", choices=["plain", "desk"],
                   help="'desk': papers on the table, a busy room behind it, patterned distractors of eight kinds "
                        "(for training a segmenter for real images; default 'plain')")
    p.add_argument("--lighting", default="lambert", choices=["lambert", "shadows"],
                   help="'shadows': a lamp above the table casting soft shadows, and specular highlights "
                        "(default 'lambert': a distant light, no shadows)")
    p.add_argument("--elevation", type=float, nargs=2, default=(30.0, 85.0), metavar=("MIN", "MAX"),
                   help="camera elevation above the table, degrees, drawn uniformly (random layout; default 30 85)")
    p.add_argument("--packing", type=float, default=None,
                   help="drop the objects first, closer together the smaller it is (the square they stand in "
                        "over their footprints' size; 0.6: as LM-O's crowded board), then the distractors around "
                        "them (default: all dropped together, with room between them)")
    p.add_argument("--upright", type=float, default=0.0,
                   help="share of the objects standing as their model frame has them, z up, instead of in a "
                        "stable pose (LineMOD's models stand so; default 0)")
    p.add_argument("--layout", nargs="+", default=["random"], metavar=("random|lmo-gt", "FILE"),
                   help="'random', or 'lmo-gt FILE' to take the poses of a BOP scene_gt.json")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default=None, help="BOP camera.json (default: the LineMOD camera)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")


def _run_synth(args) -> int:
    from patchvote.errors import ConfigError
    from patchvote.synth.scenes import SynthConfig, generate_dataset

    layout, *rest = args.layout
    if layout not in ("random", "lmo-gt") or (layout == "random" and rest) or (layout == "lmo-gt" and len(rest) != 1):
        raise ConfigError(f"synth: --layout expects 'random' or 'lmo-gt FILE', got {' '.join(args.layout)!r}")
    cfg = SynthConfig(scenes=args.scenes, images=args.images, objects=tuple(args.objects) if args.objects else None,
                      instances=args.instances, distractors=args.distractors, noise=args.noise, layout=layout,
                      randomise_appearance=args.randomise_appearance, clutter=args.clutter, lighting=args.lighting,
                      elevation_deg=tuple(args.elevation), packing=args.packing, upright=args.upright,
                      layout_file=rest[0] if rest else None, camera=args.camera, seed=args.seed, overwrite=args.overwrite)
    print(generate_dataset(args.models, args.out, cfg))
    return 0


@command
def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="write a synthetic BOP dataset (RGB-D, masks, GT) from CAD models")
    _synth_args(p)
    p.set_defaults(run=_run_synth)


def _run_demo_objects(args) -> int:
    from patchvote.synth.objects import write_demo_models

    print(write_demo_models(args.out))
    return 0


@command
def _add_demo_objects(sub) -> None:
    p = sub.add_parser("demo-objects", help="write the project's procedural demo parts as BOP models")
    p.add_argument("--out", required=True, help="models folder to write")
    p.set_defaults(run=_run_demo_objects)


def _run_demo(args) -> int:
    from patchvote.demo import run_demo

    print(run_demo(args.out))
    return 0


@command
def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the demo end to end (no external data needed)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.set_defaults(run=_run_demo)


@command
def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score a results CSV: ADD(-S), F1, BOP19 AR (VSD, MSSD, MSPD)",
                       description="Score pose estimates (a BOP results CSV) against a BOP dataset's ground truth. "
                                   "Prints a table per object and writes every number to a JSON file.")
    p.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models[_eval]/, SPLIT/)")
    p.add_argument("--results", required=True, help="results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--split", default=None, help="dataset split (default: from the CSV name METHOD_DATASET-SPLIT.csv, else 'test')")
    p.add_argument("--out", default=None, help="JSON output (default: NAME_eval.json beside the CSV)")
    p.add_argument("--metrics", default="add,f1,bop", help="comma-separated subset of add,f1,bop (default: all)")
    p.add_argument("--models", default=None, help="models folder in the dataset (default: models_eval if present, else models)")
    p.set_defaults(run=_run_evaluate)


def _run_evaluate(args) -> int:
    from pathlib import Path

    from patchvote import metrics
    from patchvote.bop.dataset import BopDataset
    from patchvote.bop.io import save_json
    from patchvote.bop.results import parse_result_name, read_results
    from patchvote.errors import ConfigError

    results = Path(args.results)
    chosen = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    if not chosen or set(chosen) - set(metrics.METRICS):
        raise ConfigError(f"--metrics: expected a comma-separated subset of {','.join(metrics.METRICS)}, got '{args.metrics}'")
    split = args.split
    if split is None:
        try:
            split = parse_result_name(results)["split"]
        except PatchvoteError:
            split = "test"
    rows = read_results(results, check_name=False)
    result = metrics.evaluate(BopDataset(args.dataset, split), rows, chosen, models_dir=args.models, results_path=results)
    out = Path(args.out) if args.out else results.with_name(f"{results.stem}_eval.json")
    save_json(out, result)
    print(metrics.format_table(result))
    print(f"wrote {out}")


@command
def _segment(sub) -> None:
    p = sub.add_parser("segment", help="Mask R-CNN segmentation: train on a BOP dataset, predict masks")
    seg = p.add_subparsers(dest="segment_command", required=True, metavar="ACTION")
    t = seg.add_parser("train", help="train (or fine-tune, or resume) Mask R-CNN on a dataset's RGB frames")
    t.add_argument("--dataset", required=True, help="BOP dataset folder")
    t.add_argument("--out", required=True, help="checkpoint folder (weights.safetensors + config.json)")
    t.add_argument("--split", default="test", help="split folder to train on (default: test)")
    t.add_argument("--scenes", type=_int_list, help="comma-separated scene ids (default: all)")
    t.add_argument("--backbone", choices=["efficientnet_lite0", "efficientnet_lite2", "mobilenet", "resnet50"],
                   default="efficientnet_lite0",
                   help="efficientnet_lite0: EfficientNet-Lite0-FPN with ImageNet weights (CPU, the default); "
                        "efficientnet_lite2: the larger Lite2, also from ImageNet; "
                        "mobilenet: MobileNetV3-Large-FPN; resnet50: ResNet-50-FPN (the paper's)")
    t.add_argument("--inputs", choices=["rgb", "rgbd"], default="rgb",
                   help="rgbd: a depth channel beside RGB into the first convolution (efficientnet_lite*)")
    t.add_argument("--epochs", type=int, default=12, help="total epochs (a resumed run continues up to this)")
    t.add_argument("--minutes", type=float, help="stop after this many minutes, with a resumable checkpoint; the rate "
                                                  "is divided by 10 at 3/4 of them (if no --lr-steps epoch came first)")
    t.add_argument("--camera-effects", action="store_true",
                   help="augment with white balance, tone curve, blur/sharpening, noise and JPEG (real-camera looks)")
    t.add_argument("--batch", type=int, default=2, help="images per step")
    t.add_argument("--lr", type=float, default=6e-4, help="AdamW learning rate")
    t.add_argument("--lr-steps", type=_int_list, default=None,
                   help="comma-separated epochs from which the rate is divided by 10 (default: at 3/4 of --epochs)")
    t.add_argument("--min-size", type=int, default=480, help="short image side the network sees, px")
    t.add_argument("--max-size", type=int, default=None, help="long-side cap, px (default 4/3 of --min-size)")
    t.add_argument("--weights", help="what to start from: imagenet (efficientnet_lite*'s default, installed with "
                                     "patchvote), coco (resnet50: torchvision's COCO Mask R-CNN, from its cache or a "
                                     "download), none (from scratch; the other backbones' default), or a "
                                     "torchvision-compatible Mask R-CNN state dict (.pth/.safetensors)")
    t.add_argument("--resume", action="store_true",
                   help="continue the checkpoint in --out (mid-epoch if it was stopped; its network settings are kept)")
    t.add_argument("--average", type=float, default=0.0,
                   help="predict with an exponential moving average of the weights, of this decay per step "
                        "(e.g. 0.995; default 0: the last weights)")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(run=_segment_train)
    q = seg.add_parser("predict", help="segment a dataset's frames, writing a BOP/COCO segmentation JSON")
    q.add_argument("--dataset", required=True, help="BOP dataset folder")
    q.add_argument("--checkpoint", required=True, nargs="+",
                   help="checkpoint folder of `segment train`; several: their ensemble, the detections fused")
    q.add_argument("--out", required=True, help="results file to write (JSON)")
    q.add_argument("--split", default="test")
    q.add_argument("--scenes", type=_int_list, help="comma-separated scene ids (default: all)")
    q.add_argument("--score-threshold", type=float, help="drop detections scoring below (default 0.3, "
                                                         "maskrcnn.SCORE_THRESHOLD)")
    q.add_argument("--no-flip", action="store_true", help="segment the image alone, not its mirror image too (half "
                                                          "the time, poorer masks)")
    q.add_argument("--no-appearance", action="store_true",
                   help="keep the networks' scores, unchecked against the templates of the renders")
    q.set_defaults(run=_segment_predict)
    m = seg.add_parser("templates", help="the appearance check's templates of a checkpoint: masked crops of its "
                                         "training renders' objects (segment train makes them; this rebuilds them)")
    m.add_argument("--checkpoint", required=True, help="checkpoint folder of `segment train`")
    m.add_argument("--dataset", required=True, help="the BOP dataset it was trained on (its renders)")
    m.add_argument("--split", default="test")
    m.add_argument("--scenes", type=_int_list, help="comma-separated scene ids (default: all)")
    m.set_defaults(run=_segment_templates)
    e = seg.add_parser("evaluate", help="score a BOP/COCO segmentation JSON against a dataset's ground truth: "
                                        "AP50, AP 0.50:0.95, top-1 recall, mask IoU per object")
    e.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, scene_gt.json, scene_gt_info.json)")
    e.add_argument("--detections", required=True, help="results file of `segment predict` (BOP/COCO segmentation JSON)")
    e.add_argument("--models", help="BOP models folder for the rendered GT masks (default: DATASET/models)")
    e.add_argument("--split", default="test")
    e.add_argument("--min-visib", type=float, default=0.1, help="ground truths less visible are ignore regions (default 0.1)")
    e.add_argument("--images", help="FIRST-LAST: score only the images whose im_id lies in this range (default: all)")
    e.add_argument("--objects", type=_int_list, help="score only these objects, e.g. those the segmenter knows (default: every model)")
    e.add_argument("--out", help="report JSON to write")
    e.add_argument("--plot", help="PNG of precision and recall against the score threshold")
    e.set_defaults(run=_segment_evaluate)


def _segment_train(args) -> int:
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import ConfigError
    from patchvote.segment.maskrcnn import MaskRCNNConfig
    from patchvote.segment.training import TrainOptions, train_segmenter

    dataset = BopDataset(args.dataset, args.split)
    config = None
    weights = args.weights or ("imagenet" if args.backbone.startswith("efficientnet_lite") else "none")
    weights = None if weights == "none" or args.resume else weights
    if not args.resume:
        obj_ids = tuple(sorted(dataset.models_info))
        if not obj_ids:
            raise ConfigError(f"{dataset.models_dir / 'models_info.json'}: no objects")
        config = MaskRCNNConfig(args.backbone, obj_ids, args.min_size, args.max_size or args.min_size * 4 // 3,
                                frozen_bn=weights is not None, inputs=args.inputs,
                                trainable_layers=3 if weights is not None and args.inputs == "rgb" else None)
    lr_steps = None if args.lr_steps is None else tuple(args.lr_steps)
    if args.minutes is not None and args.minutes <= 0:
        raise ConfigError(f"--minutes: expected a positive number, got {args.minutes}")
    opts = TrainOptions(epochs=args.epochs, batch=args.batch, lr=args.lr, lr_steps=lr_steps, seed=args.seed,
                        average=args.average, camera_effects=args.camera_effects,
                        time_limit_s=None if args.minutes is None else 60 * args.minutes)
    with _lock(args, args.out):
        state = train_segmenter(dataset, args.out, config, opts, weights=weights, resume=args.resume,
                                scene_ids=args.scenes)
    print(f"checkpoint {args.out}: {state.epoch} epochs, {state.step} steps")
    return 0


def _segment_predict(args) -> int:
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import ConfigError
    from patchvote.segment.maskrcnn import SCORE_THRESHOLD, predict_dataset

    threshold = SCORE_THRESHOLD if args.score_threshold is None else args.score_threshold
    if not 0 <= threshold <= 1:
        raise ConfigError(f"--score-threshold: expected a value in [0, 1], got {threshold}")
    n = predict_dataset(BopDataset(args.dataset, args.split), args.checkpoint, args.out, threshold, args.scenes,
                        flip=not args.no_flip, appearance=not args.no_appearance)
    print(f"{args.out}: {n} detections")
    return 0


def _segment_templates(args) -> int:
    from pathlib import Path

    from patchvote.bop.dataset import BopDataset
    from patchvote.segment.maskrcnn import load_segmenter
    from patchvote.segment.templates import TEMPLATES_FILE, build_templates

    config = load_segmenter(args.checkpoint)[1]
    with _lock(args, args.checkpoint):
        templates = build_templates(BopDataset(args.dataset, args.split), config.obj_ids, args.scenes)
        templates.save(args.checkpoint)
    print(f"{Path(args.checkpoint) / TEMPLATES_FILE}: {len(templates.obj_ids)} templates of objects {list(config.obj_ids)}")
    return 0


def _segment_evaluate(args) -> int:
    from pathlib import Path

    from patchvote.bop import io
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import ConfigError
    from patchvote.segment import evaluation
    from patchvote.segment.coco import read_segmentations

    if not 0 <= args.min_visib <= 1:
        raise ConfigError(f"--min-visib: expected a value in [0, 1], got {args.min_visib}")
    images = None
    if args.images is not None:
        first, _, last = args.images.partition("-")
        if not (first.isdigit() and last.isdigit() and int(first) <= int(last)):
            raise ConfigError(f"--images: expected FIRST-LAST, two image ids (e.g. 0-539), got {args.images!r}")
        images = (int(first), int(last))
    dataset = BopDataset(args.dataset, args.split, **({"models_dir": str(Path(args.models).resolve())} if args.models else {}))
    report = evaluation.evaluate_segmentations(dataset, read_segmentations(args.detections), args.min_visib,
                                               source=args.detections, images=images,
                                               objects=set(args.objects) if args.objects else None)
    print(evaluation.format_table(report))
    if args.out:
        io.save_json(args.out, {**report, "objects": {str(o): r for o, r in report["objects"].items()}})
        print(f"wrote {args.out}")
    if args.plot:
        evaluation.plot_threshold_curve(report, args.plot)
        print(f"wrote {args.plot}")
    return 0


# --------------------------------------------------------------------------------------------- estimate
@command
def _add_estimate(sub) -> None:
    p = sub.add_parser("estimate", help="estimate poses over a BOP dataset into a BOP results CSV",
                       description="Estimate the 6D poses of a BOP dataset's targets. Appends image by image to "
                                   "RESULTS.csv (METHOD_DATASET-SPLIT.csv); a re-run skips the images already done.")
    p.add_argument("--dataset", required=True, help="BOP dataset folder")
    p.add_argument("--checkpoints", help="3DPVNet checkpoints folder (obj_XXXXXX/ subfolders); for --method 3dpvnet(-classic)")
    p.add_argument("--method", choices=METHODS,
                   default="3dpvnet", help="ppf-backend, fpfh-backend: the baseline's hypotheses through 3DPVNet's "
                                           "back-end; 3dpvnet-classic: 3DPVNet without it (the paper's ICP of its "
                                           "clusters, the classic PPF's form)")
    p.add_argument("--out", required=True, help="results CSV, named METHOD_DATASET-SPLIT.csv")
    _set_arg(p)
    p.add_argument("--masks", default="gt", help="'gt' (mask_visib), a BOP/COCO segmentation JSON, "
                                                 "maskrcnn:CKPT[,CKPT...][,flip=0][,appearance=0] (several: their ensemble; "
                                                 "flip=0: the image alone, not its mirror image too; appearance=0: "
                                                 "detections not checked against the renders), "
                                                 "'plane' (what stands on the support plane; options below) or "
                                                 "'none' (each object searched for in the whole scene)")
    _min_score_arg(p)
    p.add_argument("--targets", help="BOP test targets JSON (default: the dataset's test_targets_bop19.json)")
    p.add_argument("--instances", type=int, help="look for this many instances of each object (--objects, default all) "
                                                 "in every image, instead of targets (datasets without targets or GT)")
    p.add_argument("--split", default="test")
    p.add_argument("--objects", type=_int_list, help="restrict to these object ids")
    p.add_argument("--workers", type=int, default=1, help="parallel processes on this machine")
    p.add_argument("--ray-address", help="run on a Ray cluster at this address ('local' starts one here)")
    p.add_argument("--quiet", action="store_true")
    _plane_args(p)
    p.set_defaults(run=_run_estimate)


def _run_estimate(args) -> int:
    from pathlib import Path

    from patchvote.errors import ConfigError
    from patchvote.methods import uses_checkpoints
    from patchvote.runner import MethodSpec, estimate_dataset

    if uses_checkpoints(args.method):
        if not args.checkpoints:
            raise ConfigError(f"--checkpoints is required for --method {args.method}")
        source = args.checkpoints
    else:
        source = str(Path(args.dataset) / "models")
    if args.workers < 1:
        raise ConfigError(f"--workers: expected at least 1, got {args.workers}")
    spec = MethodSpec(args.method, source, tuple(args.objects) if args.objects else None, tuple(args.set))
    masks = _masks_spec(args)
    with _lock(args, args.out):
        s = estimate_dataset(args.dataset, spec, masks, args.out, args.split, args.targets, args.workers,
                             args.ray_address, progress=not args.quiet, instances=args.instances,
                             min_score=args.min_score)
    print(f"{args.out}: {s.images - len(s.failed)} images estimated ({s.skipped_images} already done), {s.estimates} "
          f"poses, {len(s.skips)} targets without a pose, {s.seconds:.1f} s")
    reasons: dict[str, int] = {}
    for _, _, sk in s.skips:
        reasons[sk.reason] = reasons.get(sk.reason, 0) + 1
    for reason, n in sorted(reasons.items(), key=lambda x: -x[1])[:5]:
        print(f"  {n} x {reason}")
    if s.failed:
        print(f"patchvote estimate: error: {len(s.failed)} images not estimated (their input could not be used; "
              f"fix it and re-run to estimate them):", file=sys.stderr)
        for scene_id, im_id, why in s.failed[:5]:
            print(f"  scene {scene_id} image {im_id}: {why}", file=sys.stderr)
        return 1
    return 0


@command
def _add_estimate_frame(sub) -> None:
    p = sub.add_parser("estimate-frame", help="estimate poses in one RGB-D frame of your own camera",
                       description="One frame: depth PNG (x depth_scale = mm), camera JSON (BOP camera.json: fx, fy, "
                                   "cx, cy, width, height, depth_scale), and either one mask PNG per object (--mask, "
                                   "non-zero = object), --masks plane --obj IDS (what stands on the support plane), "
                                   "--masks none --obj IDS (each object searched for in the whole scene) or --masks "
                                   "maskrcnn:CKPT[,CKPT...] --obj IDS --rgb RGB.png (a Mask R-CNN's masks of the colour "
                                   "image). Prints poses as JSON.")
    p.add_argument("--depth", required=True, help="16-bit depth PNG")
    p.add_argument("--camera", required=True, help="BOP camera.json (fx, fy, cx, cy, width, height, depth_scale)")
    p.add_argument("--mask", action="append", metavar="OBJ_ID:MASK.png",
                   help="an object's mask, e.g. 1:mask_1.png (repeatable)")
    p.add_argument("--masks", help="plane: masks from the scene itself; none: the whole scene; maskrcnn:CKPT[,CKPT...][,flip=0][,appearance=0]: "
                                   "a Mask R-CNN's (several: their ensemble); for the objects of --obj")
    p.add_argument("--obj", type=_int_list, help="with --masks: the object ids to look for, e.g. 1 or 1,5,6")
    p.add_argument("--checkpoints", required=True)
    p.add_argument("--rgb", help="RGB image, registered to the depth: what --masks maskrcnn segments, and what the "
                                 "verification's colour factor (verify.colour_tolerance) compares with the model's colours")
    p.add_argument("--instances", type=int, default=1, help="instances to look for per mask, at least 1 "
                                                            "(--masks plane, none: per object)")
    p.add_argument("--out", help="also write the poses to this JSON file")
    _min_score_arg(p)
    _set_arg(p)
    _plane_args(p)
    p.set_defaults(run=_run_estimate_frame)


def _run_estimate_frame(args) -> int:
    import dataclasses
    import json
    import time

    from patchvote.bop import io
    from patchvote.errors import ConfigError, EstimationError
    from patchvote.estimate import PatchVoteEstimator, Target
    from patchvote.geometry.camera import check_K
    from patchvote.runner import method_config
    from patchvote.segment.masks import target_cloud

    if args.instances < 1:
        raise ConfigError(f"--instances: expected at least 1, got {args.instances}")
    masks = []
    for item in args.mask or []:
        obj, _, path = item.partition(":")
        if not obj.isdigit() or int(obj) < 1 or not path:
            raise ConfigError(f"--mask: expected OBJ_ID:MASK.png with OBJ_ID >= 1, got '{item}'")
        masks.append((int(obj), path))
    config = method_config("3dpvnet", tuple(args.set))
    cam = io.load_camera(args.camera)
    depth = io.load_depth(args.depth, cam.depth_scale, (cam.height, cam.width))
    K = check_K(cam.K, depth.shape, where=f"{args.camera}: cx/cy")
    rgb = None
    if args.rgb:
        rgb = io.load_rgb(args.rgb)
        if rgb.shape[:2] != depth.shape:
            raise ConfigError(f"--rgb {args.rgb}: size {rgb.shape[1]}x{rgb.shape[0]} differs from the depth image's")
    if not 0 <= args.min_score <= 1:
        raise ConfigError(f"--min-score: expected a score in [0, 1], got {args.min_score}")
    if args.masks:
        from patchvote.runner import estimate_depth
        from patchvote.segment.sources import open_mask_source

        maskrcnn = args.masks.startswith("maskrcnn:")
        if not (args.masks in ("plane", "none") or maskrcnn):
            raise ConfigError(f"--masks: expected 'plane', 'none' or 'maskrcnn:CHECKPOINT[,CHECKPOINT...]', got '{args.masks}'")
        if args.mask:
            find = {"plane": "plane find them", "none": "whole scene be searched"}.get(args.masks, "Mask R-CNN find them")
            raise ConfigError(f"--mask and --masks {args.masks} exclude each other: give mask files or let the {find}")
        if maskrcnn and rgb is None:
            raise ConfigError("--masks maskrcnn segments the colour image: give --rgb")
        if not args.obj:
            raise ConfigError(f"--masks {args.masks} needs --obj, the object ids to look for (e.g. --obj 1)")
        estimator = PatchVoteEstimator.load(args.checkpoints, sorted(set(args.obj)), config)
        source = open_mask_source(_masks_spec(args), diameters=estimator.diameters)
        estimates, skips = estimate_depth(estimator, depth, K, {o: args.instances for o in sorted(set(args.obj))}, source,
                                          args.min_score, rgb)
    else:
        if not masks:
            raise ConfigError("give each object's mask (--mask OBJ_ID:MASK.png), or --masks plane or none with --obj IDS")
        estimator = PatchVoteEstimator.load(args.checkpoints, sorted({o for o, _ in masks}), config)
        targets = []
        for obj_id, path in masks:  # a mask that cannot be used is an error here, not a skip
            start = time.perf_counter()
            try:
                cloud = target_cloud(depth, K, io.load_mask(path, depth.shape), estimator.diameters[obj_id],
                                     estimator.min_points, args.instances)
            except (EstimationError, ConfigError) as e:
                raise ConfigError(f"--mask {obj_id}:{path}: {e}") from None
            targets.append((Target(obj_id, cloud=cloud, max_instances=args.instances), time.perf_counter() - start))
        estimates, skips = [], []
        for target, cut in targets:
            for e in estimator.estimate(depth, K, [target], rgb):
                estimates.append(dataclasses.replace(e, timings={**e.timings, "cloud": cut}))
            skips += estimator.skips
    out = {"poses": [{"obj_id": e.obj_id, "score": e.score, "votes": e.votes, "cam_R_m2c": e.R.reshape(-1).tolist(),
                      "cam_t_m2c": e.t.tolist(), "timings_s": e.timings} for e in estimates],
           "skipped": [{"obj_id": s.obj_id, "reason": s.reason} for s in skips]}
    text = json.dumps(out, indent=2)
    if args.out:
        io.save_json(args.out, out)
    print(text)
    return 0


@command
def _add_estimate_bag(sub) -> None:
    p = sub.add_parser("estimate-bag", help="estimate poses in every frame of a ROS 2 (or ROS 1) bag",
                       description="Read a ROS 2 bag (MCAP or sqlite3) or a ROS 1 bag: depth images (16UC1 mm or "
                                   "32FC1 m), their camera_info and optionally colour (registered depth), paired by "
                                   "stamp. Writes OUT/poses.jsonl (one line a frame, mm) and OUT/bag, a ROS 2 bag of "
                                   "geometry_msgs/PoseArray per object and vision_msgs/Detection3DArray. A re-run "
                                   "resumes with the frames not yet done.")
    p.add_argument("--bag", required=True, help="rosbag2 folder (MCAP or sqlite3) or ROS 1 .bag file")
    p.add_argument("--depth-topic", required=True, help="sensor_msgs/Image depth topic")
    p.add_argument("--camera-info-topic", required=True, help="sensor_msgs/CameraInfo topic of the depth images")
    p.add_argument("--rgb-topic", help="sensor_msgs/Image colour topic (the depth must be registered to it)")
    p.add_argument("--sync-tolerance", type=float, default=0.02,
                   help="largest stamp difference between a depth and its colour image, s (default 0.02)")
    p.add_argument("--checkpoints", required=True, help="3DPVNet checkpoints folder")
    p.add_argument("--objects", type=_int_list, required=True, help="object ids to look for, e.g. 1 or 1,5,6")
    p.add_argument("--instances", type=int, default=1, help="instances of each object per frame (default 1)")
    p.add_argument("--masks", default="plane", help="'plane' (what stands on the support plane; options below), "
                                                    "'none' (the whole scene) or maskrcnn:CKPT[,CKPT...][,flip=0][,appearance=0] "
                                                    "(needs --rgb-topic; several: their ensemble)")
    p.add_argument("--out", required=True, help="output folder (poses.jsonl, run.json, bag/)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording of every frame")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _plane_args(p)
    p.set_defaults(run=_run_estimate_bag)


def _run_estimate_bag(args) -> int:
    from patchvote.rosbag import Topics, estimate_bag

    masks = _masks_spec(args)
    with _lock(args, args.out):
        s = estimate_bag(args.bag, Topics(args.depth_topic, args.camera_info_topic, args.rgb_topic), args.checkpoints,
                         {o: args.instances for o in args.objects}, masks, args.out, args.sync_tolerance, args.rerun,
                         progress=not args.quiet)
    unpaired = f", {s.unpaired} depth images without a colour image left out" if s.unpaired else ""
    print(f"{s.jsonl}: {s.frames + s.done_before} frames ({s.done_before} already done), {s.poses} poses in this "
          f"run{unpaired}, {s.seconds:.1f} s; {s.bag}" + (f"; {s.rerun}" if s.rerun else ""))
    if s.failed:
        print(f"patchvote estimate-bag: error: {len(s.failed)} frames not estimated (re-run to try them again):",
              file=sys.stderr)
        for index, why in s.failed[:5]:
            print(f"  frame {index}: {why}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------------------- pictures, export
@command
def _add_show(sub) -> None:
    p = sub.add_parser("show", help="draw estimated poses over the images (green correct, red wrong by ADD(-S))",
                       description="For each image with results, outline each estimated model's silhouette over the "
                                   "RGB image (or the colour-mapped depth): green when ADD(-S) < 0.1 d against a "
                                   "ground truth, red when not, yellow without ground truth; ground truths thin in "
                                   "white. Writes OUT/SCENE_IMAGE.png and OUT/index.json. Any method's BOP results.")
    p.add_argument("--dataset", required=True, help="BOP dataset folder")
    p.add_argument("--results", required=True, help="results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--out", required=True, help="folder for the pictures")
    p.add_argument("--split", default="test")
    p.add_argument("--images", type=int, help="only the first N images with results")
    p.add_argument("--models", default="models", help="models folder in the dataset (default: models)")
    p.add_argument("--no-gt", action="store_true",
                   help="ignore any ground truth: every pose yellow, with its score and the median distance of the "
                        "observed depth in its silhouette to the model (automatic for images without ground truth)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording of the images in 3D (scene points, "
                                                       "models at their poses coloured by score, ground truths, overlays)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_show)


def _run_show(args) -> int:
    import json

    from patchvote.show import show_results

    index = show_results(args.dataset, args.results, args.out, args.split, args.images, args.models,
                         progress=not args.quiet, no_gt=args.no_gt, rerun=args.rerun)
    c = json.loads(index.read_text())["counts"]
    print(f"{index}: {c['poses']} poses drawn ({c['correct']} correct, {c['wrong']} wrong, {c['unknown']} without "
          "ground truth)" + (f"; {args.rerun}" if args.rerun else ""))
    return 0


@command
def _add_show_votes(sub) -> None:
    p = sub.add_parser("show-votes", help="draw the pose votes of one object instance, coloured by cluster",
                       description="Cut the instance's GT mask_visib out of the depth image, let 3DPVNet vote and "
                                   "draw the vote translations by cluster (camera, top and side views) and each "
                                   "vote's rotation vs translation error against the ground truth.")
    p.add_argument("--dataset", required=True, help="BOP dataset folder (with depth and mask_visib)")
    p.add_argument("--checkpoints", required=True, help="3DPVNet checkpoints folder")
    p.add_argument("--scene", type=int, required=True)
    p.add_argument("--image", type=int, required=True)
    p.add_argument("--obj-id", type=int, required=True)
    p.add_argument("--instance", type=int, default=0, help="which instance of the object in the image (default 0)")
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True, help="PNG to write")
    p.set_defaults(run=_run_show_votes)


def _run_show_votes(args) -> int:
    from patchvote.bop.dataset import BopDataset
    from patchvote.errors import BopFormatError
    from patchvote.estimate import FrameContext, PatchVoteEstimator
    from patchvote.runner import load_frame
    from patchvote.segment.masks import target_cloud
    from patchvote.show import vote_picture

    dataset = BopDataset(args.dataset, args.split)
    frame = load_frame(dataset, args.scene, args.image, load_masks=True)
    gt = dataset.scene_dir(args.scene) / "scene_gt.json"
    insts = [x for x in frame.instances if x.obj_id == args.obj_id]
    if not 0 <= args.instance < len(insts):
        raise BopFormatError(gt, f"image {args.image} has {len(insts)} instances of object {args.obj_id}; "
                                 f"--instance {args.instance} asked")
    inst = insts[args.instance]
    if inst.mask_visib is None:
        mask_path = dataset.scene_dir(args.scene) / "mask_visib" / f"{args.image:06d}_{inst.gt_id:06d}.png"
        raise BopFormatError(mask_path, "mask_visib not found")
    estimator = PatchVoteEstimator.load(args.checkpoints, [args.obj_id])
    estimator.check_models(dataset)
    diameter = estimator.objects[args.obj_id].info.diameter
    cloud = target_cloud(frame.depth, frame.K, inst.mask_visib, diameter, estimator.min_points)
    pic = vote_picture(estimator, args.obj_id, cloud, args.out, inst.T_m2c, FrameContext(frame.depth, frame.K))
    basin = f", {100 * pic.in_basin:.0f}% within 15 deg & 0.1 d of the truth" if pic.in_basin is not None else ""
    print(f"{pic.png}: {pic.votes} votes, {len(pic.clusters)} clusters (largest {pic.clusters[:3]}){basin}")
    return 0


@command
def _add_export_onnx(sub) -> None:
    p = sub.add_parser("export-onnx", help="export a trained network to ONNX, checked with ONNX Runtime",
                       description="Export CKPTS/obj_XXXXXX's 3DPVNet (eval mode, opset 17, dynamic patch and "
                                   "neighbourhood counts) to ONNX; inputs points, centres, neighbours, omega, "
                                   "geometry; output raw (see patchvote.export for decoding). The file is written "
                                   "only after ONNX Runtime's output matched PyTorch's on random inputs.")
    p.add_argument("--checkpoint", required=True, help="one object's checkpoint folder, CKPTS/obj_XXXXXX")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--patches", type=int, default=96, help="patches of the tracing input (default 96)")
    p.set_defaults(run=_run_export_onnx)


def _run_export_onnx(args) -> int:
    from patchvote.export import export_onnx

    r = export_onnx(args.checkpoint, args.out, args.patches)
    sizes = ", ".join(f"P={P} B={B}" for P, B in r.checked)
    print(f"{r.path}: opset 17, ONNX Runtime vs PyTorch max abs diff {r.max_abs_diff:.2e} ({sizes}); "
          f"object {r.metadata['obj_id']}, rotation {r.metadata['rotation']}")
    return 0


# ------------------------------------------------------------------------------------------------ bench
@command
def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="3DPVNet vs PPF vs FPFH on the same synthetic frames, and the paper's ablations",
                       description="Generate LM-style (unoccluded), LM-O-style (occluded) and bin-picking datasets from "
                                   "the models, train 3DPVNet (or reuse its checkpoints), run every method with GT masks, "
                                   "evaluate, print one side-by-side table, write OUT/results.json, plots and OUT/RESULTS.md. "
                                   "Every stage is reused when complete: re-run the same command to resume.")
    p.add_argument("--models", required=True, help="BOP models folder (obj_XXXXXX.ply + models_info.json)")
    p.add_argument("--out", required=True, help="work folder (datasets, checkpoints, results, plots)")
    p.add_argument("--objects", type=_int_list, help="object ids (default: 1,6,10 when present)")
    p.add_argument("--frames", type=int, default=50, help="images per dataset (default 50)")
    p.add_argument("--epochs", type=int, help="3DPVNet training epochs (default: the fast preset's)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated (default {','.join(METHODS)})")
    _set_arg(p)
    p.add_argument("--ablations", action="store_true", help="also Table 4 (k=0, concat, WNFF) and the k sweep")
    p.add_argument("--k-sweep", type=_int_list, help="k values of the sweep (default 0,4,8,16,24)")
    p.add_argument("--ablation-object", type=int, help="object of the ablations (default: the first of --objects)")
    p.add_argument("--scene-gt", help="BOP scene_gt.json whose poses lay out the occluded dataset "
                                      "(default: MODELS/../test/000002/scene_gt.json when present)")
    p.add_argument("--tiny", action="store_true", help="tiny configuration (1 object, tiny network, 1 epoch): a smoke test")
    p.add_argument("--results-md", default=None,
                   help="the results page to write (default OUT/RESULTS.md; e.g. docs/RESULTS.md to publish)")
    p.add_argument("--workers", type=int, default=1, help="estimation processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--segmenter", help="adds the run lmo-predicted, with masks from this Mask R-CNN checkpoint "
                                       "(`patchvote segment train`; CKPT,CKPT...: their ensemble), or 'train' to train "
                                       "one on synthetic frames first")
    p.add_argument("--segmenter-minutes", type=float, default=60.0, help="training budget of --segmenter train (default 60)")
    p.add_argument("--real-images", help="a BOP dataset of real RGB images with ground truth (e.g. "
                                         "../shared/data/lmo-real-rgb): the segmenter's detections there scored, "
                                         "per object (with --segmenter)")
    p.add_argument("--objectness-scenes", type=int,
                   help="rendered scenes each 3DPVNet checkpoint's objectness head trains on, used in the whole scene "
                        "(default 1000)")
    p.set_defaults(run=_run_bench)


def _run_bench(args) -> int:
    import shlex

    from patchvote.bench import BenchConfig, run_bench
    from patchvote.objectness import SCENES

    cfg = BenchConfig(args.models, args.out, tuple(args.objects) if args.objects else None, args.frames, args.epochs,
                      tuple(m.strip() for m in args.methods.split(",") if m.strip()), args.ablations,
                      tuple(args.k_sweep) if args.k_sweep else None, args.ablation_object, args.tiny,
                      args.results_md or None, args.scene_gt, args.workers, args.seed, args.segmenter, args.segmenter_minutes,
                      tuple(args.set), SCENES if args.objectness_scenes is None else args.objectness_scenes,
                      args.real_images)
    with _lock(args, args.out):
        run_bench(cfg, " ".join(shlex.quote(a) for a in ["patchvote", *args.argv]))
    return 0
