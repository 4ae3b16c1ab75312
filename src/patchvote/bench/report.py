"""Stage 5, the report: the tables (pooled and per object), the machine, the plots and the
markdown page."""
from __future__ import annotations

import os
import platform
import shutil
import textwrap
from pathlib import Path

import numpy as np

from patchvote.bench.config import DATASET_TITLES, LM_MIN_VISIB, METHODS, PAPER_SUFFIX, PAPER_TABLE4
from patchvote.bop import io

__all__ = ["format_bench_table", "format_object_table", "format_score_table", "format_stage_table", "format_real_table",
           "machine_info", "make_plots", "write_results_md"]


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _ci(x, ci) -> str:
    """A percentage and its interval: '83.2 [78.1-87.4]'."""
    return _pct(x) if x is None or ci is None else f"{100 * x:.1f} [{100 * ci[0]:.1f}-{100 * ci[1]:.1f}]"


def _num(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _ms(x) -> str:
    return "-" if x is None else f"{1000 * x:.0f}"


def _secs(x) -> str:
    return "-" if x is None else f"{x:.0f}"


def _paired(p: dict | None) -> str:
    return "-" if p is None else f"{p['only_a']} / {p['only_b']}, p = {p['p']:.2g}"


def _table_rows(results: dict) -> tuple[list[str], list[list[str]]]:
    head = ["dataset", "method", "ADD(-S)@0.1d [95% CI]", "F1", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR", "t med ms", "t p95 ms",
            "3DPVNet speed-up", "3DPVNet dADD", "3DPVNet dAR", "only 3DPVNet / only baseline right, McNemar p"]
    rows = []
    for ds, methods in results["results"].items():
        for m, s in methods.items():
            c = results["comparison"].get(ds, {}).get(m, {})
            diff = (lambda k: "-" if c.get(k) is None else f"{100 * c[k]:+.1f}")
            rows.append([ds, m, _ci(s["add"], s.get("add_ci")), _pct(s["f1"]), _pct(s["ar_vsd"]), _pct(s["ar_mssd"]), _pct(s["ar_mspd"]),
                         _pct(s["ar"]), _ms(s["time_median_s"]), _ms(s["time_p95_s"]),
                         "-" if c.get("speedup") is None else f"{c['speedup']:.1f}x", diff("add_diff"), diff("ar_diff"),
                         _paired(c.get("add_paired"))])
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


def _pooled_scores(results: dict) -> dict[str, dict]:
    """Per method, every run's estimates together: ``scores`` (N,), ``rights`` (N,) bool, and their
    :func:`patchvote.metrics.score_separation`."""
    from patchvote.metrics import score_separation

    out = {}
    for m in METHODS:
        scored = [p for r in results["results"].values() for p in r.get(m, {}).get("scored", [])]
        if scored:
            a = np.array(scored, dtype=np.float64).reshape(-1, 2)
            out[m] = {"scores": a[:, 0], "rights": a[:, 1] > 0, **score_separation(a[:, 0], a[:, 1] > 0)}
    return out


def _score_rows(results: dict) -> tuple[list[str], list[list[str]]]:
    head = ["dataset", "method", "right / wrong estimates", "AUROC", "threshold of precision 0.95", "right estimates kept"]
    cells = lambda p: [f"{p['right']} / {p['wrong']}", _num(p["auroc"]), _num(p["threshold"]), _pct(p["recall"])]  # noqa: E731
    rows = [[ds, m] + cells(s["score"]) for ds, methods in results["results"].items() for m, s in methods.items() if s.get("score")]
    return head, rows + [["all", m] + cells(p) for m, p in _pooled_scores(results).items()]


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
    time), accuracy differences (3DPVNet - baseline, points) and the paired ADD(-S) comparison
    (ground truths only one of the two gets right, McNemar p)."""
    return _format(*_table_rows(results), markdown)


def format_object_table(results: dict, markdown: bool = False) -> str:
    """The per-object table: for each dataset and object, each method's ADD(-S) accuracy (F1 on the
    bin-picking runs, with the recall's interval) and AR, percent, with 95 % Wilson intervals."""
    return _format(*_object_rows(results), markdown)


def format_stage_table(results: dict, markdown: bool = False) -> str:
    """Where the time goes: per dataset and method, the median milliseconds of each stage over the
    targets (a stage a target did not run is left out of its median), and of the whole target."""
    stages = list(dict.fromkeys(k for r in results["results"].values() for s in r.values() for k in s.get("stage_median_s", {})))
    rows = [[ds, m] + [_ms(s.get("stage_median_s", {}).get(k)) for k in stages] + [_ms(s["time_median_s"])]
            for ds, methods in results["results"].items() for m, s in methods.items()]
    return _format(["dataset", "method"] + stages + ["target"], rows, markdown)


def format_score_table(results: dict, markdown: bool = False) -> str:
    """The score's table: per dataset and method, then per method over every dataset ("all"), its
    estimates right (ADD(-S) < 0.1·d, matched as F1 matches them) or wrong, the AUROC of their scores,
    the least threshold keeping precision >= 0.95 and the share of the right estimates kept there."""
    return _format(*_score_rows(results), markdown)


def format_real_table(results: dict, markdown: bool = False) -> str:
    """The segmenter on real images (``--real-images``): per object and their mean, the instances at
    least 10 % visible, the detections (every score), AP50, AP 0.50:0.95, top-1 recall and mask IoU;
    "" without such a run."""
    real = results.get("real_segmentation")
    if not real:
        return ""
    report = real["report"]
    rows = [[name, str(r["n_gt"]), str(r["n_det"]), *(_num(r[k]) for k in ("ap50", "ap", "top1_recall", "mask_iou"))]
            for name, r in [*report["objects"].items(), ("mean", report["mean"])]]
    return _format(["object", "instances", "detections", "AP50", "AP 0.50:0.95", "top-1 recall", "mask IoU"], rows, markdown)


def _real_words(results: dict) -> list[str]:
    """The page's section on the segmenter on real images: what was scored, the table, the threshold."""
    real = results.get("real_segmentation")
    if not real:
        return []
    settings, d = real["report"]["settings"], real["report"]["default_threshold"]
    secs = "-" if real["seconds_per_image"] is None else f"{real['seconds_per_image']:.1f}"
    return ["## The segmenter on real images", "",
            f"The masks of `lmo-predicted` come from the segmenter above, trained on renders of the CAD models alone. Here "
            f"it runs on {real['images']} real images with ground truth (`{real['dataset']}`, never trained on), as "
            f"`patchvote segment predict --score-threshold 0` and `patchvote segment evaluate` do: instances at least "
            f"{100 * settings['min_visib']:.0f} % visible, matched at IoU >= 0.5 of the detection's box with "
            f"`bbox_visib`; top-1 recall: the best-scored detection of each object in each image is right; mask IoU "
            f"of the matches against masks rendered from the ground-truth poses. Prediction: {secs} s per image "
            "(median).", "",
            format_real_table(results, markdown=True), "",
            f"Precision {settings['min_precision']:g} is kept from score "
            + (f"{d['threshold']:.3f} on (recall {d['recall']:.3f}; the curve: bench_real_threshold.png)." if d
               else "none: no threshold reaches it."), ""]


def _whole_scene_words(results: dict) -> str:
    """Each method's accuracy in the whole scene as a share of its accuracy with GT masks, "" without the run."""
    whole, gt = results["results"].get("lmo-whole", {}), results["results"].get("lmo", {})
    parts = [f"{m} {100 * s['add'] / gt[m]['add']:.1f} % ({_pct(s['add'])} against {_pct(gt[m]['add'])})"
             for m, s in whole.items() if gt.get(m, {}).get("add")]
    return ("Without masks (`lmo-whole`: each object searched for in the whole frame, `--masks none`), each method's "
            "ADD(-S) accuracy as a share of its own with ground-truth masks on the same frames (`lmo`): "
            + ", ".join(parts) + ".") if parts else ""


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


def _tick(dataset: str) -> str:
    """A dataset's title wrapped to fit under its group of bars."""
    return textwrap.fill(DATASET_TITLES[dataset], 14)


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
    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    for ax, key, title in ((axes[0], "add", "ADD(-S) accuracy at 0.1 d (%)"), (axes[1], "ar", "BOP19 AR (%)")):
        for i, m in enumerate(methods):
            vals = [100 * (results["results"][d].get(m, {}).get(key) or 0.0) for d in datasets]
            ax.bar(x + (i - (len(methods) - 1) / 2) * w, vals, w, label=m)
        ax.set_xticks(x, [_tick(d) for d in datasets], fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(title)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=len(methods), fontsize=8)
    out.append(folder / "bench_accuracy.png")
    _savefig(fig, out[-1])

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for i, m in enumerate(methods):
        med = [results["results"][d].get(m, {}).get("time_median_s") or 0.0 for d in datasets]
        p95 = [results["results"][d].get(m, {}).get("time_p95_s") or 0.0 for d in datasets]
        ax.bar(x + (i - (len(methods) - 1) / 2) * w, 1000 * np.array(med), w, label=m,
               yerr=[np.zeros(len(med)), 1000 * (np.array(p95) - np.array(med))], capsize=3)
    ax.set_xticks(x, [_tick(d) for d in datasets], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("time per object (ms): median, bar to p95")
    ax.legend(fontsize=8, framealpha=0.8)
    out.append(folder / "bench_time.png")
    _savefig(fig, out[-1])

    pooled = _pooled_scores(results)
    if pooled:
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for m, p in pooled.items():
            order = np.argsort(-p["scores"], kind="stable")
            hits = np.cumsum(p["rights"][order])
            if hits[-1]:
                ax.plot(hits / hits[-1], hits / np.arange(1, len(order) + 1), label=f"{m} (AUROC {_num(p['auroc'])})")
        ax.axhline(0.95, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("right estimates kept (recall)")
        ax.set_ylabel("precision of the estimates kept")
        ax.set_title("The score as a threshold: every run together", fontsize=9)
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=8, framealpha=0.8)
        out.append(folder / "bench_score.png")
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
    if results.get("real_segmentation"):
        from patchvote.segment.evaluation import plot_threshold_curve

        out.append(folder / "bench_real_threshold.png")
        plot_threshold_curve(results["real_segmentation"]["report"], out[-1])
    return out


def _segmenter_words(seg: dict | None) -> str:
    if not seg:
        return "."
    n = len(seg["checkpoints"])
    how = ("trained by this benchmark" if seg["trained_here"] else "given by --segmenter") + \
          f", {seg['backbone']} on {seg['inputs'].upper()}, {' + '.join(map(str, seg['steps']))} steps " \
          f"({' + '.join(map(str, seg['images_seen']))} images)"
    which = ("a Mask R-CNN predicts" if n == 1 else f"{n} Mask R-CNNs predict") + " (with the mirror images, fused" + \
            (", checked against the renders)" if seg.get("appearance") else ")")
    folders = ", ".join(f"`{c}`" for c in seg["checkpoints"])
    return (f"; but for the run `lmo-predicted`, which gets the masks {which} on the `lmo` frames ({folders}, {how}), "
            f"as a user without ground truth would.")


def _code_words(results: dict) -> str:
    """The code's fingerprint, and the results a former code estimated (reused complete CSVs)."""
    code = results.get("code")
    if not code:
        return ""
    rows = [f"{run} {method}" for run, methods in results.get("results", {}).items()
            for method, r in methods.items() if r.get("code") not in (None, code)]
    rows += [f"ablation {name}" for name, r in (results.get("ablations") or {}).get("variants", {}).items()
             if r.get("code") not in (None, code)]
    rows += [f"k = {r['k']}" for r in (results.get("ablations") or {}).get("k_sweep", []) if r.get("code") not in (None, code)]
    return (f" Code fingerprint {code} (patchvote's source files)"
            + (f"; estimated by a former code and reused: {', '.join(rows)}." if rows else "."))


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
    # each baseline named once, classic or through the back-end; "" when 3DPVNet ran alone
    baselines = " and ".join(dict.fromkeys(b.split("-")[0].upper() for b in c["methods"] if not b.startswith("3dpvnet")))
    title = ("Ablations: the paper's Table 4 and Fig. 5, and this project's additions" if results.get("ablations") and not baselines
             else f"Results: 3DPVNet against {baselines}" if baselines else "Results: 3DPVNet")
    lines = [
        f"# {title}", "",
        f"Measured by `patchvote bench` on {results['date']}.", "",
        "```", results["command"], "```", "",
        f"Machine: {m['cpu']}, {m['cores']} logical cores, torch {m['torch']}, estimation "
        + (f"in {c['workers']} processes of 1 torch thread each, " if c.get("workers", 1) > 1
           else f"with {m['torch_threads']} torch threads, ")
        + f"{m['platform']}, Python {m['python']}. Wall time of this invocation: {results['wall_seconds'] / 60:.1f} min "
        "(stages reused from an earlier invocation not counted)." + _code_words(results), "",
        "## Data", "",
        f"Synthetic BOP datasets rendered from the models in `{c['models']}` (depth with structured-light noise), "
        f"objects {', '.join(map(str, results['objects']))}. Every method gets the same frames and the same ground-truth "
        "visible masks, so the table compares pose estimation alone" + _segmenter_words(results.get("segmenter")), "",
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
    lines += ["", f"## 3DPVNet against {baselines}" if baselines else "## 3DPVNet on every dataset", "",
              "Accuracies in percent, pooled over every ground truth of the run (as BOP's AR); ADD(-S) accuracy at "
              "0.1·d with its 95 % Wilson interval; F1 on the multi-instance dataset "
              "(estimates matched greedily by score under ADD(-S) < 0.1·d); BOP19 AR and its VSD/MSSD/MSPD parts. Time per "
              "object: wall time of one target (cloud cut from its mask + estimation), median and 95th percentile."
              + (" On a baseline's row: 3DPVNet's speed-up (baseline median time / 3DPVNet's), its accuracy differences "
                 "(3DPVNet − baseline, points), and the two compared ground truth by ground truth: how many only "
                 "3DPVNet gets right under ADD(-S), how many only the baseline, and the exact McNemar test's p of "
                 "their being equally often right (below 0.05: a difference the frames resolve)." if baselines else ""), "",
              format_bench_table(results, markdown=True), "",
              *([_whole_scene_words(results), ""] if _whole_scene_words(results) else []),
              "### Per object", "",
              "ADD(-S) accuracy at 0.1·d with its 95 % Wilson interval (F1 and the recall's interval on the "
              "bin-picking runs) and BOP19 AR, percent.", "",
              format_object_table(results, markdown=True), "",
              "### The score: right poses against wrong ones", "",
              "Every estimate of a run, right when it is matched to a ground truth under ADD(-S) < 0.1·d (as F1 "
              "matches them: by decreasing score, each ground truth once), else wrong; `all`: a method's estimates of "
              "every run together. AUROC: the probability that a right estimate outscores a wrong one (- without a "
              "wrong one); the least threshold whose estimates scoring at least it are right with precision 0.95, and "
              "the share of the right estimates kept there (the curves: bench_score.png).", "",
              format_score_table(results, markdown=True), "",
              "### Where the time goes", "",
              "Median milliseconds per target in each stage the method's estimates report (each median over the "
              "targets that ran the stage, so they need not add up to the target's), and of the whole target.", "",
              format_stage_table(results, markdown=True), ""]
    if tr.get("main"):
        secs = [t["seconds"] for t in tr["main"].values() if t["seconds"] is not None]
        lines += [f"3DPVNet training: {tr['epochs']} epochs per object, {np.mean(secs) / 60:.1f} min per object on average "
                  f"(from the CAD model alone, {results['config']['workers']} at a time, one thread each). Validation: the "
                  "votes of patches cut from held-out rendered noisy views, within 15° and 0.1·d of the truth: each "
                  "patch's most confident hypothesis, and whether any of its hypotheses is. Objectness: the head that "
                  "weights each patch's votes in the whole scene (`patchvote objectness`, trained after the network on "
                  "rendered scenes of the object among clutter shapes), its AUROC on 8 held-out scenes.", "",
                  "| object | training min | validation votes within 15° & 0.1·d | any hypothesis | median rotation error "
                  "| objectness: min, scenes, AUROC |",
                  "|---|---|---|---|---|---|"]
        for o, t in tr["main"].items():
            v, h = t.get("validation") or {}, t.get("objectness") or {}
            minutes = "-" if t["seconds"] is None else f"{t['seconds'] / 60:.1f}"
            head = (f"{h['seconds'] / 60:.1f}, {h['steps']}, {h['auroc']:.3f}" if h.get("steps") is not None
                    else f"-, -, {h['auroc']:.3f}" if h.get("auroc") is not None else "-")
            lines.append(f"| {o} | {minutes} | {_pct(v.get('within_15deg_0.1d'))} % | "
                         f"{_pct(v.get('any_within_15deg_0.1d'))} % | {v.get('rot_median_deg', float('nan')):.0f}° | {head} |")
        lines += [""]
    lines += _real_words(results)
    abl = results.get("ablations")
    if abl:
        lines += ["## Ablations (paper Table 4 and Fig. 5)", "",
                  f"Object {abl['object']} on the {DATASET_TITLES[abl['dataset']]} dataset; each variant trained as above. "
                  "Table 4's three variants on this project's default network and on the paper's network (no neighbour "
                  "geometry, one axis-angle vote per patch, at the same sizes and training budget), and the default "
                  "without each of its additions. ADD(-S) with its 95 % Wilson interval, with the back-end and in the "
                  "classic form (`3dpvnet-classic`: the paper's ICP of the most voted clusters, ranked by its fitness). "
                  "The paper's figures (Table 4) are the mean ADD over the 13 LineMOD objects on real images after 600 "
                  "epochs: a different dataset, object set and training budget, given for the trend only.", "",
                  "| variant | ADD(-S)@0.1d [95% CI] | classic | training s | paper ADD |", "|---|---|---|---|---|"]
        lines += [f"| {n} | {_ci(v['add'], v.get('add_ci'))} | {_ci(v.get('add_classic'), v.get('add_classic_ci'))} | "
                  f"{_secs(v['train_seconds'])} | {_pct(PAPER_TABLE4.get(n.removesuffix(PAPER_SUFFIX)))} |"
                  for n, v in abl["variants"].items()]
        lines += ["", "| k | ADD(-S)@0.1d | classic | training s |", "|---|---|---|---|"]
        lines += [f"| {r['k']} | {_ci(r['add'], r.get('add_ci'))} | {_ci(r.get('add_classic'), r.get('add_classic_ci'))} | "
                  f"{_secs(r['train_seconds'])} |" for r in abl["k_sweep"]]
        lines += [""]
    lines += ["## Figures", ""] + [f"{link}\n" for link in links]
    lines += ["Every number is in `results.json` of the bench output folder.", ""]
    text = "\n".join(lines)
    io.atomic_write(path, lambda tmp: tmp.write_text(text))
    return path
