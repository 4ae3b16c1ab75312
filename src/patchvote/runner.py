"""Estimation over a BOP dataset: which objects to find in which image, their masks, the estimator,
and the results CSV. Resumable (images already in the CSV are skipped) and parallel over frames, on
worker processes or on a Ray cluster.

Beside RESULTS.csv, ``RESULTS.csv.timings.jsonl`` gets one JSON line per image, written before the
image's rows: ``{"scene_id", "im_id", "targets": [{"obj_id", "seconds", "estimates", "stages"}]}``, the
wall time of each target (cloud cut and estimation, seconds) and its first estimate's stage timings.
A line may repeat for an image that was re-run after a kill; :func:`read_timings` keeps the last."""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.bop.io import load_test_targets
from patchvote.bop.results import ResultRow, ResultsAppender
from patchvote.errors import ConfigError, PatchvoteError
from patchvote.estimate import PoseEstimate, PoseEstimator, Skip, Target

__all__ = ["MethodSpec", "build_estimator", "image_targets", "estimate_frame", "estimate_in_frame", "estimate_depth",
           "estimate_dataset", "RunSummary", "timings_path", "read_timings"]

log = logging.getLogger(__name__)
METHODS = ("3dpvnet", "ppf", "fpfh")


@dataclass(frozen=True)
class MethodSpec:
    """How to build an estimator in any process. method: '3dpvnet' | 'ppf' | 'fpfh'; source: the
    checkpoints folder (3dpvnet) or the BOP models folder (baselines); obj_ids: None for all."""

    method: str
    source: str
    obj_ids: tuple[int, ...] | None = None


def build_estimator(spec: MethodSpec) -> PoseEstimator:
    ids = list(spec.obj_ids) if spec.obj_ids is not None else None
    if spec.method == "3dpvnet":
        from patchvote.estimate import Estimator

        return Estimator.load(spec.source, ids)
    if spec.method == "ppf":
        from patchvote.baselines.ppf import PPFEstimator

        return PPFEstimator.from_models(spec.source, ids)
    if spec.method == "fpfh":
        from patchvote.baselines.fpfh import FPFHEstimator

        return FPFHEstimator.from_models(spec.source, ids)
    raise ConfigError(f"--method: expected one of {', '.join(METHODS)}, got '{spec.method}'")


def image_targets(dataset: BopDataset, targets_file: str | Path | None = None, instances: int | None = None,
                  obj_ids: list[int] | None = None) -> dict[tuple[int, int], dict[int, int]]:
    """(scene_id, im_id) -> {obj_id: instance count}: ``instances`` of each of ``obj_ids`` (None: every
    object of models_info.json) in every image of the split when ``instances`` is given (datasets without
    targets or ground truth), else from ``targets_file``, else the dataset's test_targets_bop19.json, else
    every annotated instance of the split."""
    if instances is not None:
        if instances < 1:
            raise ConfigError(f"--instances: expected at least 1, got {instances}")
        objs = sorted(obj_ids) if obj_ids else sorted(dataset.models_info)
        return {(s, i): {o: instances for o in objs} for s in dataset.scene_ids() for i in sorted(dataset.scene_camera(s))}
    path = Path(targets_file) if targets_file else dataset.root / "test_targets_bop19.json"
    out: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    if targets_file or path.exists():
        for t in load_test_targets(path):
            out[(t["scene_id"], t["im_id"])][t["obj_id"]] = t["inst_count"]
        return dict(out)
    for scene_id in dataset.scene_ids():
        for im_id, gts in dataset.scene_gt(scene_id).items():
            for g in gts:
                out[(scene_id, im_id)][g.obj_id] = out[(scene_id, im_id)].get(g.obj_id, 0) + 1
    return dict(out)


def estimate_frame(dataset: BopDataset, masks, estimator: PoseEstimator, scene_id: int, im_id: int,
                   wanted: dict[int, int]) -> tuple[list[ResultRow], list[Skip], list[dict]]:
    """Find the wanted objects in one image. Returns: its result rows (one shared time, seconds, for
    the whole image: masks and estimation), the targets skipped, with reasons, and each target's
    timing ``{"obj_id", "seconds", "estimates", "stages"}`` (targets estimated one at a time)."""
    start = time.perf_counter()
    try:
        frame = dataset.frame(scene_id, im_id, load_rgb=masks.name == "maskrcnn", load_masks=masks.name == "gt")
        if frame.depth is None:
            raise PatchvoteError(f"scene {scene_id} image {im_id}: no depth image")
    except PatchvoteError as e:
        return [], [Skip(o, str(e)) for o in wanted], []
    found, skips, times = estimate_in_frame(frame, masks, estimator, wanted)
    seconds = time.perf_counter() - start
    rows = [ResultRow(scene_id, im_id, e.obj_id, e.score, e.R, e.t, seconds) for e in found]
    return rows, skips, times


def estimate_in_frame(frame: Frame, masks, estimator: PoseEstimator,
                      wanted: dict[int, int]) -> tuple[list[PoseEstimate], list[Skip], list[dict]]:
    """The core of :func:`estimate_frame`, on a loaded frame (also for frames outside a dataset).

    Targets: a class-specific source's detections, up to twice the instance count per object (a single
    detection holding them all); a class-agnostic source's segments (``Detection.segment``), the best
    ``max(2 count, 4)`` per object by its score, each holding its ``Detection.instances``. A segment
    offered to several objects goes to the one whose best pose scores highest. Per object, the
    ``wanted`` best poses are kept. Returns: estimates grouped by object, best first; skips; timings."""
    try:
        if masks.name == "plane":
            detections = masks.masks(frame, set(wanted), counts=dict(wanted))
        else:
            detections = masks.masks(frame, set(wanted))
    except PatchvoteError as e:
        return [], [Skip(o, str(e)) for o in wanted], []
    by_obj = defaultdict(list)
    for d in detections:
        by_obj[d.obj_id].append(d)
    targets, skips = [], []
    for obj_id, count in wanted.items():
        dets = by_obj.get(obj_id, [])
        if not dets:
            skips.append(Skip(obj_id, "no mask/detection"))
        if any(d.segment is not None for d in dets):
            targets += [(Target(obj_id, mask=d.mask, max_instances=d.instances or 1), d.segment)
                        for d in dets[: max(count * 2, 4)]]
            continue
        # one detection for several instances: a segment that may hold all of them
        each = count if len(dets) == 1 else 1
        targets += [(Target(obj_id, mask=d.mask, max_instances=each), None) for d in dets[: max(count * 2, 1)]]
    estimates, times = [], []
    for target, segment in targets:
        t0 = time.perf_counter()
        found = estimator.estimate(frame.depth, frame.K, [target])
        times.append({"obj_id": target.obj_id, "seconds": time.perf_counter() - t0, "estimates": len(found),
                      "stages": dict(found[0].timings) if found else {}})
        estimates += [(e, segment) for e in found]
        skips += estimator.skips
        if not found and not estimator.skips:
            skips.append(Skip(target.obj_id, f"no pose found in a segment of {int(np.sum(target.mask))} px "
                                             f"(no vote cluster / hypothesis)"))
    # A segment offered to several objects: the object whose best pose there scores highest keeps it.
    owner: dict[int, tuple[float, int]] = {}
    for e, segment in estimates:
        if segment is not None and (segment not in owner or e.score > owner[segment][0]):
            owner[segment] = (e.score, e.obj_id)
    best = defaultdict(list)
    for e, segment in sorted(estimates, key=lambda x: -x[0].score):
        if segment is not None and owner[segment][1] != e.obj_id and len(wanted) > 1:
            continue
        if len(best[e.obj_id]) < wanted[e.obj_id]:
            best[e.obj_id].append(e)
    return [e for o in best for e in best[o]], skips, times


def estimate_depth(estimator: PoseEstimator, depth, K, wanted: dict[int, int], masks) -> tuple[list[PoseEstimate], list[Skip]]:
    """One frame of your own camera with a mask source (e.g. plane masks), as :func:`estimate_in_frame`.
    Args: depth (H, W) mm; K (3, 3); wanted: obj_id -> instances; masks: a MaskSource that needs only the
    depth ('plane', or 'json' for scene 0 image 0). Returns: the estimates, best first per object, and
    the skips with their reasons."""
    frame = Frame(0, 0, np.asarray(K, dtype=np.float64), None, np.asarray(depth, dtype=np.float32), ())
    found, skips, _ = estimate_in_frame(frame, masks, estimator, wanted)
    return found, skips


# ------------------------------------------------------------------------------------ parallel workers
_state: dict = {}


def _init_worker(root: str, split: str, spec: MethodSpec, masks_spec: str, threads: int | None = None) -> None:
    from patchvote.segment.sources import open_mask_source

    import torch

    if threads:
        torch.set_num_threads(threads)
    dataset = BopDataset(root, split)
    estimator = build_estimator(spec)
    estimator.check_models(dataset)
    # Plane masks scale with the objects' diameters: the checkpoints' own (3DPVNet), else the dataset's.
    objects = getattr(estimator, "objects", None)
    diameters = {o: m.info.diameter for o, m in objects.items()} if isinstance(objects, dict) else None
    _state.update(dataset=dataset, masks=open_mask_source(masks_spec, dataset, diameters=diameters), estimator=estimator)


def _work(job: tuple[int, int, dict[int, int]]):
    scene_id, im_id, wanted = job
    rows, skips, times = estimate_frame(_state["dataset"], _state["masks"], _state["estimator"], scene_id, im_id, wanted)
    return scene_id, im_id, rows, skips, times


class _RayWorker:
    def __init__(self, *args):
        _init_worker(*args)

    def work(self, job):
        return _work(job)


@dataclass(frozen=True)
class RunSummary:
    """images: processed in this run; skipped_images: already in the CSV; estimates: rows written
    in this run; skips: targets without a pose, with reasons; seconds: wall time."""

    images: int
    skipped_images: int
    estimates: int
    skips: list[tuple[int, int, Skip]]
    seconds: float


def estimate_dataset(root: str | Path, spec: MethodSpec, masks_spec: str, out_csv: str | Path, split: str = "test",
                     targets_file: str | Path | None = None, workers: int = 1, ray_address: str | None = None,
                     progress: bool = True, instances: int | None = None) -> RunSummary:
    """Estimate the poses of every target of a dataset split into a BOP results CSV, appending image
    by image; images already in the CSV are skipped, so a killed run continues where it stopped.

    Args: root: BOP dataset folder; spec: the method; masks_spec: 'gt' | SEGM.json | 'maskrcnn:CKPT' |
    'plane[:...]'; out_csv: METHOD_DATASET-SPLIT.csv; workers: processes on this machine; ray_address: a
    Ray cluster ('local' starts one here), overriding workers; instances: look for this many instances of
    each object (spec.obj_ids, else all) in every image instead of the targets (see image_targets).
    """
    start = time.perf_counter()
    init = (str(Path(root)), split, spec, masks_spec)
    _init_worker(*init)  # refuse a bad method, checkpoint or --masks before writing anything
    dataset = _state["dataset"]
    appender = ResultsAppender(out_csv)
    targets = image_targets(dataset, targets_file, instances, list(spec.obj_ids) if spec.obj_ids else None)
    if spec.obj_ids is not None:
        keep = set(spec.obj_ids)
        targets = {k: w for k, v in targets.items() if (w := {o: c for o, c in v.items() if o in keep})}
    known = {(s, i) for s in dataset.scene_ids() for i in dataset.scene_camera(s)}
    missing = sorted(set(targets) - known)
    if missing:
        raise ConfigError(f"targets name images that are not in {dataset.root / split}: e.g. scene {missing[0][0]} image {missing[0][1]}")
    jobs = [(s, i, targets[(s, i)]) for (s, i) in sorted(targets) if (s, i) not in appender.done]
    skips: list[tuple[int, int, Skip]] = []
    n_rows = 0
    bar = tqdm(total=len(jobs), desc=f"estimate {spec.method}", unit="image", disable=not progress)
    timings = timings_path(out_csv)
    for scene_id, im_id, rows, sk, times in _run(jobs, init, workers, ray_address):
        with open(timings, "a") as fh:
            fh.write(json.dumps({"scene_id": scene_id, "im_id": im_id, "targets": times}) + "\n")
        appender.append(scene_id, im_id, rows)
        n_rows += len(rows)
        skips += [(scene_id, im_id, s) for s in sk]
        for s in sk:
            log.info("scene %d image %d object %d: no pose: %s", scene_id, im_id, s.obj_id, s.reason)
        bar.update(1)
    bar.close()
    return RunSummary(len(jobs), len(targets) - len(jobs), n_rows, skips, time.perf_counter() - start)


def timings_path(out_csv: str | Path) -> Path:
    """The per-target timings file written beside a results CSV."""
    out_csv = Path(out_csv)
    return out_csv.with_name(out_csv.name + ".timings.jsonl")


def read_timings(out_csv: str | Path) -> dict[tuple[int, int], list[dict]]:
    """(scene_id, im_id) -> the targets' timings of that image (the last line written for it); {} when
    the file is missing. A torn last line (a killed run) is ignored."""
    path = timings_path(out_csv)
    out: dict[tuple[int, int], list[dict]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        out[(int(d["scene_id"]), int(d["im_id"]))] = d["targets"]
    return out


def _run(jobs, init, workers: int, ray_address: str | None) -> Iterator:
    if not jobs:
        return
    if ray_address:
        import ray
        from ray.util import ActorPool

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 include_dashboard=False, log_to_driver=False)
        n = max(1, workers)
        pool = ActorPool([ray.remote(num_cpus=1)(_RayWorker).remote(*init, 1) for _ in range(n)])
        yield from pool.map_unordered(lambda actor, job: actor.work.remote(job), jobs)
        return
    if workers <= 1:  # in this process, whose state estimate_dataset prepared
        for job in jobs:
            yield _work(job)
        return
    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(*init, 1)) as pool:
        yield from pool.imap_unordered(_work, jobs)
