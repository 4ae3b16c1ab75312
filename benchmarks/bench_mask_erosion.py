"""Effect of the mask erosion rule (patchvote.segment.masks) on object clouds cut from ground-truth
masks of noisy rendered frames: the fraction of outlier points (farther than 5 mm from the GT-posed
model surface, exact point-to-mesh distance) and the points kept, for several erosion settings.

Frames: ``patchvote.synth.generate_dataset`` with the LM-O models (../shared/data/lmo), random
layouts with distractors, the structured-light depth noise model; instances with visib_fract > 0.3.
Prints one row per setting: the outlier fraction pooled over all points, the mean and 90th percentile
of the per-instance fractions, and the pooled fraction of gross outliers (> 20 mm).

    python benchmarks/bench_mask_erosion.py [--work DIR] [--scenes 15] [--images 4]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from patchvote.bop.dataset import BopDataset
from patchvote.segment.masks import object_cloud
from patchvote.synth.scenes import SynthConfig, generate_dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from surface_distance import SurfaceDistance  # noqa: E402

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"

GROSS_MM = 20.0  # gross outliers: background, occluder or mixed pixels rather than axial noise
SETTINGS = [(0, 20.0), (1, 20.0), (2, 20.0), (3, 20.0), (2, 10.0), (2, 40.0)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/patchvote_bench_erosion"))
    p.add_argument("--scenes", type=int, default=15)
    p.add_argument("--images", type=int, default=4)
    p.add_argument("--objects", default="1,5,6,9")
    p.add_argument("--outlier-mm", type=float, default=5.0)
    a = p.parse_args()
    if not LMO.is_dir():
        sys.exit(f"needs the LM-O models at {LMO}")
    obj_ids = [int(x) for x in a.objects.split(",")]
    root = a.work / "data"
    if not root.exists():
        generate_dataset(LMO / "models", root, SynthConfig(scenes=a.scenes, images=a.images, objects=tuple(obj_ids), seed=7))
    dataset = BopDataset(root)
    distance = SurfaceDistance(dataset, obj_ids)
    stats = {st: {"out": 0, "gross": 0, "n": 0, "fracs": []} for st in SETTINGS}
    instances = 0
    for frame in dataset.frames():
        for inst in frame.instances:
            if inst.info.visib_fract <= 0.3 or inst.mask_visib.sum() < 100:
                continue
            instances += 1
            for e, jump in SETTINGS:
                cloud = object_cloud(frame.depth, frame.K, inst.mask_visib, 1, erode_px=e, depth_jump_mm=jump)
                d = distance(inst.obj_id, inst.T_m2c, cloud)
                out = int((d > a.outlier_mm).sum())
                st = stats[(e, jump)]
                st["out"] += out
                st["gross"] += int((d > GROSS_MM).sum())
                st["n"] += len(d)
                st["fracs"].append(out / len(d))
    n0 = stats[SETTINGS[0]]["n"]
    print(f"{instances} instances (visib_fract > 0.3) in {a.scenes * a.images} frames; outlier: > {a.outlier_mm} mm from the GT model surface")
    print(f"| erode px | jump mm | outliers (pooled) | per-instance mean | per-instance p90 | > {GROSS_MM:g} mm (pooled) | points kept |")
    print("|---|---|---|---|---|---|---|")
    for (e, jump), st in stats.items():
        f = np.array(st["fracs"])
        print(f"| {e} | {jump:g} | {100 * st['out'] / st['n']:.2f} % | {100 * f.mean():.2f} % | "
              f"{100 * np.percentile(f, 90):.2f} % | {100 * st['gross'] / st['n']:.3f} % | {100 * st['n'] / n0:.1f} % |")


if __name__ == "__main__":
    main()
