"""Accuracy against training time: one object trained with ``patchvote train --minutes M`` for each
budget (the fast preset's schedule scaled to it), then estimated on a bench dataset with GT masks.
Prints ADD(-S)@0.1d with its 95 % Wilson interval per budget and writes a plot.

    python benchmarks/bench_minutes.py --models ../shared/data/lmo/models --dataset bench_out/data/lmo \\
        --obj 6 --minutes 2,5,10,20 --work bench_minutes [--plot docs/img/minutes.png]

Each budget trains into WORK/MIN/ (reused when complete); one torch thread per process.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import read_results
from patchvote.config import Config
from patchvote.metrics import evaluate
from patchvote.runner import MethodSpec, estimate_dataset
from patchvote.train.catalog import train_objects
from patchvote.workers import use_threads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", required=True)
    ap.add_argument("--dataset", required=True, help="a bench dataset (GT masks), e.g. bench_out/data/lmo")
    ap.add_argument("--obj", type=int, default=6)
    ap.add_argument("--minutes", default="2,5,10,20")
    ap.add_argument("--work", required=True)
    ap.add_argument("--plot", default=None, help="PNG to write (default WORK/minutes.png)")
    a = ap.parse_args()
    use_threads(1)
    models, work = Path(a.models), Path(a.work)
    infos = io.load_models_info(models / "models_info.json")
    rows = []
    for minutes in [float(x) for x in a.minutes.split(",")]:
        root = work / f"{minutes:g}min"
        run = train_objects(models, infos, [a.obj], root, Config.preset("fast"), resume=True, minutes=minutes)[0]
        if run.error:
            raise SystemExit(run.error)
        log = [json.loads(line) for line in (run.folder / "metrics.jsonl").read_text().splitlines()]
        csv = root / f"3dpvnet_{Path(a.dataset).name}-test.csv"
        estimate_dataset(a.dataset, MethodSpec("3dpvnet", str(root), (a.obj,)), "gt", csv, progress=False)
        res = evaluate(BopDataset(a.dataset), read_results(csv), ("add",), results_path=csv, progress=False)
        add = res["objects"][str(a.obj)]["add"]
        rows.append({"minutes": minutes, "epochs": len(log), "train_s": log[-1]["seconds"],
                     "votes_ok": log[-1]["val_views"]["within_15deg_0.1d"], "add": add["accuracy"], "ci95": add["ci95"],
                     "n_gt": res["objects"][str(a.obj)]["n_gt"]})
        r = rows[-1]
        print(f"{minutes:5g} min: {r['epochs']:3d} epochs, {r['train_s']:6.0f} s, votes within 15 deg & 0.1 d "
              f"{100 * r['votes_ok']:5.1f} %, ADD(-S)@0.1d {100 * r['add']:5.1f} % "
              f"[{100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}] of {r['n_gt']}", flush=True)
    io.save_json(work / "minutes.json", rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    x = [r["train_s"] / 60 for r in rows]
    y = np.array([100 * r["add"] for r in rows])
    lo, hi = y - [100 * r["ci95"][0] for r in rows], [100 * r["ci95"][1] for r in rows] - y
    ax.errorbar(x, y, yerr=[lo, hi], fmt="o-", capsize=3, label="ADD(-S)@0.1d, 95 % CI")
    ax.plot(x, [100 * r["votes_ok"] for r in rows], "s--", label="validation votes within 15° & 0.1 d")
    ax.set_xlabel("training wall time (min, one core)")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(f"object {a.obj}, {Path(a.dataset).name} frames, GT masks")
    ax.legend(fontsize=8)
    out = Path(a.plot) if a.plot else work / "minutes.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
