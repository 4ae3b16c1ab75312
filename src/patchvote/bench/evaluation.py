"""Stages 3 and 4, estimation and evaluation: each method on each run's frames (resumable), scored
with ADD(-S), F1 and BOP19 AR, and the numbers the report shows."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from patchvote.bench.config import config_hash, say, training_record
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.config import Config

__all__ = ["method_hash", "estimate_and_evaluate", "summary", "compare"]


EVAL_FORMAT = 3  # what an evaluation file holds; one of another format is evaluated again (2: the hits, 3: the scores)


def method_hash(method: str, tcfg: Config | None, settings: tuple[str, ...] = ()) -> str:
    """What names a method's results in the bench's caches: the configuration it runs (``settings``
    applied; the classic forms run none of the back-end's stages, only its score) and, for 3DPVNet's,
    the training."""
    from patchvote.methods import uses_checkpoints
    from patchvote.runner import classic_sections, method_config

    config = dataclasses.asdict(method_config(method, settings))
    for name in classic_sections(method) - {"verify"}:
        config.pop(name)
    return config_hash({"train": training_record(tcfg), "estimator": config} if uses_checkpoints(method) else config)


def _percentile(x: list[float], q: float) -> float | None:
    return float(np.percentile(x, q)) if x else None


def estimate_and_evaluate(name: str, root: Path, method: str, source: str, obj_ids: tuple[int, ...], csv: Path,
                          metrics: tuple[str, ...], workers: int, masks: str = "gt", settings: tuple[str, ...] = ()) -> dict:
    """Estimate (resuming ``csv``; ``masks`` as ``patchvote estimate --masks``) and evaluate (reusing
    ``csv.eval.json`` while the CSV and EVAL_FORMAT are unchanged). Returns: the evaluation dict with ``times``
    (per-target seconds), ``stage_times`` (stage -> each target's seconds in it) and ``code`` (the
    fingerprint of the code that estimated the CSV) added."""
    from patchvote import metrics as M
    from patchvote.bop.results import read_results
    from patchvote.runner import MethodSpec, estimate_dataset, read_timings
    from patchvote.train.checkpoint import file_sha256

    import torch

    say(f"estimate {method} on {name} ({', '.join(map(str, obj_ids))}) -> {csv}")
    s = estimate_dataset(root, MethodSpec(method, source, obj_ids, settings), masks, csv, workers=workers, progress=True)
    if s.skips:
        say(f"  {len(s.skips)} targets without a pose (e.g. {s.skips[0][2].reason})")
    eval_path = csv.with_name(csv.name + f".eval-{'-'.join(metrics)}.json")
    sha = file_sha256(csv)
    result = json.loads(eval_path.read_text()) if eval_path.exists() else None
    if result is None or result.get("csv_sha256") != sha or result.get("format") != EVAL_FORMAT:
        say(f"evaluate {method} on {name} ({', '.join(metrics)})")
        result = M.evaluate(BopDataset(root), read_results(csv), metrics, results_path=csv, progress=True)
        result["csv_sha256"], result["format"] = sha, EVAL_FORMAT
        io.save_json(eval_path, result)
    timings = read_timings(csv)
    wanted = set(obj_ids)
    result["torch_threads"] = torch.get_num_threads() if workers == 1 else None  # worker processes use 1
    result["code"] = s.run.get("code")
    result["times"] = {str(o): [t["seconds"] for ts in timings.values() for t in ts if t["obj_id"] == o and t["seconds"] is not None]
                       for o in sorted(wanted)}
    stages: dict[str, list[float]] = {}
    for t in (t for ts in timings.values() for t in ts if t["obj_id"] in wanted):
        for stage, seconds in (t.get("stages") or {}).items():
            stages.setdefault(stage, []).append(seconds)
    result["stage_times"] = stages
    return result


def summary(result: dict) -> dict:
    """The table's numbers of one (dataset, method), pooled over every ground truth (``all``), with
    95 % Wilson intervals, and per object; the score's separation of right and wrong estimates
    (``score``) and every estimate's [score, right] (``scored``); the median seconds of each stage
    over the targets (``stage_median_s``); fractions; times in seconds."""
    pooled = result["all"]
    times = [t for ts in result["times"].values() for t in ts]
    bop = pooled.get("bop") or {}
    add, f1 = pooled.get("add") or {}, (pooled.get("f1") or {}) if result.get("multi_instance") else {}

    def obj(v: dict, o: str) -> dict:
        a, f = v.get("add") or {}, v.get("f1") or {}
        return {"add": a.get("accuracy"), "add_ci": a.get("ci95"), "ar": (v.get("bop") or {}).get("ar"),
                "f1": f.get("f1"), "recall": f.get("recall"), "recall_ci": f.get("recall_ci95"),
                "precision": f.get("precision"), "precision_ci": f.get("precision_ci95"), "n_gt": v["n_gt"], "time_median_s": _percentile(result["times"].get(o, []), 50)}

    return {"add": add.get("accuracy"), "add_ci": add.get("ci95"), "add_auc": add.get("auc"), "add_hits": add.get("hits"),
            "n_gt": pooled["n_gt"],
            "f1": f1.get("f1"), "precision_ci": f1.get("precision_ci95"), "recall_ci": f1.get("recall_ci95"),
            "ar_vsd": bop.get("ar_vsd"), "ar_mssd": bop.get("ar_mssd"), "ar_mspd": bop.get("ar_mspd"), "ar": bop.get("ar"),
            "score": {k: v for k, v in (pooled.get("score") or {}).items() if k != "scored"},
            "scored": (pooled.get("score") or {}).get("scored", []),
            "time_median_s": _percentile(times, 50), "time_p95_s": _percentile(times, 95), "timed_targets": len(times),
            "stage_median_s": {k: _percentile(v, 50) for k, v in result.get("stage_times", {}).items()},
            "per_object": {o: obj(v, o) for o, v in result["objects"].items() if o in result["times"]}}


def compare(ours: dict, base: dict) -> dict:
    """3DPVNet against a baseline: speed-up (baseline median time / ours), differences (ours -
    baseline) of each accuracy figure, fractions, and ``add_paired``: the ground truths only ours /
    only the baseline gets right under ADD(-S), with the McNemar p (metrics.mcnemar)."""
    from patchvote.metrics import mcnemar

    out = {"speedup": base["time_median_s"] / ours["time_median_s"]
           if ours["time_median_s"] and base["time_median_s"] is not None else None}
    for k in ("add", "f1", "ar"):
        out[f"{k}_diff"] = ours[k] - base[k] if ours[k] is not None and base[k] is not None else None
    out["add_paired"] = (mcnemar(ours["add_hits"], base["add_hits"])
                         if ours.get("add_hits") is not None and base.get("add_hits") is not None else None)
    return out
