"""patchvote bench: the tiny configuration end to end on the demo objects (table, results.json,
RESULTS.md, plots, resumption), and its pieces against known answers."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from patchvote import bench
from patchvote.bop import io
from patchvote.cli import main
from patchvote.bop.dataset import BopDataset
from patchvote.config import Config
from patchvote.runner import read_timings, timings_path
from patchvote.segment.coco import read_segmentations
from patchvote.segment.evaluation import evaluate_segmentations
from patchvote.synth.objects import write_demo_models
from patchvote.synth.scenes import SynthConfig, generate_dataset


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    models = write_demo_models(root / "models")
    md = root / "docs" / "RESULTS.md"
    real = generate_dataset(models, root / "real", SynthConfig(scenes=1, images=2, objects=(1,), seed=5))  # as real images
    argv = ["bench", "--models", str(models), "--out", str(root / "out"), "--tiny", "--frames", "2", "--segmenter", "train",
            "--real-images", str(real), "--ablations",
            "--results-md", str(md)]
    return root, models, md, argv


def test_tiny_bench_end_to_end(tiny_run, capsys):
    root, models, md, argv = tiny_run
    assert main(argv) == 0
    printed = capsys.readouterr().out
    res = json.loads((root / "out" / "results.json").read_text())
    for key in ("command", "date", "machine", "config", "objects", "datasets", "training", "results", "comparison",
                "ablations", "table", "plots", "wall_seconds"):
        assert key in res, key
    assert res["objects"] == [1]
    assert res["command"].startswith("patchvote bench --models")
    assert set(res["results"]) == {"lm", "lmo", "lmo-predicted", "lmo-whole", "bin", "bin-merged"}
    # the predicted-masks run: a Mask R-CNN trained here on other frames, its masks of the lmo frames
    seg = res["segmenter"]
    assert seg["trained_here"] and seg["obj_ids"] == [1] and seg["backbone"] == "efficientnet_lite0" and seg["steps"][0] > 0
    assert len(seg["checkpoints"]) == 1 and (Path(seg["checkpoints"][0]) / "bench_done").is_file()
    lmo = Path(res["datasets"]["lmo"]["path"])
    assert len(list(lmo.glob("predicted_masks-*.json"))) == 1
    # the segmenter on the "real" images: every detection scored against their ground truth
    real = res["real_segmentation"]
    truth = io.load_json(root / "real" / "test" / "000000" / "scene_gt_info.json")
    assert real["images"] == 2 and real["report"]["objects"]["1"]["n_gt"] == sum(
        i["visib_fract"] >= 0.1 for infos in truth.values() for i in infos)
    assert Path(real["detections"]).parent == root / "out" / "real"
    assert (real["seconds_per_image"] > 0) if real["report"]["mean"]["n_det"] else real["seconds_per_image"] is None
    assert 0 <= real["report"]["mean"]["ap50"] <= 1 and res["real_table"] in printed
    again = evaluate_segmentations(BopDataset(root / "real", models_dir=str(models)), read_segmentations(real["detections"]))
    assert real["report"]["mean"] == again["mean"]  # what `segment evaluate` says of the same file
    predicted = res["results"]["lmo-predicted"]
    assert set(predicted) == set(bench.METHODS) and predicted["3dpvnet"]["n_gt"] == res["results"]["lmo"]["3dpvnet"]["n_gt"]
    assert all(0 <= s["add"] <= 1 and s["timed_targets"] <= res["datasets"]["lmo"]["instances"] for s in predicted.values())
    for name, methods in ((n, m) for n, m in res["results"].items() if n != "lmo-predicted"):
        assert set(methods) == set(bench.METHODS) == {"3dpvnet", "3dpvnet-classic", "ppf", "fpfh", "ppf-backend",
                                                      "fpfh-backend"}
        for m, s in methods.items():
            assert 0 <= s["add"] <= 1 and 0 <= s["ar"] <= 1, (name, m)
            assert s["ar"] == pytest.approx(np.mean([s["ar_vsd"], s["ar_mssd"], s["ar_mspd"]]))
            assert 0 < s["time_median_s"] <= s["time_p95_s"]
            lo, hi = s["add_ci"]  # the pooled accuracy's 95 % Wilson interval holds it
            assert 0 <= lo <= s["add"] <= hi <= 1 and hi - lo > 0
            assert set(s["per_object"]) == {"1"} and s["per_object"]["1"]["add"] == pytest.approx(s["add"])
            # every GT mask of the targets (one per instance) was estimated and timed; merged and the whole
            # scene: one per target
            data = {"bin-merged": "bin", "lmo-whole": "lmo"}.get(name, name)
            expected = res["datasets"][data]["targets" if name in ("bin-merged", "lmo-whole") else "instances"]
            assert s["timed_targets"] == expected
            # the score's separation counts every estimate once
            assert s["score"]["right"] + s["score"]["wrong"] == len(s["scored"]) > 0
            assert s["score"]["right"] == sum(r for _, r in s["scored"])
            assert (s["f1"] is not None) == name.startswith("bin")
        for b in bench.BASELINES:
            c = res["comparison"][name][b]
            assert c["speedup"] == pytest.approx(methods[b]["time_median_s"] / methods["3dpvnet"]["time_median_s"])
            assert c["add_diff"] == pytest.approx(methods["3dpvnet"]["add"] - methods[b]["add"])
            ours, base = (np.array(methods[m]["add_hits"]) for m in ("3dpvnet", b))
            assert len(ours) == len(base) == methods[b]["n_gt"] and ours.mean() == pytest.approx(methods["3dpvnet"]["add"])
            assert c["add_paired"]["only_a"] - c["add_paired"]["only_b"] == ours.sum() - base.sum()
    # the LM-style targets are the unoccluded ones
    assert res["datasets"]["lm"]["visib_min"] >= bench.LM_MIN_VISIB
    assert res["datasets"]["bin"]["instances"] > res["datasets"]["bin"]["targets"]
    # the table printed: one row per dataset and method
    table = res["table"]
    assert table in printed
    rows = [line.split() for line in table.splitlines()[2:]]
    runs = ("lm", "lmo", "lmo-predicted", "lmo-whole", "bin", "bin-merged")
    assert [(r[0], r[1]) for r in rows] == [(d, m) for d in runs for m in bench.METHODS]
    assert res["object_table"] in printed and len(res["object_table"].splitlines()) == 2 + 6  # one object, 6 runs
    # the score's table: a row per run and method, then per method its estimates of every run together
    assert res["score_table"] in printed
    score_rows = [line.split() for line in res["score_table"].splitlines()[2:]]
    assert [(r[0], r[1]) for r in score_rows] == [(d, m) for d in runs + ("all",) for m in bench.METHODS]
    for r in score_rows:
        n = sum(len(res["results"][d][r[1]]["scored"]) for d in (runs if r[0] == "all" else (r[0],)))
        assert int(r[2]) + int(r[4]) == n  # "right / wrong"
    # where the time goes: a row per run and method, 3DPVNet's votes and refinement among its stages
    assert res["stage_table"] in printed
    stage_head, *stage_rows = (line.split() for line in res["stage_table"].splitlines()[:1] + res["stage_table"].splitlines()[2:])
    assert [(r[0], r[1]) for r in stage_rows] == [(d, m) for d in runs for m in bench.METHODS]
    assert {"clustering", "refine", "detect"} <= set(stage_head) and stage_head[-1] == "target"
    ours = res["results"]["lmo"]["3dpvnet"]["stage_median_s"]
    assert 0 < ours["refine"] < res["results"]["lmo"]["3dpvnet"]["time_p95_s"]
    # ablations: the three variants and the k sweep, k = 0 being the no-fusion variant itself
    abl = res["ablations"]
    assert list(abl["variants"])[:3] == ["k = 0 (no neighbouring patches)", "concatenation", "WNFF"]
    assert list(abl["variants"])[3:6] == [n + bench.PAPER_SUFFIX for n in list(abl["variants"])[:3]]
    assert len({v["checkpoint"] for v in abl["variants"].values()}) == len(abl["variants"])  # each its own network
    assert [r["k"] for r in abl["k_sweep"]] == [0, 4]
    assert abl["k_sweep"][0]["checkpoint"] == abl["variants"]["k = 0 (no neighbouring patches)"]["checkpoint"]
    assert abl["variants"]["WNFF"]["checkpoint"] == res["training"]["main"]["1"]["folder"]
    assert all(v["train_seconds"] > 0 for v in abl["variants"].values())
    assert all(0 <= r[key] <= 1 for r in [*abl["variants"].values(), *abl["k_sweep"]] for key in ("add", "add_classic"))
    # RESULTS.md with the command, machine, table and figures
    text = md.read_text()
    assert text.startswith("# Results: 3DPVNet against PPF and FPFH\n") and "\n## 3DPVNet against PPF and FPFH\n" in text
    assert res["command"] in text and res["machine"]["cpu"] in text and f"`{seg['checkpoints'][0]}`" in text
    assert bench.format_bench_table(res, markdown=True) in text
    assert bench.format_object_table(res, markdown=True) in text
    assert bench.format_stage_table(res, markdown=True) in text
    assert bench.format_score_table(res, markdown=True) in text and "with ground-truth masks on the same frames" in text
    assert "\n## The segmenter on real images\n" in text and bench.format_real_table(res, markdown=True) in text
    assert "| variant | ADD(-S)@0.1d [95% CI] | classic | training s | paper ADD |" in text  # the ablations, both forms
    head = res["training"]["main"]["1"]["objectness"]  # its objectness head, trained here for the whole scene
    assert head["steps"] > 0 and not head["reused"] and 0 <= head["auroc"] <= 1
    assert (Path(res["training"]["main"]["1"]["folder"]) / "objectness.safetensors").is_file()
    v = res["training"]["main"]["1"]["validation"]  # the votes' validation, per object, on the page
    assert 0 <= v["within_15deg_0.1d"] <= v["any_within_15deg_0.1d"] <= 1 and "| 1 | " in text.split("any hypothesis")[1]
    for p in res["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (md.parent / "img" / md.stem / Path(p).name).exists() and f"img/{md.stem}/{Path(p).name}" in text


def test_tiny_bench_resumes(tiny_run, capsys, tmp_path):
    """A second run reuses every stage: nothing is generated, trained or estimated again."""
    root, models, md, argv = tiny_run
    if not (root / "out" / "results.json").exists():
        pytest.skip("needs the end-to-end run")
    trained = json.loads((root / "out" / "results.json").read_text())["training"]["main"]
    csvs = sorted((root / "out").rglob("*.csv"))
    stamps = [p.stat().st_mtime_ns for p in csvs]
    assert main(argv[:-3] + ["--methods", "fpfh", "--results-md", ""]) == 0
    out = capsys.readouterr().out
    assert "generating" not in out and "data lmo: reusing" in out and "[bench] segment " not in out
    assert [p.stat().st_mtime_ns for p in csvs] == stamps
    head = trained["1"]["objectness"]
    assert head["budget"] == f"{bench.config.TINY_OBJECTNESS_SCENES} scenes"
    bench.training.ensure_objectness(trained, bench.config.TINY_OBJECTNESS_SCENES, workers=2)  # the head fits: reused
    assert trained["1"]["objectness"] == {**head, "reused": True}
    copy = tmp_path / "obj_000001"  # another number of scenes: trained again
    shutil.copytree(trained["1"]["folder"], copy)
    other = {"1": {**trained["1"], "folder": str(copy)}}
    bench.training.ensure_objectness(other, bench.config.TINY_OBJECTNESS_SCENES + 1)
    assert other["1"]["objectness"]["budget"] == f"{bench.config.TINY_OBJECTNESS_SCENES + 1} scenes"
    assert not other["1"]["objectness"]["reused"] and other["1"]["objectness"]["steps"] == bench.config.TINY_OBJECTNESS_SCENES + 1


def test_train_seconds_adds_resumed_segments(tmp_path):
    lines = [{"epoch": 0, "seconds": 5.0}, {"epoch": 1, "seconds": 9.0},  # first call, killed
             {"epoch": 2, "seconds": 4.0}, {"epoch": 3, "seconds": 7.5}]  # resumed call
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert bench.train_seconds(tmp_path) == pytest.approx(16.5)
    assert bench.train_seconds(tmp_path / "none") is None


def test_a_noise_preset_retuned_under_its_name_names_another_training(monkeypatch):
    from patchvote.bench.config import config_hash, training_record
    from patchvote.bench.evaluation import method_hash
    from patchvote.synth import noise

    cfg = Config.preset("fast")
    before = config_hash(training_record(cfg)), method_hash("3dpvnet", cfg)
    retuned = dataclasses.replace(noise.PRESETS["structured-light"], sigma0_mm=1.0)
    monkeypatch.setitem(noise.PRESETS, "structured-light", retuned)
    after = config_hash(training_record(cfg)), method_hash("3dpvnet", cfg)
    assert before[0] != after[0] and before[1] != after[1]
    assert training_record(cfg)["noise_model"]["sigma0_mm"] == 1.0


def test_a_classic_baselines_results_do_not_depend_on_the_back_ends_stages(monkeypatch):
    """Changing a back-end stage re-estimates the methods that run it, not the classic PPF, FPFH and
    3DPVNet; the score's settings concern them all."""
    from patchvote import runner
    from patchvote.bench.evaluation import method_hash

    methods = ("ppf", "ppf-backend", "fpfh", "fpfh-backend", "3dpvnet-classic", "3dpvnet")
    tcfg = Config.preset("fast")
    before = {m: method_hash(m, tcfg) for m in methods}
    real = runner.method_config

    def changed(section, **values):
        monkeypatch.setattr(runner, "method_config", lambda m, s=(): dataclasses.replace(
            real(m, s), **{section: dataclasses.replace(getattr(real(m, s), section), **values)}))
        return {m: method_hash(m, tcfg) for m in methods}

    search = changed("search", rounds=5)
    assert [search[m] == before[m] for m in methods] == [True, False, True, False, True, False]
    assert method_hash("3dpvnet-classic", tcfg.replace(train={"epochs": 7})) != before["3dpvnet-classic"]  # its network
    score = changed("verify", enabled=False)
    assert all(score[m] != before[m] for m in methods)


def test_ablation_configs():
    base = Config.preset("fast")
    variants, sweep = bench.ablation_configs(base, (0, 4, 12))
    none = variants["k = 0 (no neighbouring patches)"]
    assert (none.net.fusion, none.patch.neighbours) == ("none", 0)
    assert variants["concatenation"].net.fusion == "concat"
    assert variants["concatenation"].patch.neighbours == base.patch.neighbours
    assert sweep[0] == none and sweep[12].patch.neighbours == 12 and sweep[12].net.fusion == "wnff"


def test_compare_and_table():
    ours = {"add": 0.8, "f1": None, "ar": 0.7, "time_median_s": 0.05, "add_hits": [1, 1, 1, 1, 0]}
    ppf = {"add": 0.6, "f1": None, "ar": 0.75, "time_median_s": 1.0, "add_hits": [1, 0, 1, 0, 1]}
    c = bench.compare(ours, ppf)
    assert c["speedup"] == pytest.approx(20.0) and c["add_diff"] == pytest.approx(0.2)
    assert c["ar_diff"] == pytest.approx(-0.05) and c["f1_diff"] is None
    assert c["add_paired"] == {"only_a": 2, "only_b": 1, "p": 1.0}  # ground truth by ground truth
    blank = {"ar_vsd": None, "ar_mssd": None, "ar_mspd": None, "time_p95_s": None}
    res = {"results": {"lm": {"3dpvnet": {**blank, **ours}, "ppf": {**blank, **ppf}}}, "comparison": {"lm": {"ppf": c}}}
    rows = bench.format_bench_table(res).splitlines()
    assert rows[3].split()[:3] == ["lm", "ppf", "60.0"]
    assert "20.0x" in rows[3] and "+20.0" in rows[3] and "-5.0" in rows[3] and rows[3].endswith("2 / 1, p = 1")


def test_restrict_targets_keeps_objects_and_visible(tmp_path):
    root = tmp_path / "ds"
    scene = root / "test" / "000000"
    R, t = np.eye(3), np.zeros(3)
    io.save_scene_gt(scene / "scene_gt.json", {0: [io.GtPose(1, R, t), io.GtPose(2, R, t)], 1: [io.GtPose(1, R, t)]})
    info = lambda v: io.GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 10, 10, int(10 * v), v)  # noqa: E731
    io.save_scene_gt_info(scene / "scene_gt_info.json", {0: [info(0.95), info(1.0)], 1: [info(0.5)]})
    targets = [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1}, {"scene_id": 0, "im_id": 0, "obj_id": 2, "inst_count": 1},
               {"scene_id": 0, "im_id": 1, "obj_id": 1, "inst_count": 1}]
    io.save_test_targets(root / "test_targets_bop19.json", targets)
    assert bench.restrict_targets(root, (1,), None) == [targets[0], targets[2]]
    assert bench.restrict_targets(root, (1, 2), 0.9) == targets[:2]
    assert io.load_test_targets(root / "test_targets_all.json") == targets  # the full list is kept


def test_read_timings_keeps_the_last_line_and_skips_a_torn_one(tmp_path):
    csv = tmp_path / "ppf_lm-test.csv"
    lines = [{"scene_id": 0, "im_id": 0, "targets": [{"obj_id": 1, "seconds": 1.0}]},
             {"scene_id": 0, "im_id": 0, "targets": [{"obj_id": 1, "seconds": 2.0}]}]
    timings_path(csv).write_text("".join(json.dumps(x) + "\n" for x in lines) + '{"scene_id": 0, "im')
    assert read_timings(csv) == {(0, 0): [{"obj_id": 1, "seconds": 2.0}]}
    assert read_timings(tmp_path / "fpfh_lm-test.csv") == {}
