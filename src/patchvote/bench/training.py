"""Stage 2, training: the benchmark's 3DPVNet configuration, the ablation variants, and training
them (reused when complete, resumed when interrupted)."""
from __future__ import annotations

import json
from pathlib import Path

from patchvote.bench.config import PAPER_NETWORK, PAPER_SUFFIX, TINY_TRAIN, BenchConfig, say
from patchvote.bop import io
from patchvote.config import Config
from patchvote.errors import ConfigError

__all__ = ["train_config", "ablation_configs", "train_seconds", "ensure_trained", "ensure_objectness", "last_validation"]


def train_config(cfg: BenchConfig) -> Config:
    """3DPVNet's configuration for the benchmark: the 'fast' preset (TINY_TRAIN with --tiny),
    ``epochs`` when given (Config.with_epochs)."""
    out = Config.preset("fast")
    if cfg.tiny:
        out = out.replace(**TINY_TRAIN)
    return out.with_epochs(cfg.epochs) if cfg.epochs else out


def ablation_configs(base: Config, k_sweep: tuple[int, ...]) -> tuple[dict[str, Config], dict[int, Config]]:
    """Table 4's variants (no neighbouring patches: k = 0 without fusion; concatenation; WNFF, with
    ``base``'s k), on ``base`` and on the paper's network at base's sizes and budget (``PAPER_NETWORK``);
    base without each of its additions to the paper (one vote per patch, no neighbour geometry); and
    the k sweep on base (WNFF with k neighbours; k = 0 is the no-fusion variant)."""
    def table4(cfg: Config, suffix: str) -> dict[str, Config]:
        return {f"k = 0 (no neighbouring patches){suffix}": cfg.replace(net={"fusion": "none"}, patch={"neighbours": 0}),
                f"concatenation{suffix}": cfg.replace(net={"fusion": "concat"}), f"WNFF{suffix}": cfg.replace(net={"fusion": "wnff"})}

    variants = {**table4(base, ""), **table4(base.replace(**PAPER_NETWORK), PAPER_SUFFIX),
                "WNFF, one vote per patch (M = 1)": base.replace(net={"fusion": "wnff", "hypotheses": 1}),
                "WNFF, no neighbour geometry": base.replace(net={"fusion": "wnff", "geometry": False})}
    none = variants["k = 0 (no neighbouring patches)"]
    sweep = {k: none if k == 0 else base.replace(net={"fusion": "wnff"}, patch={"neighbours": k}) for k in k_sweep}
    return variants, sweep


def train_seconds(folder: Path) -> float | None:
    """Training wall time from metrics.jsonl: each call logs cumulative seconds; a resumed call
    starts again from 0, so the segments' last values add up."""
    path = folder / "metrics.jsonl"
    if not path.exists():
        return None
    total, prev = 0.0, 0.0
    for line in path.read_text().splitlines():
        s = float(json.loads(line).get("seconds", 0.0))
        if s < prev:
            total += prev
        prev = s
    return total + prev


def ensure_trained(models: Path, obj_ids: tuple[int, ...], roots: dict[Path, Config], infos: dict, workers: int = 1) -> dict:
    """Train 3DPVNet for each object under each configuration, into its root (``roots``: root ->
    configuration), unless a complete checkpoint of it is there (an interrupted one is resumed),
    ``workers`` trainings at a time.
    Returns: root -> obj_id (str) -> {"folder", "epochs", "seconds", "reused", "validation"}."""
    from patchvote.train.catalog import TrainJob, train_jobs
    from patchvote.train.checkpoint import checkpoint_dir

    jobs, reused = [], {}
    for root, tcfg in roots.items():
        for o in obj_ids:
            cfg_file = checkpoint_dir(root, o) / "config.json"
            reused[root, o] = False
            if cfg_file.exists():
                meta = json.loads(cfg_file.read_text())
                if Config.from_dict(meta["config"]) != tcfg:
                    raise ConfigError(f"bench: {cfg_file} holds another configuration than the one asked for")
                reused[root, o] = meta["epoch"] >= tcfg.train.epochs - 1
            say(f"train obj {o}: " + ("reusing " if reused[root, o] else f"{tcfg.train.epochs} epochs into ") + str(checkpoint_dir(root, o)))
            if not reused[root, o]:
                label = f"train obj {o}" + (f" ({root.name})" if len(roots) > 1 else "")
                jobs.append(TrainJob(models / f"obj_{o:06d}.ply", o, infos[o], root, tcfg, label))
    for root in {j.out_root for j in jobs}:
        io.save_json(root / "bench_config.json", roots[root].to_dict())
    failed = [r for r in train_jobs(jobs, workers=workers, resume=True) if r.error]
    if failed:
        raise ConfigError(f"bench: training failed for object {failed[0].obj_id}: {failed[0].error}")
    return {root: {str(o): {"folder": str(checkpoint_dir(root, o)), "epochs": tcfg.train.epochs,
                            "seconds": train_seconds(checkpoint_dir(root, o)), "reused": reused[root, o],
                            "validation": last_validation(checkpoint_dir(root, o))} for o in obj_ids}
            for root, tcfg in roots.items()}


def _objectness_one(folder: str, scenes: int) -> None:
    """In a worker: one checkpoint's objectness head (patchvote.objectness.train_objectness)."""
    from patchvote.objectness import train_objectness
    from patchvote.workers import die_with_parent, use_threads

    die_with_parent()
    use_threads(1)
    train_objectness(folder, scenes, progress=False)


def ensure_objectness(trained: dict, scenes: int, workers: int = 1) -> None:
    """Give each checkpoint of ``trained`` (``ensure_trained``'s obj_id -> record, completed in place
    with "objectness": {"steps", "seconds", "auroc", "budget", "reused"}) its objectness head
    (patchvote.objectness, trained on ``scenes`` rendered scenes each), unless it has one trained so on
    its weights; ``workers`` at a time, in processes of one torch thread each, as the estimation's."""
    import multiprocessing as mp

    from patchvote.objectness import trained_head

    todo = [o for o, t in trained.items() if (trained_head(t["folder"]) or {}).get("budget") != f"{scenes} scenes"]
    for o in trained:
        say(f"objectness obj {o}: " + (f"{scenes} scenes into " if o in todo else "reusing ") + trained[o]["folder"])
    if todo:
        with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            pool.starmap(_objectness_one, [(trained[o]["folder"], scenes) for o in todo])
    for o, t in trained.items():
        t["objectness"] = {**trained_head(t["folder"]), "reused": o not in todo}


def last_validation(folder: Path) -> dict:
    """The last epoch's validation of the votes on held-out rendered views (metrics.jsonl), {} if none."""
    path = folder / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return json.loads(lines[-1]).get("val_views") or {} if lines else {}
