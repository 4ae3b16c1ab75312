"""The real frames of ../shared/data/real through the CLI (docs/REAL.md): ``patchvote estimate --masks
plane`` (its components, or the whole foreground) and ``--masks none`` (the whole scene) on each dataset,
then ``patchvote show --no-gt``; prints, per frame and mode, every pose's score
and depth-to-model distance (SurfaceCheck) and the time, and writes the overlays as JPEG for the docs.
With ``--segmenter`` (a Mask R-CNN of LM-O objects), also ``patchvote segment predict`` on the LM
frame: the predicted masks drawn over it, and the poses estimated from them (``--masks SEGM.json``);
with ``--cup-segmenter``, the masks of a cup network on the IC-BIN frames (and, given ``--cup``, the poses
from them).

    python benchmarks/real_frames.py [--cup CKPTS] [--lm CKPTS --lm-objects 6] [--segmenter CKPT ...] [--cup-segmenter CKPT]
        [--modes components,whole,none] [--set SECTION.KEY=VALUE ...] [--tag T] [--work DIR] [--img docs/img/REAL]
"""
from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

import cv2

from patchvote.bop.dataset import BopDataset
from patchvote.cli import main as cli
from patchvote.segment.coco import rle_decode
from patchvote.show import mask_overlay

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def run(args: list[str]) -> None:
    print("$ patchvote " + " ".join(shlex.quote(a) for a in args), flush=True)
    if cli(args) != 0:
        sys.exit(f"patchvote {args[0]} failed")


def one(name: str, dataset: Path, ckpts: str, objects: str, instances: int, mode: str, work: Path, img: Path,
        models: str | None, settings: list[str], suffix: str) -> list[str]:
    tag = f"{name}-{mode}{suffix}"
    csv = work / tag / f"3dpvnet_{name}-test.csv"
    shutil.rmtree(csv.parent, ignore_errors=True)  # a fresh run (the CSV's companions mark images done)
    csv.parent.mkdir(parents=True)
    masks = ["--masks", "none"] if mode == "none" else ["--masks", "plane", "--plane-targets", mode]
    run(["estimate", "--dataset", str(dataset), "--checkpoints", ckpts, "--objects", objects, "--instances",
         str(instances), *masks, "--out", str(csv), "--quiet", *sum((["--set", x] for x in settings), [])])
    show = ["show", "--dataset", str(dataset), "--results", str(csv), "--out", str(work / tag / "show"), "--no-gt", "--quiet"]
    run(show + (["--models", models] if models else []))
    index = json.loads((work / tag / "show" / "index.json").read_text())
    times = {}
    for line in csv.with_name(csv.name + ".timings.jsonl").read_text().splitlines():
        d = json.loads(line)
        times[(d["scene_id"], d["im_id"])] = sum(t["seconds"] or 0.0 for t in d["targets"])
    rows = []
    img.mkdir(parents=True, exist_ok=True)
    for e in index["images"]:
        jpg = img / f"{tag}_{e['scene_id']:06d}_{e['im_id']:06d}.jpg"
        cv2.imwrite(str(jpg), cv2.imread(str(work / tag / "show" / e["png"])), [cv2.IMWRITE_JPEG_QUALITY, 88])
        poses = ", ".join(f"{p['score']:.2f}/{p['surface_mm']:.1f}" if p["surface_mm"] is not None else f"{p['score']:.2f}/–"
                          for p in e["poses"])
        on = sum(p["surface_mm"] is not None and p["surface_mm"] < 3.0 for p in e["poses"])
        rows.append(f"| {name} {e['scene_id']}/{e['im_id']} | {mode} | {len(e['poses'])} | {on} | {poses} | "
                    f"{times.get((e['scene_id'], e['im_id']), float('nan')):.1f} | {jpg.name} |")
    return rows


def predicted(name: str, dataset: Path, segmenter: str, ckpts: str | None, objects: str, instances: int, work: Path,
              img: Path, models: str | None) -> list[str]:
    """The segmenter's masks of every frame drawn over it (``segmenter``: a checkpoint, or several
    separated by commas, fused); with checkpoints, the poses from those masks."""
    members = segmenter.split(",")
    tag = f"{name}-{'+'.join(Path(m).name for m in members)}"
    shutil.rmtree(work / tag, ignore_errors=True)
    (work / tag).mkdir(parents=True)
    segm = work / tag / "segm.json"
    run(["segment", "predict", "--dataset", str(dataset), "--checkpoint", *members, "--out", str(segm)])
    dets = json.loads(segm.read_text())
    rows = []
    img.mkdir(parents=True, exist_ok=True)
    for frame in BopDataset(dataset).frames(load_masks=False):
        mine = sorted((d for d in dets if (d["scene_id"], d["image_id"]) == (frame.scene_id, frame.im_id)), key=lambda d: -d["score"])
        drawn = mask_overlay(frame.rgb, [(f"obj {d['category_id']} {d['score']:.2f}", rle_decode(d["segmentation"]).astype(bool))
                                         for d in mine])
        jpg = img / f"{tag}_{frame.scene_id:06d}_{frame.im_id:06d}.jpg"
        cv2.imwrite(str(jpg), cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
        found = ", ".join(f"{d['category_id']} ({d['score']:.2f}, {rle_decode(d['segmentation']).sum()} px)" for d in mine)
        print(f"{name} {frame.scene_id}/{frame.im_id}: {len(mine)} masks: {found or 'none'} -> {jpg}")
    if ckpts:
        csv = work / tag / f"3dpvnet_{name}-test.csv"
        run(["estimate", "--dataset", str(dataset), "--checkpoints", ckpts, "--objects", objects, "--instances", str(instances), "--masks", str(segm),
             "--out", str(csv), "--quiet"])
        show = ["show", "--dataset", str(dataset), "--results", str(csv), "--out", str(work / tag / "show"), "--no-gt", "--quiet"]
        run(show + (["--models", models] if models else []))
        index = json.loads((work / tag / "show" / "index.json").read_text())
        for e in index["images"]:
            jpg = img / f"{tag}-poses_{e['scene_id']:06d}_{e['im_id']:06d}.jpg"
            cv2.imwrite(str(jpg), cv2.imread(str(work / tag / "show" / e["png"])), [cv2.IMWRITE_JPEG_QUALITY, 88])
            poses = ", ".join(f"obj {p['obj_id']}: {p['score']:.2f}/" + ("–" if p["surface_mm"] is None else f"{p['surface_mm']:.1f}")
                              for p in e["poses"])
            rows.append(f"| {name} {e['scene_id']}/{e['im_id']} | predicted masks | {len(e['poses'])} | "
                        f"{sum(p['surface_mm'] is not None and p['surface_mm'] < 3.0 for p in e['poses'])} | {poses} | - | {jpg.name} |")
    return rows


def with_models(dataset: Path, models: Path, work: Path) -> Path:
    """A BOP dataset folder in ``work`` linking ``dataset``'s frames and camera and the models folder
    ``models`` (the LM frame comes without models; they are LM-O's)."""
    root = work / f"{dataset.name}-with-models"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    for name in ("camera.json", "test"):
        (root / name).symlink_to((dataset / name).resolve())
    (root / "models").symlink_to(models.resolve())
    return root


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cup", help="checkpoints of the IC-BIN cup (object 1)")
    p.add_argument("--lm", help="checkpoints of LM objects, for lm-scene6")
    p.add_argument("--lm-objects", default="6")
    p.add_argument("--segmenter", nargs="+", default=[],
                   help="Mask R-CNN checkpoints of LM-O objects (patchvote segment train), for lm-scene6 "
                        "(A,B: their ensemble); poses from the first's masks")
    p.add_argument("--segmenter-objects", default="1,5,6,9", help="the objects estimated from its masks")
    p.add_argument("--cup-segmenter", help="a Mask R-CNN checkpoint of the IC-BIN cup: its masks of the bin frames")
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_real"))
    p.add_argument("--img", type=Path, default=Path("docs/img/REAL"))
    p.add_argument("--modes", default="components,whole,none",
                   help="targets: plane components, the plane's whole foreground, the whole scene (--masks none)")
    p.add_argument("--set", action="append", default=[], help="a setting of the estimator (repeatable)")
    p.add_argument("--tag", default="", help="appended to the overlays' names")
    a = p.parse_args()
    modes = [m for m in a.modes.split(",") if m]  # "": only the segmenters
    if not REAL.is_dir():
        sys.exit(f"needs the real frames at {REAL}")
    rows = ["| frame | targets | poses | depth-to-model < 3 mm | score / depth-to-model mm, per pose | s | overlay |",
            "|---|---|---|---|---|---|---|"]
    for mode in modes if a.cup else ():
        rows += one("icbin", REAL / "icbin-cups", a.cup, "1", 12, mode, a.work, a.img, None, a.set, a.tag)
    lm6 = with_models(REAL / "lm-scene6", REAL.parent / "lmo" / "models", a.work) if a.lm or a.segmenter else None
    for mode in [m for m in modes if m != "whole"] if a.lm else ():
        rows += one("lm6", lm6, a.lm, a.lm_objects, 1, mode, a.work, a.img, None, a.set, a.tag)
    if a.cup_segmenter:
        rows += predicted("icbin", REAL / "icbin-cups", a.cup_segmenter, a.cup, "1", 12, a.work, a.img, None)
    for i, segmenter in enumerate(a.segmenter):
        rows += predicted("lm6", lm6, segmenter, a.lm if i == 0 else None, a.segmenter_objects, 1, a.work, a.img, None)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
