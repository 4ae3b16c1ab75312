"""Frames per second of synthetic-frame rendering: 8 objects at 640 x 480 (the real LM-O models when
../shared/data/lmo is present, else the demo objects, two copies each), with depth, full and visible
masks, RGB, table and structured-light noise -- what ``patchvote synth`` does per image, without the
file writing. Prints the figures of each stage.

    PYTHONPATH=src python benchmarks/bench_render.py [--frames 30]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from patchvote.synth import appearance
from patchvote.synth.objects import write_demo_models
from patchvote.synth.scenes import SynthConfig, _Generator, visib_mask

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if (LMO / "models").is_dir():
            models, cfg, what = LMO / "models", SynthConfig(images=args.frames, distractors=3, distance_mm=(700, 1300)), "LM-O models"
        else:
            models = write_demo_models(Path(tmp) / "models")
            cfg = SynthConfig(images=args.frames, instances=2, distractors=3, distance_mm=(700, 1300))
            what = "demo objects x2"
        t0 = time.perf_counter()
        gen = _Generator(models, cfg)
        setup = time.perf_counter() - t0
        rng0 = np.random.default_rng(0)
        texture, half = appearance.table_texture(512, rng0), np.array([600.0, 500.0])
        background = appearance.background_image((gen.camera.height, gen.camera.width), rng0)
        views = list(gen._views(0))
        n_inst = sum(p.gt for p in views[0][2])
        # warm-up
        gen.render_image(views[0][1], views[0][2], (half, texture), background, views[0][3])
        t_render = t_visib = 0.0
        cpu = time.process_time()
        for _, T_w2c, placements, rng in views:
            t = time.perf_counter()
            rgb, depth, r = gen.render_image(T_w2c, placements, (half, texture), background, rng)
            t_render += time.perf_counter() - t
            t = time.perf_counter()
            for i, p in enumerate(placements):
                if p.gt:
                    visib_mask(depth, r.depths[i], gen.camera.K)
            t_visib += time.perf_counter() - t
        cpu = time.process_time() - cpu
        n = len(views)
        print(f"{what}: {n_inst} GT objects + {cfg.distractors} distractors, 640x480, {n} frames; setup {setup:.2f} s")
        print(f"render (depth, masks, normals, colours, table, rgb, noise): {1000 * t_render / n:.1f} ms/frame")
        print(f"visible masks: {1000 * t_visib / n:.1f} ms/frame")
        print(f"frames/s: {n / (t_render + t_visib):.1f} (wall clock); CPU time {1000 * cpu / n:.1f} ms/frame "
              f"(all threads), load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
