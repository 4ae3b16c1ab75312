"""The real frames of ../shared/data/real through the CLI (docs/REAL.md): ``patchvote estimate --masks
plane`` on each dataset, then ``patchvote show --no-gt``; prints, per frame and mode, every pose's score
and depth-to-model distance (SurfaceCheck) and the time, and writes the overlays as JPEG for the docs.

    python benchmarks/real_frames.py --cup CKPTS [--lm CKPTS --lm-objects 6] [--work DIR] [--img docs/img/REAL]
"""
from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

import cv2

from patchvote.cli import main as cli

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def run(args: list[str]) -> None:
    print("$ patchvote " + " ".join(shlex.quote(a) for a in args), flush=True)
    if cli(args) != 0:
        sys.exit(f"patchvote {args[0]} failed")


def one(name: str, dataset: Path, ckpts: str, objects: str, instances: int, mode: str, work: Path, img: Path,
        models: str | None) -> list[str]:
    tag = f"{name}-{mode}"
    csv = work / tag / f"3dpvnet_{name}-test.csv"
    shutil.rmtree(csv.parent, ignore_errors=True)  # a fresh run (the CSV's companions mark images done)
    csv.parent.mkdir(parents=True)
    run(["estimate", "--dataset", str(dataset), "--checkpoints", ckpts, "--objects", objects, "--instances",
         str(instances), "--masks", "plane", "--plane-targets", mode, "--out", str(csv), "--quiet"])
    show = ["show", "--dataset", str(dataset), "--results", str(csv), "--out", str(work / tag / "show"), "--no-gt", "--quiet"]
    run(show + (["--models", models] if models else []))
    index = json.loads((work / tag / "show" / "index.json").read_text())
    times = {}
    for line in csv.with_name(csv.name + ".timings.jsonl").read_text().splitlines():
        d = json.loads(line)
        times[(d["scene_id"], d["im_id"])] = sum(t["seconds"] for t in d["targets"])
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cup", required=True, help="checkpoints of the IC-BIN cup (object 1)")
    p.add_argument("--lm", help="checkpoints of LM objects, for lm-scene6")
    p.add_argument("--lm-objects", default="6")
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_real"))
    p.add_argument("--img", type=Path, default=Path("docs/img/REAL"))
    a = p.parse_args()
    if not REAL.is_dir():
        sys.exit(f"needs the real frames at {REAL}")
    rows = ["| frame | targets | poses | depth-to-model < 3 mm | score / depth-to-model mm, per pose | s | overlay |",
            "|---|---|---|---|---|---|---|"]
    for mode in ("components", "whole"):
        rows += one("icbin", REAL / "icbin-cups", a.cup, "1", 12, mode, a.work, a.img, None)
    if a.lm:  # its models are LM-O's: ../../lmo/models from the dataset's folder
        rows += one("lm6", REAL / "lm-scene6", a.lm, a.lm_objects, 1, "components", a.work, a.img, "../../lmo/models")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
