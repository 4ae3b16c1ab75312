"""What one training view costs under some configuration settings: cutting it into patches, and the
network's step (forward, loss, backward, Adam), in ms per view, one torch thread. The settings take
turns on the same epochs, so that a machine's load falls on all of them alike.

    python benchmarks/bench_step.py --models ../shared/data/lmo/models --obj 6 \\
        '{"train": {"bf16": false}, "patch": {"neighbours": 12}}' '{"patch": {"neighbours": 12}}' '{}'

Each argument is a JSON object of ``Config.replace`` sections over the fast preset ('{}': the preset).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from patchvote.bop import io
from patchvote.config import Config
from patchvote.train.loop import _Trainer, native_bf16, training_network, training_optimizer
from patchvote.workers import use_threads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", required=True, help="BOP models folder")
    ap.add_argument("--obj", type=int, default=6)
    ap.add_argument("--views", type=int, default=50, help="rendered views (4:1 train/validation)")
    ap.add_argument("--epochs", type=int, default=4, help="epochs of each setting, taking turns")
    ap.add_argument("settings", nargs="+", help="JSON objects of configuration sections")
    a = ap.parse_args()
    use_threads(1)
    models = Path(a.models)
    info = io.load_models_info(models / "models_info.json")[a.obj]
    device = torch.device("cpu")
    runs = {}
    for s in a.settings:
        cfg = Config.preset("fast").replace(**json.loads(s)).replace(data={"views": a.views})
        trainer = _Trainer(models / f"obj_{a.obj:06d}.ply", a.obj, info, cfg, device, 0, 1)
        net = training_network(cfg, device)
        runs[s] = (trainer, net, training_optimizer(net, cfg), [0.0, 0.0, 0])
    for epoch in range(a.epochs):
        for trainer, net, optimizer, total in runs.values():
            t0 = time.perf_counter()
            batches = trainer.epoch_batches(epoch)
            t1 = time.perf_counter()
            for b in batches:
                trainer.step(net, net, optimizer, b, epoch)
            total[0] += t1 - t0
            total[1] += time.perf_counter() - t1
            total[2] += len(batches)
    print(f"object {a.obj}, {a.epochs} epochs of {len(next(iter(runs.values()))[0].views_train)} training views each, "
          f"native bfloat16: {native_bf16(device)}")
    for s, (_, _, _, (cut, step, views)) in runs.items():
        print(f"{s:60s} cutting {1000 * cut / views:5.1f} ms  step {1000 * step / views:5.1f} ms per view")


if __name__ == "__main__":
    main()
