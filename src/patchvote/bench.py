"""``patchvote bench``: 3DPVNet against the PPF and FPFH baselines on the same synthetic frames, and
the paper's ablations (Table 4: no neighbouring patches, concatenation, WNFF; Fig. 5: the k sweep).

Stages, each reused when its output is present and complete, so a killed run resumes:

1. Data (``OUT/data/{lm,lmo,bin}``, :func:`patchvote.synth.scenes.generate_dataset`):
   - ``lm``: LineMOD-style, unoccluded: the objects on a table with two distractors, seen from above
     (elevation 45-85 deg); only targets at least ``LM_MIN_VISIB`` visible are kept.
   - ``lmo``: LM-O-style, occluded: every model of the folder together, with the real poses of a BOP
     ``scene_gt.json`` (LM-O test scene 2) when there is one (``--layout lmo-gt``), else a random
     cluttered layout, plus distractors.
   - ``bin``: bin-picking style: ``BIN_INSTANCES`` copies of the first object and two distractors.
     It is estimated twice: with each instance's own mask (``bin``), and with one mask per object and
     image, the union of its instances' visible masks (``bin-merged``, ``OUT/data/bin/merged_masks.json``):
     the paper's semantic segmentation, where the votes must separate the instances.
   The targets (``test_targets_bop19.json``) are restricted to the benchmarked objects; the generator's
   own list is kept as ``test_targets_all.json``.
2. Training (``OUT/checkpoints/CONFIG_HASH/obj_XXXXXX``): 3DPVNet per object, resumed or reused,
   ``workers`` objects at a time.
3. Estimation (``OUT/results/DATASET/METHOD-HASH/METHOD_DATASET-test.csv``, GT visible masks), with
   the runner's per-target timings; HASH names the method's configuration.
4. Evaluation (``…csv.eval.json``, reused while the CSV is unchanged): ADD(-S)@0.1d, F1, BOP19 AR,
   each accuracy with its 95 % Wilson interval.
5. Report: the table pooled over every ground truth, the table per object, ``OUT/results.json``
   (every number), PNG plots, and the page ``results_md`` when asked for.

Time per object: the wall time of one target (cutting its cloud from the mask and estimating it),
seconds, from the runner's ``.timings.jsonl``.
"""
from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import platform
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset, visible_counts
from patchvote.config import Config
from patchvote.errors import ConfigError

__all__ = ["BenchConfig", "TINY_TRAIN", "LM_MIN_VISIB", "BIN_INSTANCES", "run_bench", "format_bench_table",
           "dataset_configs", "train_config", "ablation_configs", "machine_info"]

# What is estimated: (name, dataset, masks); "merged" = one mask per object and image.
RUNS = (("lm", "lm", "gt"), ("lmo", "lmo", "gt"), ("bin", "bin", "gt"), ("bin-merged", "bin", "merged"))
DATASET_TITLES = {"lm": "LM-style (unoccluded)", "lmo": "LM-O-style (occluded)", "bin": "bin-picking (multi-instance)",
                  "bin-merged": "bin-picking, one mask for all instances"}
METHODS = ("3dpvnet", "ppf", "fpfh")
BASELINES = ("ppf", "fpfh")
LM_MIN_VISIB = 0.9
BIN_INSTANCES = 5
IMAGES_PER_SCENE = 4
K_SWEEP = (0, 4, 8, 12)
# The paper's Table 4 (ADD on LineMOD, real images, 600 epochs), for the page's comparison.
PAPER_TABLE4 = {"k = 0 (no neighbouring patches)": 0.634, "concatenation": 0.846, "WNFF": 0.955}
# The paper's network at the fast preset's sizes and budget: no neighbour geometry, one axis-angle
# vote per patch, k = 8.
PAPER_NETWORK = {"net": {"geometry": False, "hypotheses": 1, "rotation": "axis-angle"}, "patch": {"neighbours": 8}}
PAPER_SUFFIX = ", paper's network"
# The tiny configuration of --tiny (the test suite): a small network trained for a moment.
TINY_TRAIN = dict(patch={"radius": 0.3, "points": 32, "patches": 24, "neighbours": 4},
                  net={"backbone": (16, 32), "head": (64, 32)},
                  data={"views": 8, "distance_mm": (500.0, 700.0)},
                  train={"epochs": 1, "lr_steps": (100,)})


@dataclass(frozen=True)
class BenchConfig:
    """What ``patchvote bench`` measures.

    models: BOP models folder (obj_XXXXXX.ply + models_info.json); out: the work folder; objects: the
    object ids to benchmark (None: 1, 6, 10 when present, else the first three); frames: images per
    dataset; epochs: 3DPVNet training epochs (None: the preset's); methods: of 3dpvnet, ppf, fpfh;
    ablations: also run Table 4 and the k sweep (on ``lmo``, object ``ablation_object``, default the
    first of ``objects``); k_sweep: the k values (None: K_SWEEP, or 0 and the
    configured k with ``tiny``); tiny: the tiny training configuration
    (TINY_TRAIN); results_md: the page to write (None: OUT/RESULTS.md); scene_gt: a BOP scene_gt.json for the
    ``lmo`` layout (None: MODELS/../test/000002/scene_gt.json when it exists); workers: estimation
    processes; seed: data seed.
    """

    models: str
    out: str
    objects: tuple[int, ...] | None = None
    frames: int = 50
    epochs: int | None = None
    methods: tuple[str, ...] = METHODS
    ablations: bool = False
    k_sweep: tuple[int, ...] | None = None
    ablation_object: int | None = None
    tiny: bool = False
    results_md: str | None = None
    scene_gt: str | None = None
    workers: int = 1
    seed: int = 0

    def check(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"bench: --frames must be >= 1, got {self.frames}")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"bench: --epochs must be >= 1, got {self.epochs}")
        if not self.methods or set(self.methods) - set(METHODS):
            raise ConfigError(f"bench: --methods: expected some of {','.join(METHODS)}, got {','.join(self.methods) or 'none'}")
        if self.k_sweep is not None and (not self.k_sweep or any(k < 0 for k in self.k_sweep)):
            raise ConfigError(f"bench: --k-sweep values must be >= 0, got {self.k_sweep}")
        if self.workers < 1:
            raise ConfigError(f"bench: --workers must be >= 1, got {self.workers}")


def _say(text: str) -> None:
    print(f"[bench] {text}", flush=True)


def _hash(obj) -> str:
    """A short, stable hash of a JSON-able value (dataclasses included)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


# --------------------------------------------------------------------------------------------- data
def _model_ids(models: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in models.glob("obj_*.ply") if p.stem.split("_")[1].isdigit())


def _objects(cfg: BenchConfig, available: list[int]) -> tuple[int, ...]:
    if cfg.objects:
        unknown = sorted(set(cfg.objects) - set(available))
        if unknown:
            raise ConfigError(f"bench: --objects {unknown} not in {cfg.models} (it has {available})")
        return tuple(cfg.objects)
    if cfg.tiny:
        return tuple(available[:1])
    default = [o for o in (1, 6, 10) if o in available]
    return tuple(default or available[:3])


def _scene_gt(cfg: BenchConfig) -> Path | None:
    if cfg.scene_gt:
        path = Path(cfg.scene_gt)
        if not path.is_file():
            raise ConfigError(f"bench: --scene-gt {path} not found")
        return path
    path = Path(cfg.models).resolve().parent / "test" / "000002" / "scene_gt.json"
    return path if path.is_file() else None


def dataset_configs(cfg: BenchConfig, obj_ids: tuple[int, ...], available: list[int], scene_gt: Path | None) -> dict:
    """The SynthConfig of each dataset (see the module docstring), ``frames`` images each."""
    from patchvote.synth.scenes import SynthConfig

    scenes = math.ceil(cfg.frames / IMAGES_PER_SCENE)
    images = math.ceil(cfg.frames / scenes)
    common = dict(scenes=scenes, images=images, seed=cfg.seed, noise="structured-light")
    lm = SynthConfig(objects=obj_ids, instances=1, distractors=2, elevation_deg=(45.0, 85.0),
                     distance_mm=(500.0, 1100.0), **common)
    if scene_gt is not None:
        gt_ids = {g.obj_id for lst in io.load_scene_gt(scene_gt).values() for g in lst}
        lmo = SynthConfig(scenes=1, images=cfg.frames, objects=tuple(o for o in available if o in gt_ids),
                          layout="lmo-gt", layout_file=str(scene_gt), distractors=3, seed=cfg.seed, noise="structured-light")
    else:
        lmo = SynthConfig(objects=tuple(available), instances=1, distractors=4, elevation_deg=(15.0, 45.0),
                          distance_mm=(500.0, 1100.0), **common)
    binp = SynthConfig(objects=obj_ids[:1], instances=3 if cfg.tiny else BIN_INSTANCES, distractors=2,
                       elevation_deg=(60.0, 90.0), distance_mm=(500.0, 900.0), **common)
    return {"lm": lm, "lmo": lmo, "bin": binp}


def _restrict_targets(root: Path, obj_ids: tuple[int, ...], min_visib: float | None) -> list[dict[str, int]]:
    """Rewrite ROOT/test_targets_bop19.json from test_targets_all.json: the targets of ``obj_ids``,
    and, with ``min_visib``, only the instances at least that visible (inst_count recounted)."""
    all_path = root / "test_targets_all.json"
    if not all_path.exists():
        io.save_test_targets(all_path, io.load_test_targets(root / "test_targets_bop19.json"))
    ds = BopDataset(root)
    keep, cache = [], {}
    for t in io.load_test_targets(all_path):
        if t["obj_id"] not in obj_ids:
            continue
        if min_visib is not None:
            s = t["scene_id"]
            if s not in cache:
                cache = {s: (ds.scene_gt(s), ds.scene_gt_info(s))}
            gts, infos = cache[s]
            n = visible_counts(gts[t["im_id"]], infos[t["im_id"]], min_visib).get(t["obj_id"], 0)
            if n == 0:
                continue
            t = {**t, "inst_count": n}
        keep.append(t)
    io.save_test_targets(root / "test_targets_bop19.json", keep)
    return keep


def _visibility(root: Path, targets: list[dict[str, int]]) -> dict:
    """visib_fract of the targets' ground truths: mean, min, and their number."""
    ds = BopDataset(root)
    fr, cache = [], {}
    for t in targets:
        s = t["scene_id"]
        if s not in cache:
            cache = {s: (ds.scene_gt(s), ds.scene_gt_info(s))}
        gts, infos = cache[s]
        fr += [i.visib_fract for g, i in zip(gts[t["im_id"]], infos[t["im_id"]]) if g.obj_id == t["obj_id"]]
    return {"gt": len(fr), "visib_mean": float(np.mean(fr)) if fr else None, "visib_min": float(np.min(fr)) if fr else None}


def make_datasets(cfg: BenchConfig, obj_ids: tuple[int, ...], available: list[int]) -> dict:
    """Generate (or reuse) the three datasets. Returns: name -> record (path, config, targets...)."""
    from patchvote.synth.scenes import _config_json, generate_dataset

    models = Path(cfg.models)
    out = {}
    for name, synth in dataset_configs(cfg, obj_ids, available, _scene_gt(cfg)).items():
        root = Path(cfg.out) / "data" / name
        done = root / "synth_config.json"
        if done.exists():
            if json.loads(done.read_text()) != _config_json(synth, models):
                raise ConfigError(f"bench: {root} was generated with other options; delete it or choose another --out")
            _say(f"data {name}: reusing {root}")
        else:
            _say(f"data {name}: generating {synth.scenes * synth.images} images ({DATASET_TITLES[name]})")
            generate_dataset(models, root, synth)
        targets = _restrict_targets(root, obj_ids, LM_MIN_VISIB if name == "lm" else None)
        images = {(t["scene_id"], t["im_id"]) for t in targets}
        out[name] = {"path": str(root), "title": DATASET_TITLES[name], "synth": _config_json(synth, models),
                     "images": len(images), "targets": len(targets), "instances": sum(t["inst_count"] for t in targets),
                     **_visibility(root, targets)}
        if not targets:
            raise ConfigError(f"bench: dataset {name} has no target of the objects {list(obj_ids)}; raise --frames")
    return out


def merged_masks(root: Path, obj_ids: tuple[int, ...]) -> Path:
    """Write (or reuse) ROOT/merged_masks.json: for each target image and object, one segmentation
    that is the union of the visible masks of all its instances (score 1), as a semantic segmentation
    network gives. Returns: the file."""
    from patchvote.segment.coco import Segmentation, write_segmentations

    path = root / "merged_masks.json"
    if path.exists():
        return path
    ds = BopDataset(root)
    segs = []
    for t in io.load_test_targets(root / "test_targets_bop19.json"):
        if t["obj_id"] not in obj_ids:
            continue
        frame = ds.frame(t["scene_id"], t["im_id"], load_rgb=False, load_masks=True)
        masks = [i.mask_visib for i in frame.instances if i.obj_id == t["obj_id"] and i.mask_visib is not None]
        if masks:
            segs.append(Segmentation.from_mask(t["scene_id"], t["im_id"], t["obj_id"], 1.0, np.logical_or.reduce(masks)))
    write_segmentations(path, segs)
    return path


# ------------------------------------------------------------------------------------------ training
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


def _train_seconds(folder: Path) -> float | None:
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


def ensure_trained(models: Path, obj_ids: tuple[int, ...], root: Path, tcfg: Config, infos: dict, workers: int = 1) -> dict:
    """Train 3DPVNet for each object into ``root`` unless a complete checkpoint of ``tcfg`` is there
    (an interrupted one is resumed), ``workers`` objects at a time.
    Returns: obj_id (str) -> {"folder", "epochs", "seconds", "reused"}."""
    from patchvote.train.catalog import train_objects
    from patchvote.train.checkpoint import checkpoint_dir

    reused = {}
    for o in obj_ids:
        cfg_file = checkpoint_dir(root, o) / "config.json"
        reused[o] = False
        if cfg_file.exists():
            meta = json.loads(cfg_file.read_text())
            if Config.from_dict(meta["config"]) != tcfg:
                raise ConfigError(f"bench: {cfg_file} holds another configuration than the one asked for")
            reused[o] = meta["epoch"] >= tcfg.train.epochs - 1
    todo = [o for o in obj_ids if not reused[o]]
    for o in obj_ids:
        _say(f"train obj {o}: " + ("reusing " if reused[o] else f"{tcfg.train.epochs} epochs into ") + str(checkpoint_dir(root, o)))
    if todo:
        io.save_json(root / "bench_config.json", tcfg.to_dict())
        failed = [r for r in train_objects(models, infos, todo, root, tcfg, workers=workers, resume=True) if r.error]
        if failed:
            raise ConfigError(f"bench: training failed for object {failed[0].obj_id}: {failed[0].error}")
    return {str(o): {"folder": str(checkpoint_dir(root, o)), "epochs": tcfg.train.epochs,
                     "seconds": _train_seconds(checkpoint_dir(root, o)), "reused": reused[o]} for o in obj_ids}


# ---------------------------------------------------------------------------------------- estimation
def _method_hash(method: str, tcfg: Config | None) -> str:
    if method == "3dpvnet":
        from patchvote.estimate import EstimatorConfig

        return _hash({"train": tcfg.to_dict(), "estimator": dataclasses.asdict(EstimatorConfig())})
    if method == "ppf":
        from patchvote.baselines.ppf import PPFConfig

        return _hash(PPFConfig())
    from patchvote.baselines.fpfh import FPFHConfig

    return _hash(FPFHConfig())


def _percentile(x: list[float], q: float) -> float | None:
    return float(np.percentile(x, q)) if x else None


def estimate_and_evaluate(name: str, root: Path, method: str, source: str, obj_ids: tuple[int, ...], csv: Path,
                          metrics: tuple[str, ...], workers: int, masks: str = "gt") -> dict:
    """Estimate (resuming ``csv``; ``masks`` as ``patchvote estimate --masks``) and evaluate (reusing
    ``csv.eval.json`` while the CSV is unchanged). Returns: the evaluation dict with ``times``
    (per-target seconds) added."""
    from patchvote import metrics as M
    from patchvote.bop.results import read_results
    from patchvote.runner import MethodSpec, estimate_dataset, read_timings
    from patchvote.train.checkpoint import file_sha256

    import torch

    _say(f"estimate {method} on {name} ({', '.join(map(str, obj_ids))}) -> {csv}")
    s = estimate_dataset(root, MethodSpec(method, source, obj_ids), masks, csv, workers=workers, progress=True)
    if s.skips:
        _say(f"  {len(s.skips)} targets without a pose (e.g. {s.skips[0][2].reason})")
    eval_path = csv.with_name(csv.name + f".eval-{'-'.join(metrics)}.json")
    sha = file_sha256(csv)
    result = json.loads(eval_path.read_text()) if eval_path.exists() else None
    if result is None or result.get("csv_sha256") != sha:
        _say(f"evaluate {method} on {name} ({', '.join(metrics)})")
        result = M.evaluate(BopDataset(root), read_results(csv), metrics, results_path=csv, progress=True)
        result["csv_sha256"] = sha
        io.save_json(eval_path, result)
    timings = read_timings(csv)
    wanted = set(obj_ids)
    result["torch_threads"] = torch.get_num_threads() if workers == 1 else None  # worker processes use 1
    result["times"] = {str(o): [t["seconds"] for ts in timings.values() for t in ts if t["obj_id"] == o] for o in sorted(wanted)}
    return result


def _summary(result: dict) -> dict:
    """The table's numbers of one (dataset, method), pooled over every ground truth (``all``), with
    95 % Wilson intervals, and per object; fractions; times in seconds."""
    pooled = result["all"]
    times = [t for ts in result["times"].values() for t in ts]
    bop = pooled.get("bop") or {}
    add, f1 = pooled.get("add") or {}, (pooled.get("f1") or {}) if result.get("multi_instance") else {}

    def obj(v: dict, o: str) -> dict:
        a, f = v.get("add") or {}, v.get("f1") or {}
        return {"add": a.get("accuracy"), "add_ci": a.get("ci95"), "ar": (v.get("bop") or {}).get("ar"),
                "f1": f.get("f1"), "recall": f.get("recall"), "recall_ci": f.get("recall_ci95"),
                "precision": f.get("precision"), "precision_ci": f.get("precision_ci95"), "n_gt": v["n_gt"], "time_median_s": _percentile(result["times"].get(o, []), 50)}

    return {"add": add.get("accuracy"), "add_ci": add.get("ci95"), "add_auc": add.get("auc"), "n_gt": pooled["n_gt"],
            "f1": f1.get("f1"), "precision_ci": f1.get("precision_ci95"), "recall_ci": f1.get("recall_ci95"),
            "ar_vsd": bop.get("ar_vsd"), "ar_mssd": bop.get("ar_mssd"), "ar_mspd": bop.get("ar_mspd"), "ar": bop.get("ar"),
            "time_median_s": _percentile(times, 50), "time_p95_s": _percentile(times, 95), "timed_targets": len(times),
            "per_object": {o: obj(v, o) for o, v in result["objects"].items() if o in result["times"]}}


def _compare(ours: dict, base: dict) -> dict:
    """3DPVNet against a baseline: speed-up (baseline median time / ours) and differences (ours -
    baseline) of each accuracy figure, fractions."""
    out = {"speedup": base["time_median_s"] / ours["time_median_s"]
           if ours["time_median_s"] and base["time_median_s"] is not None else None}
    for k in ("add", "f1", "ar"):
        out[f"{k}_diff"] = ours[k] - base[k] if ours[k] is not None and base[k] is not None else None
    return out


# -------------------------------------------------------------------------------------------- report
def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _ci(x, ci) -> str:
    """A percentage and its interval: '83.2 [78.1-87.4]'."""
    return _pct(x) if x is None or ci is None else f"{100 * x:.1f} [{100 * ci[0]:.1f}-{100 * ci[1]:.1f}]"


def _ms(x) -> str:
    return "-" if x is None else f"{1000 * x:.0f}"


def _secs(x) -> str:
    return "-" if x is None else f"{x:.0f}"


def _table_rows(results: dict) -> tuple[list[str], list[list[str]]]:
    head = ["dataset", "method", "ADD(-S)@0.1d [95% CI]", "F1", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "t med ms", "t p95 ms",
            "3DPVNet speed-up", "3DPVNet dADD", "3DPVNet dAR"]
    rows = []
    for ds, methods in results["results"].items():
        for m, s in methods.items():
            c = results["comparison"].get(ds, {}).get(m, {})
            diff = (lambda k: "-" if c.get(k) is None else f"{100 * c[k]:+.1f}")
            rows.append([ds, m, _ci(s["add"], s.get("add_ci")), _pct(s["f1"]), _pct(s["ar_vsd"]), _pct(s["ar_mssd"]), _pct(s["ar_mspd"]),
                         _pct(s["ar"]), _ms(s["time_median_s"]), _ms(s["time_p95_s"]),
                         "-" if c.get("speedup") is None else f"{c['speedup']:.1f}x", diff("add_diff"), diff("ar_diff")])
    return head, rows


def _object_rows(results: dict) -> tuple[list[str], list[list[str]]]:
    methods = [m for m in METHODS if any(m in r for r in results["results"].values())]
    head = ["dataset", "object", "n_gt"] + [f"{m} {k}" for m in methods for k in ("ADD(-S) / F1 [95% CI]", "AR")]
    rows = []
    for ds, by_method in results["results"].items():
        objs = sorted({o for s in by_method.values() for o in s["per_object"]}, key=int)
        for o in objs:
            cells = [ds, o, str(next(s["per_object"][o]["n_gt"] for s in by_method.values() if o in s["per_object"]))]
            for m in methods:
                v = by_method.get(m, {}).get("per_object", {}).get(o)
                if v is None:
                    cells += ["-", "-"]
                elif v["f1"] is not None and ds.startswith("bin"):  # F1, with the recall's interval
                    cells += [f"F1 {_pct(v['f1'])}, recall {_ci(v['recall'], v['recall_ci'])}", _pct(v["ar"])]
                else:
                    cells += [_ci(v["add"], v["add_ci"]), _pct(v["ar"])]
            rows.append(cells)
    return head, rows


def _format(head: list[str], rows: list[list[str]], markdown: bool) -> str:
    if markdown:
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def format_bench_table(results: dict, markdown: bool = False) -> str:
    """The side-by-side table of a bench ``results`` dict: per dataset and method, accuracies in
    percent pooled over every ground truth (ADD(-S) with its 95 % Wilson interval), median and p95
    time per object in ms, and on each baseline's row 3DPVNet's speed-up (baseline time / 3DPVNet
    time) and accuracy differences (3DPVNet - baseline, points)."""
    return _format(*_table_rows(results), markdown)


def format_object_table(results: dict, markdown: bool = False) -> str:
    """The per-object table: for each dataset and object, each method's ADD(-S) accuracy (F1 on the
    bin-picking runs, with the recall's interval) and AR, percent, with 95 % Wilson intervals."""
    return _format(*_object_rows(results), markdown)


def machine_info() -> dict:
    """CPU model (/proc/cpuinfo), logical cores, torch threads, platform, torch version."""
    import torch

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__}


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    io.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    plt.close(fig)


def make_plots(results: dict, folder: Path) -> list[Path]:
    """PNG plots of a bench result: accuracy and time per method per dataset; the ablation bars; ADD
    and training time against k. Returns: the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    datasets = list(results["results"])
    methods = [m for m in METHODS if any(m in results["results"][d] for d in datasets)]
    x = np.arange(len(datasets))
    w = 0.8 / max(len(methods), 1)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, key, title in ((axes[0], "add", "ADD(-S) accuracy at 0.1 d (%)"), (axes[1], "ar", "BOP19 AR (%)")):
        for i, m in enumerate(methods):
            vals = [100 * (results["results"][d].get(m, {}).get(key) or 0.0) for d in datasets]
            ax.bar(x + (i - (len(methods) - 1) / 2) * w, vals, w, label=m)
        ax.set_xticks(x, [DATASET_TITLES[d].replace(" (", "\n(") for d in datasets], fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(title)
    axes[0].legend(loc="upper left", fontsize=8, framealpha=0.8)
    out.append(folder / "bench_accuracy.png")
    _savefig(fig, out[-1])

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for i, m in enumerate(methods):
        med = [results["results"][d].get(m, {}).get("time_median_s") or 0.0 for d in datasets]
        p95 = [results["results"][d].get(m, {}).get("time_p95_s") or 0.0 for d in datasets]
        ax.bar(x + (i - (len(methods) - 1) / 2) * w, 1000 * np.array(med), w, label=m,
               yerr=[np.zeros(len(med)), 1000 * (np.array(p95) - np.array(med))], capsize=3)
    ax.set_xticks(x, [DATASET_TITLES[d].replace(" (", "\n(") for d in datasets], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("time per object (ms): median, bar to p95")
    ax.legend(fontsize=8, framealpha=0.8)
    out.append(folder / "bench_time.png")
    _savefig(fig, out[-1])

    abl = results.get("ablations")
    if abl:
        names = list(abl["variants"])
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.bar(range(len(names)), [100 * (abl["variants"][n]["add"] or 0.0) for n in names], color="tab:blue")
        ax.set_xticks(range(len(names)), [n.replace(" (", "\n(") for n in names], fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("ADD(-S) accuracy at 0.1 d (%)")
        ax.set_title(f"Ablation: object {abl['object']}, {DATASET_TITLES[abl['dataset']]}")
        out.append(folder / "bench_ablation.png")
        _savefig(fig, out[-1])

        ks = [r["k"] for r in abl["k_sweep"]]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(ks, [100 * (r["add"] or 0.0) for r in abl["k_sweep"]], "o-", color="tab:blue")
        ax.set_ylim(0, 100)
        ax.set_xlabel("k (neighbouring patches)")
        ax.set_ylabel("ADD(-S) accuracy at 0.1 d (%)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(ks, [(r["train_seconds"] or 0.0) / 60 for r in abl["k_sweep"]], "s--", color="tab:red")
        ax2.set_ylabel("training time (min)", color="tab:red")
        ax.set_title(f"k sweep: object {abl['object']}, {DATASET_TITLES[abl['dataset']]}")
        out.append(folder / "bench_k_sweep.png")
        _savefig(fig, out[-1])
    return out


def _estimation_threads(results: dict) -> str:
    found = sorted({s["torch_threads"] for m in results["results"].values() for s in m.values() if s.get("torch_threads")})
    return "/".join(map(str, found)) or "?"


def write_results_md(results: dict, plots: list[Path], path: Path) -> Path:
    """The RESULTS.md page: command, machine, date, the data, the table, ablations and the figures
    (copied to PATH's folder/img/PAGE/, so that two pages in one folder keep their own figures)."""
    img = path.parent / "img" / path.stem
    img.mkdir(parents=True, exist_ok=True)
    links = []
    for p in plots:
        shutil.copyfile(p, img / p.name)
        links.append(f"![{p.stem}](img/{path.stem}/{p.name})")
    m, c = results["machine"], results["config"]
    ablations_only = results.get("ablations") and list(results["config"]["methods"]) == ["3dpvnet"]
    title = ("Ablations: the paper's Table 4 and Fig. 5, and this project's additions" if ablations_only
             else "Results: 3DPVNet against the PPF and FPFH baselines")
    lines = [
        f"# {title}", "",
        f"Measured by `patchvote bench` on {results['date']}.", "",
        "```", results["command"], "```", "",
        f"Machine: {m['cpu']}, {m['cores']} logical cores, torch {m['torch']} with {m['torch_threads']} threads, "
        f"{m['platform']}, Python {m['python']}. Wall time of this invocation: {results['wall_seconds'] / 60:.1f} min "
        "(stages reused from an earlier invocation not counted).", "",
        "## Data", "",
        f"Synthetic BOP datasets rendered from the models in `{c['models']}` (depth with structured-light noise), "
        f"objects {', '.join(map(str, results['objects']))}. Every method gets the same frames and the same ground-truth "
        "visible masks, so the table compares pose estimation alone.", "",
        "| dataset | images | targets | GT instances | mean visib. | min visib. | how |", "|---|---|---|---|---|---|---|",
    ]
    how = {"lm": f"objects on a table, 2 distractors, camera 45-85 deg above it; only targets >= {LM_MIN_VISIB:g} visible",
           "lmo": "all models together with the real LM-O test scene 2 poses, 3 distractors"
           if results["datasets"]["lmo"]["synth"]["layout"] == "lmo-gt" else "all models together in a random cluttered layout, 4 distractors",
           "bin": f"{results['datasets']['bin']['synth']['instances']} instances of object {results['objects'][0]}, 2 distractors, "
                  "camera 60-90 deg; estimated with each instance's mask (bin) and with one mask for all (bin-merged)"}
    for name, d in results["datasets"].items():
        lines.append(f"| {d['title']} | {d['images']} | {d['targets']} | {d['gt']} | {_pct(d['visib_mean'])} % | "
                     f"{_pct(d['visib_min'])} % | {how[name]} |")
    tr = results["training"]
    lines += ["", "## 3DPVNet against the baselines", "",
              "Accuracies in percent (mean over objects); ADD(-S) accuracy at 0.1·d; F1 on the multi-instance dataset "
              "(estimates matched greedily by score under ADD(-S) < 0.1·d); BOP19 AR and its VSD/MSSD/MSPD parts. Time per "
              "object: wall time of one target (cloud cut from its mask + estimation), median and 95th percentile. On a "
              "baseline's row: 3DPVNet's speed-up (baseline median time / 3DPVNet's) and its accuracy differences "
              "(3DPVNet − baseline, points).", "",
              format_bench_table(results, markdown=True), "",
              "### Per object", "",
              "ADD(-S) accuracy at 0.1·d with its 95 % Wilson interval (F1 and the recall's interval on the "
              "bin-picking runs) and BOP19 AR, percent.", "",
              format_object_table(results, markdown=True), ""]
    if tr.get("main"):
        secs = [t["seconds"] for t in tr["main"].values() if t["seconds"] is not None]
        lines += [f"3DPVNet training: {tr['epochs']} epochs per object, {np.mean(secs) / 60:.1f} min per object on average "
                  "(from the CAD model alone).", ""]
    abl = results.get("ablations")
    if abl:
        lines += ["## Ablations (paper Table 4 and Fig. 5)", "",
                  f"Object {abl['object']} on the {DATASET_TITLES[abl['dataset']]} dataset; each variant trained as above. "
                  "Table 4's three variants on this project's default network and on the paper's network (no neighbour "
                  "geometry, one axis-angle vote per patch, at the same sizes and training budget), and the default "
                  "without each of its additions. ADD(-S) with its 95 % Wilson interval. "
                  "The paper's figures (Table 4) are the mean ADD over the 13 LineMOD objects on real images after 600 "
                  "epochs: a different dataset, object set and training budget, given for the trend only.", "",
                  "| variant | ADD(-S)@0.1d [95% CI] | training s | paper ADD |", "|---|---|---|---|"]
        lines += [f"| {n} | {_ci(v['add'], v.get('add_ci'))} | {_secs(v['train_seconds'])} | "
                  f"{_pct(PAPER_TABLE4.get(n.removesuffix(PAPER_SUFFIX)))} |" for n, v in abl["variants"].items()]
        lines += ["", "| k | ADD(-S)@0.1d | training s |", "|---|---|---|"]
        lines += [f"| {r['k']} | {_ci(r['add'], r.get('add_ci'))} | {_secs(r['train_seconds'])} |" for r in abl["k_sweep"]]
        lines += [""]
    lines += ["## Figures", ""] + [f"{link}\n" for link in links]
    lines += ["Every number is in `results.json` of the bench output folder.", ""]
    text = "\n".join(lines)
    io.atomic_write(path, lambda tmp: tmp.write_text(text))
    return path


# ------------------------------------------------------------------------------------------ the bench
def run_bench(cfg: BenchConfig, command: str = "patchvote bench") -> dict:
    """Run the whole benchmark (see the module docstring). Returns: the results dict also written to
    OUT/results.json; prints the table."""
    import time

    cfg.check()
    start = time.perf_counter()
    models, out = Path(cfg.models), Path(cfg.out)
    if not (models / "models_info.json").is_file():
        raise ConfigError(f"bench: {models / 'models_info.json'} not found (--models must be a BOP models folder)")
    infos = io.load_models_info(models / "models_info.json")
    available = [o for o in _model_ids(models) if o in infos]
    obj_ids = _objects(cfg, available)
    abl_obj = cfg.ablation_object or obj_ids[0]
    if abl_obj not in obj_ids:
        raise ConfigError(f"bench: --ablation-object {abl_obj} is not one of --objects {list(obj_ids)}")
    results: dict = {"command": command, "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                     "machine": machine_info(), "config": dataclasses.asdict(cfg), "objects": list(obj_ids)}
    _say(f"objects {list(obj_ids)}, {cfg.frames} frames per dataset, methods {', '.join(cfg.methods)}")
    results["datasets"] = make_datasets(cfg, obj_ids, available)

    tcfg = train_config(cfg)
    results["training"] = {"epochs": tcfg.train.epochs, "config": tcfg.to_dict()}
    main_root = out / "checkpoints" / _hash(tcfg.to_dict())
    if "3dpvnet" in cfg.methods:
        results["training"]["main"] = ensure_trained(models, obj_ids, main_root, tcfg, infos, cfg.workers)

    results["results"], results["comparison"], evals = {}, {}, {}
    for name, data, masks in RUNS:
        root = Path(results["datasets"][data]["path"])
        ids = obj_ids[:1] if data == "bin" else obj_ids
        masks_spec = str(merged_masks(root, ids)) if masks == "merged" else masks
        results["results"][name] = {}
        for method in (m for m in METHODS if m in cfg.methods):
            source = str(main_root) if method == "3dpvnet" else str(root / "models")
            folder = out / "results" / name / f"{method}-{_method_hash(method, tcfg)}"
            ev = estimate_and_evaluate(name, root, method, source, ids, folder / f"{method}_{data}-test.csv",
                                       ("add", "f1", "bop"), cfg.workers, masks_spec)
            evals[(name, method)] = ev
            results["results"][name][method] = {**_summary(ev), "csv": str(folder / f"{method}_{data}-test.csv"),
                                                "torch_threads": ev["torch_threads"]}
        ours = results["results"][name].get("3dpvnet")
        results["comparison"][name] = {b: _compare(ours, results["results"][name][b])
                                       for b in BASELINES if ours and b in results["results"][name]}

    if cfg.ablations:
        results["ablations"] = run_ablations(cfg, models, out, tcfg, infos, abl_obj, Path(results["datasets"]["lmo"]["path"]))

    results["wall_seconds"] = time.perf_counter() - start
    results["table"] = format_bench_table(results)
    results["object_table"] = format_object_table(results)
    plots = make_plots(results, out)
    results["plots"] = [str(p) for p in plots]
    results["results_md"] = str(write_results_md(results, plots, Path(cfg.results_md) if cfg.results_md else out / "RESULTS.md"))
    io.save_json(out / "results.json", results)
    print(results["table"] + "\n\n" + results["object_table"], flush=True)
    _say(f"wrote {out / 'results.json'} and {results['results_md']}"
         + f"; {results['wall_seconds'] / 60:.1f} min")
    return results


def run_ablations(cfg: BenchConfig, models: Path, out: Path, base: Config, infos: dict, obj_id: int, lmo: Path) -> dict:
    """Table 4's variants and the k sweep for one object on the occluded dataset: ADD(-S) accuracy
    and training seconds of each."""
    ks = cfg.k_sweep or ((0, base.patch.neighbours) if cfg.tiny else K_SWEEP)
    variants, sweep = ablation_configs(base, tuple(ks))
    done: dict[str, dict] = {}

    def measure(tcfg: Config) -> dict:
        h = _hash(tcfg.to_dict())
        if h not in done:
            root = out / "checkpoints" / h
            trained = ensure_trained(models, (obj_id,), root, tcfg, infos)[str(obj_id)]
            folder = out / "ablations" / f"3dpvnet-{_method_hash('3dpvnet', tcfg)}"
            ev = estimate_and_evaluate("lmo", lmo, "3dpvnet", str(root), (obj_id,), folder / "3dpvnet_lmo-test.csv",
                                       ("add",), cfg.workers)
            add = ev["objects"].get(str(obj_id), {}).get("add") or {}
            done[h] = {"add": add.get("accuracy"), "add_ci": add.get("ci95"), "train_seconds": trained["seconds"], "fusion": tcfg.net.fusion,
                       "k": tcfg.patch.neighbours, "checkpoint": trained["folder"]}
        return done[h]

    _say(f"ablations: object {obj_id} on lmo; variants {', '.join(variants)}; k sweep {list(ks)}")
    return {"object": obj_id, "dataset": "lmo", "variants": {n: measure(c) for n, c in variants.items()},
            "k_sweep": [{"k": k, **measure(c)} for k, c in sweep.items()]}
