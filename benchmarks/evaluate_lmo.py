"""Measure `patchvote.metrics.evaluate` on LM-O test scene 2 (../shared/data/lmo: the real models, camera,
ground-truth poses and scene_gt_info; the depth images, which the folder lacks, are rendered from the
ground truth). Prints the scores of the ground truth itself and of perturbed copies, and the time per image.

    python benchmarks/evaluate_lmo.py [--images 200] [--noise-mm 5] [--noise-deg 3]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from patchvote import metrics
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import ResultRow
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.synth.render import Renderer

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def build(root: Path, n_images: int) -> BopDataset:
    """A copy of LM-O scene 2 (first n_images) with depth rendered from the ground truth."""
    src = BopDataset(LMO, models_dir="models_eval")
    for name in ("camera.json", "models_eval"):
        (root / name).symlink_to(LMO / name)
    scene = root / "test" / "000002"
    cams, gts, infos = src.scene_camera(2), src.scene_gt(2), src.scene_gt_info(2)
    keep = sorted(cams)[:n_images]
    renderer = Renderer({o: src.model(o) for o in src.models_info})
    for im_id in keep:
        depth = renderer.render(cams[im_id].K, src.camera.width, src.camera.height, [(g.obj_id, g.T_m2c) for g in gts[im_id]]).depth
        io.save_depth(scene / "depth" / f"{im_id:06d}.png", depth, 1.0)
    io.save_scene_camera(scene / "scene_camera.json", {i: cams[i] for i in keep})
    io.save_scene_gt(scene / "scene_gt.json", {i: gts[i] for i in keep})
    io.save_scene_gt_info(scene / "scene_gt_info.json", {i: infos[i] for i in keep})
    io.save_test_targets(root / "test_targets_bop19.json", [t for t in src.test_targets() if t["im_id"] in keep])
    return BopDataset(root)


def estimates(ds: BopDataset, noise_mm: float, noise_deg: float, rng: np.random.Generator) -> list[ResultRow]:
    rows = []
    for im_id, gts in ds.scene_gt(2).items():
        for g in gts:
            axis = rng.normal(size=3)
            R = axis_angle_to_matrix(np.radians(noise_deg) * axis / np.linalg.norm(axis)) @ g.R
            t = g.t + rng.normal(size=3) / np.sqrt(3) * noise_mm
            rows.append(ResultRow(2, im_id, g.obj_id, float(rng.random()), R, t, 1.0))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", type=int, default=200)
    p.add_argument("--noise-mm", type=float, default=5.0)
    p.add_argument("--noise-deg", type=float, default=3.0)
    args = p.parse_args()
    if not LMO.is_dir():
        raise SystemExit(f"{LMO} not found")
    root = Path(tempfile.mkdtemp(prefix="lmo_eval_"))
    try:
        ds = build(root, args.images)
        rng = np.random.default_rng(0)
        for name, rows in (("ground truth", estimates(ds, 0, 0, rng)),
                           (f"GT + {args.noise_mm:g} mm / {args.noise_deg:g} deg", estimates(ds, args.noise_mm, args.noise_deg, rng))):
            start = time.perf_counter()
            res = metrics.evaluate(ds, rows, progress=False)
            dt = time.perf_counter() - start
            a = res["all"]
            print(f"{name}: ADD(-S)@0.1d {a['add']['accuracy']:.3f}  AUC {a['add']['auc']:.3f}  F1 {a['f1']['f1']:.3f}  "
                  f"AR_VSD {a['bop']['ar_vsd']:.3f}  AR_MSSD {a['bop']['ar_mssd']:.3f}  AR_MSPD {a['bop']['ar_mspd']:.3f}  "
                  f"AR {a['bop']['ar']:.3f}  ({res['counts']['gt_valid']} GT, {res['counts']['images']} images, "
                  f"{1000 * dt / res['counts']['images']:.0f} ms per image)")
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
