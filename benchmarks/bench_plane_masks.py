"""Plane masks against ground-truth masks: the same checkpoints on the same synthetic frames, with the
targets' masks from the dataset's ``mask_visib`` (``--masks gt``) or from the scene itself (``--masks
plane``: the components standing on the support plane, patchvote.segment.plane), in both of its
modes: each component a target tried against every object (``whole=0``) and the whole foreground as
one target per object (``whole=1``, the default for one object).

Datasets (``patchvote.synth``, as ``patchvote bench`` makes them, structured-light noise):
- bin: ``--instances`` copies of the first object and two distractors, camera 500-900 mm, 60-90 deg;
- lmo: every model of the folder with the real poses of LM-O test scene 2 (when the models folder has
  ../test/000002/scene_gt.json), three distractors; only the checkpoints' objects are targets.
Metrics (patchvote.metrics): ADD(-S) accuracy at 0.1 d of the top inst_count estimates, F1 of all
estimates (matched under ADD(-S) < 0.1 d), and the wall time per image.

    python benchmarks/bench_plane_masks.py --models MODELS --checkpoints CKPTS --objects 1
        [--work DIR] [--frames 10] [--instances 5] [--datasets bin,lmo] [--masks gt,plane:whole=0,plane:whole=1]
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from patchvote import metrics
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import read_results
from patchvote.runner import MethodSpec, estimate_dataset
from patchvote.synth.scenes import SynthConfig, generate_dataset


def datasets(models: Path, obj_ids: tuple[int, ...], frames: int, instances: int, seed: int) -> dict[str, SynthConfig]:
    available = sorted(int(p.stem.split("_")[1]) for p in models.glob("obj_*.ply"))
    common = dict(scenes=frames, images=1, seed=seed, noise="structured-light")
    out = {"bin": SynthConfig(objects=obj_ids[:1], instances=instances, distractors=2, elevation_deg=(60.0, 90.0),
                              distance_mm=(500.0, 900.0), **common)}
    scene_gt = models.resolve().parent / "test" / "000002" / "scene_gt.json"
    if scene_gt.is_file():
        gt_ids = {g.obj_id for lst in io.load_scene_gt(scene_gt).values() for g in lst}
        if set(obj_ids) & gt_ids:
            out["lmo"] = SynthConfig(scenes=1, images=frames, objects=tuple(o for o in available if o in gt_ids),
                                     layout="lmo-gt", layout_file=str(scene_gt), distractors=3, seed=seed,
                                     noise="structured-light")
    return out


def restrict_targets(root: Path, obj_ids: tuple[int, ...]) -> None:
    """Keep the targets of the benchmarked objects only (the generator's list saved as test_targets_all.json)."""
    all_path = root / "test_targets_all.json"
    if not all_path.exists():
        io.save_test_targets(all_path, io.load_test_targets(root / "test_targets_bop19.json"))
    io.save_test_targets(root / "test_targets_bop19.json",
                         [t for t in io.load_test_targets(all_path) if t["obj_id"] in obj_ids])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--checkpoints", required=True)
    p.add_argument("--objects", required=True, help="comma-separated object ids (their checkpoints)")
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_bench_plane"))
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--instances", type=int, default=5)
    p.add_argument("--datasets", default="bin,lmo")
    p.add_argument("--masks", default="gt,plane:whole=0,plane:whole=1")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    obj_ids = tuple(int(x) for x in a.objects.split(","))
    if not a.models.is_dir():
        sys.exit(f"models folder {a.models} not found")
    record, lines = {}, ["| dataset | masks | ADD(-S)@0.1d | F1 | precision | recall | estimates | s / image |",
                         "|---|---|---|---|---|---|---|---|"]
    for name, cfg in datasets(a.models, obj_ids, a.frames, a.instances, a.seed).items():
        if name not in a.datasets.split(","):
            continue
        root = a.work / "data" / name
        if not (root / "test_targets_bop19.json").exists():
            generate_dataset(a.models, root, cfg)
        restrict_targets(root, obj_ids)
        for masks in a.masks.split(","):
            tag = re.sub(r"[^a-z0-9]+", "-", masks)
            csv = a.work / "results" / name / tag / f"3dpvnet_{name}-test.csv"
            csv.parent.mkdir(parents=True, exist_ok=True)
            run = estimate_dataset(root, MethodSpec("3dpvnet", a.checkpoints, obj_ids), masks, csv, progress=False)
            res = metrics.evaluate(BopDataset(root), read_results(csv, check_name=False), ("add", "f1"), progress=False)
            allm = res["all"]
            add = (allm.get("add") or {}).get("accuracy")
            f1 = allm.get("f1") or {}
            record[f"{name} {masks}"] = {"add": add, "f1": f1, "time_per_image_s": res["time_per_image_s"],
                                          "estimates": res["counts"]["estimates"], "skips": len(run.skips)}
            t = res["time_per_image_s"]
            t = t.get("median") if isinstance(t, dict) else t
            fmt = lambda x: "–" if x is None else f"{100 * x:.1f}"
            lines.append(f"| {name} | {masks} | {fmt(add)} | {fmt(f1.get('f1'))} | {fmt(f1.get('precision'))} | "
                         f"{fmt(f1.get('recall'))} | {res['counts']['estimates']} | "
                         f"{'–' if t is None else f'{t:.1f}'} |")
            print(lines[-1], flush=True)
    print("\n".join(lines))
    (a.work / "plane_vs_gt.json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
