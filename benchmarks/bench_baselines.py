"""Accuracy and time of the classical baselines (PPF, FPFH) on rendered LM-style frames.

Each frame shows one real LM model (../shared/data/lmo/models) alone, at a random orientation and a
distance of 600-1200 mm, rendered with the LM camera, with axial depth noise growing with the squared
distance; the target is its visible mask. ``--occluded``: a box between the object and the camera
hides 20-70 % of its silhouette (LM-O-like). Prints, per method and object, ADD(-S) < 0.1 d accuracy
(ADD-S for objects models_info.json marks symmetric) and the median / p95 wall time per object, and the median CPU time of the process per object (all
threads; less sensitive than wall time to other load on the machine).

    PYTHONPATH=src python benchmarks/bench_baselines.py --frames 20 --objs 1 6 10
    PYTHONPATH=src python benchmarks/bench_baselines.py --methods ppf --ppf model_points=300 num_angles=20
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from patchvote.baselines import FPFHConfig, FPFHEstimator, PPFConfig, PPFEstimator
from patchvote.bop.io import load_camera, load_model, load_models_info
from patchvote.estimate import Target
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import make_T
from patchvote.pose_error import add_or_adi
from patchvote.synth.render import Renderer

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def overrides(config, items: list[str]):
    """A copy of the frozen config with ``name=value`` items applied (value typed as the field)."""
    types = {f.name: type(getattr(config, f.name)) for f in dataclasses.fields(config)}
    changes = {}
    for item in items:
        name, value = item.split("=", 1)
        if name not in types:
            raise SystemExit(f"{type(config).__name__} has no parameter {name!r}; it has {sorted(types)}")
        changes[name] = value.lower() in ("1", "true", "yes") if types[name] is bool else types[name](value)
    return dataclasses.replace(config, **changes)


def frames(obj_id: int, mesh, diameter: float, cam, n: int, noise_1m: float, occluded: bool, rng: np.random.Generator):
    """n (depth (H, W) mm, mask (H, W) bool, T_m2c) frames of the object alone or, if ``occluded``,
    partly hidden (30-80 % of its silhouette visible) by a box between it and the camera."""
    box = trimesh.creation.box((0.6 * diameter, 0.6 * diameter, 0.2 * diameter))
    renderer = Renderer({obj_id: mesh, "box": Mesh(np.array(box.vertices), np.array(box.faces), np.array(box.vertex_normals))})
    out = []
    while len(out) < n:
        z = rng.uniform(600, 1200)
        t = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z])
        T = make_T(Rotation.random(random_state=rng).as_matrix(), t)
        instances = [(obj_id, T)]
        if occluded:
            offset = rng.normal(size=2)
            offset *= rng.uniform(0.3, 0.6) * diameter / np.linalg.norm(offset)
            t_box = t * rng.uniform(0.7, 0.85) + np.array([offset[0], offset[1], 0.0])
            instances.append(("box", make_T(Rotation.random(random_state=rng).as_matrix(), t_box)))
        r = renderer.render(cam.K, cam.width, cam.height, instances)
        mask = r.visible == 0
        if mask.sum() < 100 or (occluded and not 0.3 <= mask.sum() / r.masks[0].sum() <= 0.8):
            continue
        depth = r.depth.copy()
        depth[mask] += rng.normal(0.0, 1.0, mask.sum()) * noise_1m * (depth[mask] / 1000.0) ** 2
        out.append((depth, mask, T))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="frames per object")
    ap.add_argument("--objs", type=int, nargs="+", default=[1, 6, 10])
    ap.add_argument("--methods", nargs="+", default=["ppf", "fpfh"], choices=["ppf", "fpfh"])
    ap.add_argument("--noise", type=float, default=1.5, help="depth noise sigma at 1 m, mm (scales with z^2)")
    ap.add_argument("--occluded", action="store_true", help="a box hides 20-70 %% of each object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ppf", nargs="*", default=[], metavar="NAME=VALUE", help="PPFConfig overrides")
    ap.add_argument("--fpfh", nargs="*", default=[], metavar="NAME=VALUE", help="FPFHConfig overrides")
    args = ap.parse_args()
    if not LMO.is_dir():
        raise SystemExit(f"{LMO}: LM-O data not found")
    models_dir = LMO / "models"
    infos = load_models_info(models_dir / "models_info.json")
    cam = load_camera(LMO / "camera.json")
    meshes = {o: load_model(models_dir / f"obj_{o:06d}.ply") for o in args.objs}
    data = {o: frames(o, meshes[o], infos[o].diameter, cam, args.frames, args.noise, args.occluded, np.random.default_rng([args.seed, o])) for o in args.objs}
    eval_points = {o: meshes[o].vertices[np.random.default_rng(0).choice(len(meshes[o].vertices), 2000)] for o in args.objs}
    print(f"{args.frames} frames per object, objects {args.objs}, noise {args.noise} mm at 1 m, "
          f"{'occluded' if args.occluded else 'unoccluded'}, seed {args.seed}")
    for method in args.methods:
        start = time.perf_counter()
        if method == "ppf":
            config = overrides(PPFConfig(), args.ppf)
            est = PPFEstimator.from_models(models_dir, args.objs, config)
        else:
            config = overrides(FPFHConfig(), args.fpfh)
            est = FPFHEstimator.from_models(models_dir, args.objs, config)
        prep = time.perf_counter() - start
        print(f"\n{method}: {config}\npreparation {prep:.1f} s ({prep / len(args.objs):.2f} s per object)")
        print(f"{'obj':>4} {'sym':>4} {'ADD(-S)<0.1d':>13} {'median ms':>10} {'p95 ms':>8} {'median CPU ms':>14}")
        all_ok, all_t, all_cpu = [], [], []
        for o in args.objs:
            ok, times, cpu = [], [], []
            for depth, mask, T in data[o]:
                t0, c0 = time.perf_counter(), time.process_time()
                poses = est.estimate(depth, cam.K, [Target(o, mask=mask)])
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                err = (add_or_adi(poses[0].R, poses[0].t, T[:3, :3], T[:3, 3], eval_points[o], infos[o].symmetric)
                       if poses else np.inf)
                ok.append(err < 0.1 * infos[o].diameter)
            all_ok += ok
            all_t += times
            all_cpu += cpu
            print(f"{o:>4} {'yes' if infos[o].symmetric else 'no':>4} {np.mean(ok):>13.1%} {1e3 * np.median(times):>10.0f} "
                  f"{1e3 * np.percentile(times, 95):>8.0f} {1e3 * np.median(cpu):>14.0f}")
        print(f"{'all':>4} {'':>4} {np.mean(all_ok):>13.1%} {1e3 * np.median(all_t):>10.0f} "
              f"{1e3 * np.percentile(all_t, 95):>8.0f} {1e3 * np.median(all_cpu):>14.0f}")


if __name__ == "__main__":
    main()
