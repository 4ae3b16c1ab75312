"""The demo, end to end, with no external data: the project's demo parts, a noisy synthetic test set
with occlusion, 3DPVNet trained for each part (reused when present), poses estimated by 3DPVNet and by
the PPF baseline, both evaluated, and ``report.html``: the overlays (and a Rerun recording of them in 3D,
``show-3dpvnet.rrd``), the votes of one object and the accuracy/time table. The first scene's frames are
also written as a ROS 2 bag (``bag/``, MCAP: 16UC1 depth, camera_info, rgb8 colour) to try
``patchvote estimate-bag`` on (see :data:`BAG_TOPICS`). Every stage reuses what an earlier run left in the
same folder."""
from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from patchvote.bop.dataset import BopDataset
from patchvote.bop.io import atomic_write, load_models_info, save_json
from patchvote.bop.results import read_results
from patchvote.config import Config
from patchvote.errors import PatchvoteError
from patchvote.estimate import FrameContext, PatchVoteEstimator
from patchvote.metrics import evaluate
from patchvote.rosbag import Topics, write_frames_bag
from patchvote.runner import MethodSpec, estimate_dataset
from patchvote.segment.masks import object_cloud
from patchvote.show import show_results, vote_picture
from patchvote.synth.objects import write_demo_models
from patchvote.synth.scenes import SynthConfig, generate_dataset
from patchvote.train.catalog import train_objects

__all__ = ["DemoConfig", "run_demo", "BAG_TOPICS", "BAG_FRAME_ID"]

# The demo bag's topics and camera frame, as a RealSense driver names its registered streams.
BAG_TOPICS = Topics("/camera/aligned_depth_to_color/image_raw", "/camera/aligned_depth_to_color/camera_info",
                    "/camera/color/image_raw")
BAG_FRAME_ID = "camera_color_optical_frame"

# Sized for about ten minutes on two CPU cores, two parts at a time (docs/RESULTS.md has the fast
# preset's figures): 128 views, the fast schedule scaled to 48 epochs.
DEMO_TRAINING = {"data": {"views": 128}, "train": {"epochs": 48, "lr_steps": (32, 42)}}


@dataclass(frozen=True)
class DemoConfig:
    """scenes x images: the synthetic test set; training: Config.replace overrides of the fast preset;
    workers: parts trained at once (one process and one thread each); methods: what is compared;
    pictures: overlay images in the report; seed."""

    scenes: int = 2
    images: int = 4
    training: dict = field(default_factory=lambda: DEMO_TRAINING)
    workers: int = 2
    methods: tuple[str, ...] = ("3dpvnet", "ppf")
    pictures: int = 4
    seed: int = 0


def _say(step: int, total: int, text: str) -> None:
    print(f"[{step}/{total}] {text}", flush=True)


def run_demo(out_dir: str | Path, config: DemoConfig = DemoConfig()) -> Path:
    """Run the demo into ``out_dir``. Returns: the path of report.html."""
    start = time.perf_counter()
    out = Path(out_dir)
    steps = 6
    _say(1, steps, "demo parts -> models/")
    models = write_demo_models(out / "models")
    infos = load_models_info(models / "models_info.json")

    _say(2, steps, f"synthetic test set ({config.scenes} scenes x {config.images} images, occlusion, sensor noise) -> test-data/")
    data = out / "test-data"
    if not (data / "test_targets_bop19.json").exists():
        generate_dataset(models, data, SynthConfig(scenes=config.scenes, images=config.images, distractors=3,
                                                   seed=config.seed, overwrite=True))
    if not (out / "bag" / "metadata.yaml").exists():
        _write_bag(out / "bag", BopDataset(data))

    _say(3, steps, f"training 3DPVNet for objects {sorted(infos)}, {config.workers} at a time -> checkpoints/")
    cfg = Config.preset("fast").replace(**config.training)
    runs = train_objects(models, infos, sorted(infos), out / "checkpoints", cfg, workers=config.workers, resume=True)
    failed = [r for r in runs if r.error]
    if failed:
        raise PatchvoteError(f"demo: training object {failed[0].obj_id} failed: {failed[0].error}")
    train_seconds = {r.obj_id: r.seconds for r in runs if r.seconds > 0}

    _say(4, steps, f"estimating poses with {', '.join(config.methods)} (ground-truth masks) -> results/")
    csvs = {}
    for method in config.methods:
        source = str(out / "checkpoints") if method == "3dpvnet" else str(models)
        csvs[method] = out / "results" / f"{method}_demo-test.csv"
        estimate_dataset(data, MethodSpec(method, source), "gt", csvs[method])

    _say(5, steps, "evaluating (ADD(-S), BOP AR) and drawing the overlays -> show-*/")
    dataset = BopDataset(data)
    scores, shown = {}, {}
    for method, csv in csvs.items():
        rows = read_results(csv)
        scores[method] = evaluate(dataset, rows, metrics=("add", "bop"), progress=False)
        save_json(csv.with_name(csv.stem + "_eval.json"), scores[method])
        rerun = out / "show-3dpvnet.rrd" if method == "3dpvnet" else None
        shown[method] = show_results(data, csv, out / f"show-{method}", images=config.pictures, progress=False,
                                     rerun=rerun)

    _say(6, steps, "votes of one object -> votes.png; report.html")
    votes_png = _votes_picture(out, dataset)
    report = _report(out, scores, shown, votes_png, train_seconds)
    print()
    print(_summary_table(scores))
    print(f"\ndemo finished in {time.perf_counter() - start:.0f} s; open {report.resolve()}")
    return report


def _write_bag(path: Path, dataset: BopDataset) -> Path:
    """The first scene's frames as a ROS 2 bag, 10 Hz from an arbitrary start time."""
    start, period = 1_700_000_000 * 10**9, 100_000_000
    frames = [(start + n * period, f.depth, f.K, f.rgb)
              for n, f in enumerate(dataset.frames(scene_ids=dataset.scene_ids()[:1], load_masks=False))]
    return write_frames_bag(path, frames, BAG_TOPICS, BAG_FRAME_ID)


def _votes_picture(out: Path, dataset: BopDataset) -> Path:
    estimator = PatchVoteEstimator.load(out / "checkpoints")
    frame = next(iter(dataset.frames()))
    inst = max(frame.instances, key=lambda i: i.info.visib_fract)
    cloud = object_cloud(frame.depth, frame.K, inst.mask_visib)
    return vote_picture(estimator, inst.obj_id, cloud, out / "votes.png", inst.T_m2c, FrameContext(frame.depth, frame.K)).png


def _rows(scores: dict) -> list[tuple[str, float, float, float]]:
    """(method, ADD(-S) accuracy, AR, mean ms per estimated object: image time x images / estimates)."""
    return [(m, r["all"]["add"]["accuracy"], r["all"]["bop"]["ar"],
             1000 * r["time_per_image_s"] * r["counts"]["images"] / max(r["counts"]["estimates"], 1))
            for m, r in scores.items()]


def _summary_table(scores: dict) -> str:
    lines = [f"{'method':10s} {'ADD(-S)@0.1d':>13s} {'BOP AR':>7s} {'ms / object':>12s}"]
    for m, add, ar, t in _rows(scores):
        lines.append(f"{m:10s} {100 * add:12.1f}% {100 * ar:6.1f}% {t:12.0f}")
    return "\n".join(lines)


def _report(out: Path, scores: dict, shown: dict, votes_png: Path, train_seconds: dict) -> Path:
    e = html.escape
    parts = ["<!doctype html><meta charset='utf-8'><title>patchvote demo</title>",
             "<style>body{font-family:sans-serif;max-width:1400px;margin:auto}img{max-width:49%;margin:2px}"
             "table{border-collapse:collapse}td,th{border:1px solid #999;padding:4px 8px;text-align:right}</style>",
             "<h1>patchvote demo</h1><p>Demo parts, synthetic noisy frames with occlusion, ground-truth masks. "
             "Green: correct by ADD(-S) &lt; 0.1 d; red: wrong; white: ground truth.</p>",
             "<h2>Accuracy and time</h2><table><tr><th>method</th><th>ADD(-S)@0.1d</th><th>BOP AR</th><th>ms / object</th></tr>"]
    for m, add, ar, t in _rows(scores):
        parts.append(f"<tr><td>{e(m)}</td><td>{100 * add:.1f} %</td><td>{100 * ar:.1f} %</td><td>{t:.0f}</td></tr>")
    parts.append("</table>")
    if train_seconds:
        parts.append("<p>Training: " + ", ".join(f"object {o}: {s:.0f} s" for o, s in train_seconds.items()) + "</p>")
    for method, index in shown.items():
        idx = json.loads(Path(index).read_text())
        parts.append(f"<h2>{e(method)}</h2>")
        if idx.get("rerun"):
            rrd = (Path(index).parent / idx["rerun"]).resolve().relative_to(out.resolve())
            parts.append(f"<p>In 3D: <a href='{e(str(rrd))}'>{e(str(rrd))}</a>, a Rerun recording (open it with "
                         f"<code>rerun {e(str(rrd))}</code>, from <code>pip install rerun-sdk</code>).</p>")
        for im in idx["images"]:
            rel = (Path(index).parent / im["png"]).relative_to(out)
            parts.append(f"<img src='{e(str(rel))}' title='scene {im['scene_id']} image {im['im_id']}'>")
    parts.append(f"<h2>Votes of one object</h2><img src='{e(votes_png.name)}' style='max-width:100%'>")
    report = out / "report.html"
    atomic_write(report, lambda tmp: tmp.write_text("\n".join(parts)))
    return report
