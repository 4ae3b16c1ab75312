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
   ``workers`` objects at a time, then each one's objectness head (``objectness_scenes``; reused
   when trained so on the network's weights), which weights the votes in the whole scene; with
   ``segmenter``, the Mask R-CNN of the ``lmo-predicted`` run
   (:mod:`patchvote.bench.segmentation`) and its masks of the ``lmo`` frames; with ``real_images``, its
   detections on those real images, scored (AP50, top-1 recall, mask IoU per object).
3. Estimation (``OUT/results/RUN/METHOD-HASH/METHOD_DATASET-test.csv``, GT visible masks but for
   ``bin-merged``, ``lmo-predicted`` and ``lmo-whole``, where each object is searched for in the whole
   frame, ``--masks none``), with the runner's per-target timings; HASH names the method's configuration.
4. Evaluation (``…csv.eval.json``, reused while the CSV is unchanged): ADD(-S)@0.1d, F1, BOP19 AR,
   each accuracy with its 95 % Wilson interval, and how well each method's score tells its right
   estimates from its wrong ones (AUROC, the threshold of precision 0.95).
5. Report: the table pooled over every ground truth, the table per object, the score's table, the
   stages' times, the segmenter on real images, ``OUT/results.json`` (every number), PNG plots, and
   the page ``results_md`` when asked for.

Time per object: the wall time of one target (cutting its cloud from the mask and estimating it),
seconds, from the runner's ``.timings.jsonl``.

Modules: ``config`` (what is measured), ``data`` (stage 1), ``training`` and ``segmentation`` (2), ``evaluation`` (3, 4),
``report`` (5); this one runs them (:func:`run_bench`, :func:`run_ablations`).
"""
from __future__ import annotations

import dataclasses
import datetime
from pathlib import Path

from patchvote.bench.config import (BASELINES, BIN_INSTANCES, K_SWEEP, LM_MIN_VISIB, METHODS, PAPER_SUFFIX, RUNS,
                                    TINY_OBJECTNESS_SCENES, TINY_TRAIN, BenchConfig, config_hash, say, training_record)
from patchvote.bench.data import chosen_objects, dataset_configs, make_datasets, merged_masks, model_ids, restrict_targets
from patchvote.bench.evaluation import compare, estimate_and_evaluate, method_hash, summary
from patchvote.bench.segmentation import ensure_segmenter, predicted_masks, real_segmentation
from patchvote.bench.report import (format_bench_table, format_object_table, format_real_table, format_score_table,
                                    format_stage_table, machine_info, make_plots, write_results_md)
from patchvote.bench.training import ablation_configs, ensure_objectness, ensure_trained, train_config, train_seconds
from patchvote.bop import io
from patchvote.config import Config
from patchvote.errors import ConfigError

__all__ = ["BenchConfig", "TINY_TRAIN", "LM_MIN_VISIB", "BIN_INSTANCES", "PAPER_SUFFIX", "run_bench", "run_ablations",
           "format_bench_table", "format_object_table", "format_score_table", "format_stage_table", "format_real_table",
           "dataset_configs", "train_config", "ablation_configs", "restrict_targets", "train_seconds", "compare", "machine_info"]


def _settings(method: str, settings: tuple[str, ...]) -> tuple[str, ...]:
    """Those of ``settings`` that apply to ``method``: whose first name its configuration has (the
    classic baselines have no back-end stages)."""
    from patchvote.config import setting_section
    from patchvote.runner import classic_sections, method_config

    names = {f.name for f in dataclasses.fields(method_config(method))} - classic_sections(method)
    return tuple(s for s in settings if setting_section(s) in names)


def run_bench(cfg: BenchConfig, command: str = "patchvote bench") -> dict:
    """Run the whole benchmark (see the module docstring). Returns: the results dict also written to
    OUT/results.json; prints the table."""
    import time

    from patchvote.methods import uses_checkpoints
    from patchvote.runner import code_fingerprint

    cfg.check()
    start = time.perf_counter()
    models, out = Path(cfg.models), Path(cfg.out)
    if not (models / "models_info.json").is_file():
        raise ConfigError(f"bench: {models / 'models_info.json'} not found (--models must be a BOP models folder)")
    infos = io.load_models_info(models / "models_info.json")
    available = [o for o in model_ids(models) if o in infos]
    obj_ids = chosen_objects(cfg, available)
    abl_obj = cfg.ablation_object or obj_ids[0]
    if abl_obj not in obj_ids:
        raise ConfigError(f"bench: --ablation-object {abl_obj} is not one of --objects {list(obj_ids)}")
    results: dict = {"command": command, "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                     "machine": machine_info(), "code": code_fingerprint(), "config": dataclasses.asdict(cfg), "objects": list(obj_ids)}
    say(f"objects {list(obj_ids)}, {cfg.frames} frames per dataset, methods {', '.join(cfg.methods)}")
    results["datasets"] = make_datasets(cfg, obj_ids, available)

    tcfg = train_config(cfg)
    results["training"] = {"epochs": tcfg.train.epochs, "config": tcfg.to_dict()}
    main_root = out / "checkpoints" / config_hash(training_record(tcfg))
    if any(uses_checkpoints(m) for m in cfg.methods):
        results["training"]["main"] = ensure_trained(models, obj_ids, {main_root: tcfg}, infos, cfg.workers)[main_root]
        ensure_objectness(results["training"]["main"], TINY_OBJECTNESS_SCENES if cfg.tiny else cfg.objectness_scenes,
                          cfg.workers)

    if cfg.segmenter:
        results["segmenter"] = ensure_segmenter(cfg, obj_ids, out)
        if cfg.real_images:
            seg = results["segmenter"]
            results["real_segmentation"] = real_segmentation(Path(cfg.real_images), models, seg["checkpoints"],
                                                             seg["obj_ids"], out)

    results["results"], results["comparison"], evals = {}, {}, {}
    for name, data, masks in RUNS:
        if masks == "predicted" and not cfg.segmenter:
            continue
        root = Path(results["datasets"][data]["path"])
        ids = obj_ids[:1] if data == "bin" else obj_ids
        masks_spec = {"merged": lambda: str(merged_masks(root, ids)), "gt": lambda: "gt", "none": lambda: "none",
                      "predicted": lambda: str(predicted_masks(root, results["segmenter"]["checkpoints"]))}[masks]()
        results["results"][name] = {}
        for method in (m for m in METHODS if m in cfg.methods):
            source = str(main_root) if uses_checkpoints(method) else str(root / "models")
            settings = _settings(method, cfg.settings)
            folder = out / "results" / name / f"{method}-{method_hash(method, tcfg, settings)}"
            ev = estimate_and_evaluate(name, root, method, source, ids, folder / f"{method}_{data}-test.csv",
                                       ("add", "f1", "bop"), cfg.workers, masks_spec, settings)
            evals[(name, method)] = ev
            results["results"][name][method] = {**summary(ev), "csv": str(folder / f"{method}_{data}-test.csv"),
                                                "torch_threads": ev["torch_threads"], "code": ev["code"]}
        ours = results["results"][name].get("3dpvnet")
        results["comparison"][name] = {b: compare(ours, results["results"][name][b])
                                       for b in BASELINES if ours and b in results["results"][name]}

    if cfg.ablations:
        results["ablations"] = run_ablations(cfg, models, out, tcfg, infos, abl_obj, Path(results["datasets"]["lmo"]["path"]))

    results["wall_seconds"] = time.perf_counter() - start
    results["table"] = format_bench_table(results)
    results["object_table"] = format_object_table(results)
    results["score_table"] = format_score_table(results)
    results["stage_table"] = format_stage_table(results)
    results["real_table"] = format_real_table(results)
    plots = make_plots(results, out)
    results["plots"] = [str(p) for p in plots]
    results["results_md"] = str(write_results_md(results, plots, Path(cfg.results_md) if cfg.results_md else out / "RESULTS.md"))
    io.save_json(out / "results.json", results)
    print("\n\n".join(results[k] for k in ("table", "object_table", "score_table", "stage_table", "real_table") if results[k]),
          flush=True)
    say(f"wrote {out / 'results.json'} and {results['results_md']}"
         + f"; {results['wall_seconds'] / 60:.1f} min")
    return results


def run_ablations(cfg: BenchConfig, models: Path, out: Path, base: Config, infos: dict, obj_id: int, lmo: Path) -> dict:
    """Table 4's variants and the k sweep for one object on the occluded dataset: ADD(-S) accuracy
    with the back-end and in the classic form (the paper's ICP of the clusters), and training seconds of each."""
    ks = cfg.k_sweep or ((0, base.patch.neighbours) if cfg.tiny else K_SWEEP)
    variants, sweep = ablation_configs(base, tuple(ks))
    roots = {out / "checkpoints" / config_hash(training_record(c)): c for c in (*variants.values(), *sweep.values())}
    say(f"ablations: object {obj_id} on lmo; variants {', '.join(variants)}; k sweep {list(ks)}; "
        f"{len(roots)} networks, {cfg.workers} at a time")
    trained = ensure_trained(models, (obj_id,), roots, infos, cfg.workers)

    done: dict[Path, dict] = {}

    def measure(tcfg: Config) -> dict:
        root = out / "checkpoints" / config_hash(training_record(tcfg))
        if root not in done:
            t = trained[root][str(obj_id)]
            done[root] = {"train_seconds": t["seconds"], "fusion": tcfg.net.fusion, "k": tcfg.patch.neighbours,
                          "checkpoint": t["folder"]}
            for method, key in (("3dpvnet", "add"), ("3dpvnet-classic", "add_classic")):
                settings = _settings(method, cfg.settings)
                folder = out / "ablations" / f"{method}-{method_hash(method, tcfg, settings)}"
                ev = estimate_and_evaluate("lmo", lmo, method, str(root), (obj_id,), folder / f"{method}_lmo-test.csv",
                                           ("add",), cfg.workers, settings=settings)
                add = ev["objects"].get(str(obj_id), {}).get("add") or {}
                done[root].update({key: add.get("accuracy"), f"{key}_ci": add.get("ci95"), "code": ev["code"]})
        return done[root]

    return {"object": obj_id, "dataset": "lmo", "variants": {n: measure(c) for n, c in variants.items()},
            "k_sweep": [{"k": k, **measure(c)} for k, c in sweep.items()]}
