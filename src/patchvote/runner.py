"""Estimation over a BOP dataset: which objects to find in which image, their masks, the estimator,
and the results CSV. Resumable (images already in the CSV are skipped) and parallel over frames, on
worker processes or on a Ray cluster.

Beside RESULTS.csv, ``RESULTS.csv.timings.jsonl`` gets one JSON line per image, written before the
image's rows: ``{"scene_id", "im_id", "targets": [{"obj_id", "seconds", "estimates", "stages"}]}``, each
target's first estimate's stage timings and their sum, seconds (the cloud's cut included; null for a
target without a pose).
A line may repeat for an image that was re-run after a kill; :func:`read_timings` keeps the last."""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import multiprocessing as mp
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.bop.results import ResultRow, ResultsAppender, parse_result_name
from patchvote.config import apply_settings, setting_section
from patchvote.errors import BopFormatError, ConfigError, EstimationError, PatchvoteError
from patchvote.estimate import PoseEstimate, PoseEstimator, Skip, Target
from patchvote.geometry.camera import check_K
from patchvote.methods import CLASSIC, METHODS, uses_checkpoints
from patchvote.workers import die_with_parent, use_threads

__all__ = ["MethodSpec", "build_estimator", "image_targets", "load_frame", "estimate_frame", "classic_sections",
           "estimate_in_frame", "estimate_depth", "estimate_dataset", "RunSummary", "code_fingerprint", "content_fingerprint",
           "input_content", "run_record",
           "timings_path", "read_timings"]

log = logging.getLogger(__name__)
RAY_RETRIES = 3  # restarts of a Ray worker that died, and retries of the image it was estimating


@dataclass(frozen=True)
class MethodSpec:
    """How to build an estimator in any process. method: one of METHODS ('ppf-backend': PPF's
    hypotheses through 3DPVNet's back-end, ``patchvote.pipeline``; '3dpvnet-classic': 3DPVNet without
    it, the paper's ICP of the clusters); source: the checkpoints folder (``uses_checkpoints``) or the
    BOP models folder (baselines); obj_ids: None for all; settings: ``section.key=value``
    changes of the method's configuration (``config.apply_settings``)."""

    method: str
    source: str
    obj_ids: tuple[int, ...] | None = None
    settings: tuple[str, ...] = ()


def classic_sections(method: str) -> frozenset[str]:
    """The back-end's sections of ``method``'s configuration that ``--set`` refuses: all of them for the
    classic PPF, FPFH and 3DPVNet, which run none of its stages (their score takes ``verify``'s
    defaults), none for the other methods."""
    if method not in CLASSIC:
        return frozenset()
    from patchvote.pipeline import BackendConfig

    return frozenset(f.name for f in dataclasses.fields(BackendConfig))


def method_config(method: str, settings: tuple[str, ...] = ()):
    """The configuration tree of ``method`` with ``settings`` applied (EstimatorConfig, PPFConfig or
    FPFHConfig). Raises ConfigError for an unknown method or setting."""
    if uses_checkpoints(method):
        from patchvote.estimate import EstimatorConfig as cls
    elif method in ("ppf", "ppf-backend"):
        from patchvote.baselines.ppf import PPFConfig as cls
    elif method in ("fpfh", "fpfh-backend"):
        from patchvote.baselines.fpfh import FPFHConfig as cls
    else:
        raise ConfigError(f"--method: expected one of {', '.join(METHODS)}, got '{method}'")
    config = apply_settings(cls(), settings)
    if any(setting_section(s) in classic_sections(method) for s in settings):
        raise ConfigError(f"--set: the classic {method} has no back-end stages; use --method {method}-backend")
    return config


def build_estimator(spec: MethodSpec) -> PoseEstimator:
    ids = list(spec.obj_ids) if spec.obj_ids is not None else None
    config = method_config(spec.method, spec.settings)
    if uses_checkpoints(spec.method):
        from patchvote.estimate import PatchVoteEstimator

        return PatchVoteEstimator.load(spec.source, ids, config, classic=spec.method == "3dpvnet-classic")
    if spec.method.startswith("ppf"):
        from patchvote.baselines.ppf import PPFEstimator

        return PPFEstimator.from_models(spec.source, ids, config, backend=spec.method.endswith("-backend"))
    from patchvote.baselines.fpfh import FPFHEstimator

    return FPFHEstimator.from_models(spec.source, ids, config, backend=spec.method.endswith("-backend"))


def image_targets(dataset: BopDataset, targets_file: str | Path | None = None, instances: int | None = None,
                  obj_ids: list[int] | None = None) -> dict[tuple[int, int], dict[int, int]]:
    """(scene_id, im_id) -> {obj_id: instance count}: ``instances`` of each of ``obj_ids`` (None: every
    object of models_info.json) in every image of the split when ``instances`` is given (datasets without
    targets or ground truth), else by :meth:`BopDataset.targets` (the rule the evaluation uses)."""
    if instances is not None:
        if instances < 1:
            raise ConfigError(f"--instances: expected at least 1, got {instances}")
        objs = sorted(obj_ids) if obj_ids else sorted(dataset.models_info)
        return {(s, i): {o: instances for o in objs} for s in dataset.scene_ids() for i in sorted(dataset.scene_camera(s))}
    out: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in dataset.targets(targets_file)[0]:
        out[(t["scene_id"], t["im_id"])][t["obj_id"]] = t["inst_count"]
    return dict(out)


def load_frame(dataset: BopDataset, scene_id: int, im_id: int, load_rgb: bool = False, load_masks: bool = False) -> Frame:
    """One frame, checked for estimation: its depth image exists and has valid pixels and its K fits
    it. Raises PatchvoteError naming the file."""
    frame = dataset.frame(scene_id, im_id, load_rgb=load_rgb, load_masks=load_masks)
    depth_path = dataset.scene_dir(scene_id) / "depth" / f"{im_id:06d}.png"
    if frame.depth is None:
        raise BopFormatError(depth_path, "depth image not found")
    check_K(frame.K, frame.depth.shape, where=f"{dataset.scene_dir(scene_id) / 'scene_camera.json'}: image {im_id} cam_K")
    if not (frame.depth > 0).any():
        raise BopFormatError(depth_path, "no valid depth pixel (all zero)")
    return frame


def estimate_frame(dataset: BopDataset, masks, estimator: PoseEstimator, scene_id: int, im_id: int,
                   wanted: dict[int, int], min_score: float = 0.0) -> tuple[list[ResultRow], list[Skip], list[dict]]:
    """Find the wanted objects in one image. Returns: its result rows (one shared time, seconds, for
    the whole image: masks and estimation), the targets skipped, with reasons, and each target's
    timing ``{"obj_id", "seconds", "estimates", "stages"}``.
    Raises PatchvoteError when the image's input cannot be used (unreadable files, wrong K or depth
    scale): the image is then not done, and a re-run after fixing the input estimates it."""
    start = time.perf_counter()
    frame = load_frame(dataset, scene_id, im_id, load_rgb=masks.name == "maskrcnn" or estimator.uses_colour,
                       load_masks=masks.name == "gt")
    found, skips, times = estimate_in_frame(frame, masks, estimator, wanted, min_score)
    seconds = time.perf_counter() - start
    rows = [ResultRow(scene_id, im_id, e.obj_id, e.score, e.R, e.t, seconds) for e in found]
    return rows, skips, times


def estimate_in_frame(frame: Frame, masks, estimator: PoseEstimator, wanted: dict[int, int],
                      min_score: float = 0.0) -> tuple[list[PoseEstimate], list[Skip], list[dict]]:
    """The core of :func:`estimate_frame`, on a loaded frame (also for frames outside a dataset). Each
    target's cloud is cut, and its scale checked, by the estimator (``Target.mask``).

    Targets: a class-specific source's detections, up to twice the instance count per object (a single
    detection holding them all); a class-agnostic source's segments (``Detection.segment``), the best
    ``max(2 count, 4)`` per object by its score, each holding its ``Detection.instances``; a whole
    scene (``Detection.whole_scene``), searched for all the object's instances. A segment offered to
    several objects goes to the one whose best pose scores highest. Per object, the ``wanted`` best
    poses scoring at least ``min_score`` are kept. Every wanted object gets a pose or a skip saying why
    not (no mask, no pose, its segments taken by other objects, its poses below ``min_score``).
    Returns: estimates grouped by object, best first; skips; timings."""
    try:  # a frame the source finds nothing usable in (no support plane...): a skip, not a failure
        detections = masks.masks(frame, set(wanted), counts=dict(wanted))
    except EstimationError as e:
        return [], [Skip(o, str(e)) for o in wanted], []
    by_obj = defaultdict(list)
    for d in detections:
        by_obj[d.obj_id].append(d)
    targets, skips = [], []
    for obj_id, count in wanted.items():
        dets = by_obj.get(obj_id, [])
        if not dets:
            skips.append(Skip(obj_id, masks.cannot(obj_id) or "no mask/detection"))
        if any(d.whole_scene for d in dets):
            chosen = [(d, count, None) for d in dets[:1]]
        elif any(d.segment is not None for d in dets):
            chosen = [(d, d.instances or 1, d.segment) for d in dets[: max(count * 2, 4)]]
        else:  # one detection for several instances: a segment that may hold all of them
            each = count if len(dets) == 1 else 1
            chosen = [(d, each, None) for d in dets[: max(count * 2, 1)]]
        targets += [(Target(obj_id, mask=d.mask, max_instances=each, whole_scene=d.whole_scene), segment)
                    for d, each, segment in chosen]
    # One call: the objects of a whole scene share its places, and a mask that no instance of its object
    # can fill is told from depth in other units by the frame's other masks.
    found = estimator.estimate(frame.depth, frame.K, [t for t, _ in targets], frame.rgb if estimator.uses_colour else None)
    times = []
    for i, (target, _) in enumerate(targets):
        mine = [e for e in found if e.target == i]
        times.append({"obj_id": target.obj_id, "estimates": len(mine), "stages": dict(mine[0].timings) if mine else {},
                      "seconds": sum(mine[0].timings.values()) if mine else None})
        if not mine and not any(s.obj_id == target.obj_id for s in estimator.skips):
            skips.append(Skip(target.obj_id, "no pose in the whole scene (none found, or each where another object's "
                                             "pose scored higher)" if target.whole_scene else
                              f"no pose found in a segment of {int(target.mask.sum())} pixels"))
    estimates = [(e, targets[e.target][1]) for e in found]
    skips += estimator.skips
    # A segment offered to several objects: the object whose best pose there scores highest keeps it.
    owner: dict[int, tuple[float, int]] = {}
    for e, segment in estimates:
        if segment is not None and (segment not in owner or e.score > owner[segment][0]):
            owner[segment] = (e.score, e.obj_id)
    best, lost, low = defaultdict(list), defaultdict(int), defaultdict(list)
    for e, segment in sorted(estimates, key=lambda x: -x[0].score):
        if segment is not None and owner[segment][1] != e.obj_id and len(wanted) > 1:
            lost[e.obj_id] += 1
        elif e.score < min_score:
            low[e.obj_id].append(e.score)
        elif len(best[e.obj_id]) < wanted[e.obj_id]:
            best[e.obj_id].append(e)
    skipped = {s.obj_id for s in skips}
    for obj_id in wanted:
        if best[obj_id] or obj_id in skipped:
            continue
        if low[obj_id]:
            skips.append(Skip(obj_id, f"its best pose scored {low[obj_id][0]:.2f}, below --min-score {min_score:g}"))
        elif lost[obj_id]:
            skips.append(Skip(obj_id, f"the {lost[obj_id]} segment(s) it was found in went to other objects, "
                                      f"whose poses there scored higher"))
    return [e for o in best for e in best[o]], skips, times


def estimate_depth(estimator: PoseEstimator, depth, K, wanted: dict[int, int], masks, min_score: float = 0.0,
                   rgb=None) -> tuple[list[PoseEstimate], list[Skip]]:
    """One frame of your own camera with a mask source (e.g. plane masks, or none), as
    :func:`estimate_in_frame`. Args: depth (H, W) mm; K (3, 3); wanted: obj_id -> instances; masks: a
    MaskSource of one frame ('plane', 'none', 'maskrcnn' on rgb, or 'json' for scene 0 image 0); min_score:
    poses scoring less are left out; rgb (H, W, 3) uint8 or None: what 'maskrcnn' segments, and the
    verification's colour factor. Returns:
    the estimates, best first per object, and the skips with their reasons."""
    frame = Frame(0, 0, np.asarray(K, dtype=np.float64), rgb, np.asarray(depth, dtype=np.float32), ())
    found, skips, _ = estimate_in_frame(frame, masks, estimator, wanted, min_score)
    return found, skips


# ------------------------------------------------------------------------------------ parallel workers
_state: dict = {}


def _init_worker(root: str, split: str, spec: MethodSpec, masks_spec: str, min_score: float = 0.0,
                 threads: int | None = None) -> None:
    from patchvote.segment.sources import open_mask_source

    if threads:
        use_threads(threads)
    dataset = BopDataset(root, split)
    estimator = build_estimator(spec)
    estimator.check_models(dataset)
    # Plane masks scale with the objects' diameters: the checkpoints' own (3DPVNet), else the dataset's.
    objects = getattr(estimator, "objects", None)
    diameters = {o: m.info.diameter for o, m in objects.items()} if isinstance(objects, dict) else None
    _state.update(dataset=dataset, masks=open_mask_source(masks_spec, dataset, diameters=diameters), estimator=estimator,
                  min_score=min_score)


def _init_pool_worker(*args) -> None:
    die_with_parent()
    _init_worker(*args)


def _work(job: tuple[int, int, dict[int, int]]):
    """One image in a worker: (scene_id, im_id, rows, skips, timings, failure); failure is None, or
    why the image's input could not be used (then nothing else is returned)."""
    scene_id, im_id, wanted = job
    try:
        rows, skips, times = estimate_frame(_state["dataset"], _state["masks"], _state["estimator"], scene_id, im_id, wanted,
                                            _state["min_score"])
    except PatchvoteError as e:
        return scene_id, im_id, [], [], [], str(e)
    return scene_id, im_id, rows, skips, times, None


class _RayWorker:
    def __init__(self, *args):
        _init_worker(*args)

    def work(self, job):
        return _work(job)


@dataclass(frozen=True)
class RunSummary:
    """images: processed in this run; skipped_images: already in the CSV; estimates: rows written
    in this run; skips: targets without a pose, with reasons; seconds: wall time; failed: images
    whose input could not be used (scene_id, im_id, why), not recorded as done; run: the run record
    of the CSV's rows (see run_record)."""

    images: int
    skipped_images: int
    estimates: int
    skips: list[tuple[int, int, Skip]]
    seconds: float
    failed: list[tuple[int, int, str]] = field(default_factory=list)
    run: dict = field(default_factory=dict)


def estimate_dataset(root: str | Path, spec: MethodSpec, masks_spec: str, out_csv: str | Path, split: str = "test",
                     targets_file: str | Path | None = None, workers: int = 1, ray_address: str | None = None,
                     progress: bool = True, instances: int | None = None, min_score: float = 0.0) -> RunSummary:
    """Estimate the poses of every target of a dataset split into a BOP results CSV, appending image
    by image; images already in the CSV are skipped, so a killed run continues where it stopped.

    Args: root: BOP dataset folder; spec: the method; masks_spec: 'gt' | SEGM.json | 'maskrcnn:CKPT' |
    'plane[:...]'; out_csv: METHOD_DATASET-SPLIT.csv; workers: processes on this machine; ray_address: a
    Ray cluster ('local' starts one here), overriding workers; instances: look for this many instances of
    each object (spec.obj_ids, else all) in every image instead of the targets (see image_targets);
    min_score: poses scoring less are not written (the object's skip says so; 0: every pose, as BOP expects).
    """
    start = time.perf_counter()
    parse_result_name(out_csv)
    if not 0 <= min_score <= 1:
        raise ConfigError(f"--min-score: expected a score in [0, 1], got {min_score}")
    init = (str(Path(root)), split, spec, masks_spec, min_score)
    _init_worker(*init)  # refuse a bad method, checkpoint, --masks or targets before writing anything
    dataset = _state["dataset"]
    targets = image_targets(dataset, targets_file, instances, list(spec.obj_ids) if spec.obj_ids else None)
    if spec.obj_ids is not None:
        keep = set(spec.obj_ids)
        targets = {k: w for k, v in targets.items() if (w := {o: c for o, c in v.items() if o in keep})}
    known = {(s, i) for s in dataset.scene_ids() for i in dataset.scene_camera(s)}
    missing = sorted(set(targets) - known)
    if missing:
        raise ConfigError(f"targets name images that are not in {dataset.root / split}: e.g. scene {missing[0][0]} image {missing[0][1]}")
    unknown = sorted({o for v in targets.values() for o in v} - set(dataset.models_info))
    if unknown:
        raise BopFormatError(dataset.models_dir / "models_info.json", f"no entry for target object(s) {unknown}")
    run = run_record(spec, masks_spec, split, targets_file, instances, _state["estimator"].config, min_score)
    appender = ResultsAppender(out_csv, run)
    jobs = [(s, i, targets[(s, i)]) for (s, i) in sorted(targets) if (s, i) not in appender.done]
    before = appender.begun_with or run
    changed = [f"{k} {before.get(k)} -> {v}" for k, v in run.items() if before.get(k) != v]
    if changed and jobs:
        raise ConfigError(f"{out_csv}: its {len(appender.done)} images done were estimated otherwise ("
                          f"{'; '.join(changed)}); resuming would mix two runs in one file: move it away "
                          f"or choose another --out")
    if changed:
        log.warning("%s: complete, reused as it is, though estimated otherwise (%s)", out_csv, "; ".join(changed))
    skips: list[tuple[int, int, Skip]] = []
    n_rows = 0
    bar = tqdm(total=len(jobs), desc=f"estimate {spec.method}", unit="image", disable=not progress)
    timings = timings_path(out_csv)
    _drop_torn_line(timings)
    failed: list[tuple[int, int, str]] = []
    for scene_id, im_id, rows, sk, times, failure in _run(jobs, init, workers, ray_address):
        bar.update(1)
        if failure is not None:
            failed.append((scene_id, im_id, failure))
            log.warning("scene %d image %d: not estimated: %s", scene_id, im_id, failure)
            continue
        with open(timings, "a") as fh:
            fh.write(json.dumps({"scene_id": scene_id, "im_id": im_id, "targets": times}) + "\n")
        appender.append(scene_id, im_id, rows)
        n_rows += len(rows)
        skips += [(scene_id, im_id, s) for s in sk]
        for s in sk:
            log.info("scene %d image %d object %d: no pose: %s", scene_id, im_id, s.obj_id, s.reason)
    bar.close()
    return RunSummary(len(jobs), len(targets) - len(jobs), n_rows, skips, time.perf_counter() - start, failed, before)


def _digest(files: list[Path], base: Path, h=None):
    """The SHA-256 object ``h`` (a new one by default) updated with each file's name relative to
    ``base`` and its bytes."""
    h = h or hashlib.sha256()
    for f in files:
        h.update(f.relative_to(base).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h


@functools.cache
def code_fingerprint() -> str:
    """12 hex digits of a SHA-256 over patchvote's own source files: two runs of the same
    fingerprint ran the same code."""
    package = Path(__file__).parent
    return _digest(sorted(package.rglob("*.py")), package).hexdigest()[:12]


INPUT_SUFFIXES = (".safetensors", ".json", ".ply", ".obj", ".stl")  # the files an input's content is
SKIPPED_INPUTS = ("resume.safetensors", "optimizer.safetensors")  # training state, not what estimation reads


def content_fingerprint(paths: list[str | Path]) -> str | None:
    """12 hex digits of a SHA-256 over the files (a folder: its files of ``INPUT_SUFFIXES`` but
    ``SKIPPED_INPUTS``, recursively) and their relative names; None without any file. Two runs of one
    fingerprint read the same checkpoints, models or masks."""
    h, seen = hashlib.sha256(), False
    for root in map(Path, paths):
        if root.is_file():
            files, base = [root], root.parent
        else:
            files, base = sorted(f for f in root.rglob("*") if f.is_file() and f.suffix in INPUT_SUFFIXES
                                 and f.name not in SKIPPED_INPUTS), root
        _digest(files, base, h)
        seen = seen or bool(files)
    return h.hexdigest()[:12] if seen else None


def input_content(source: str | Path, masks_spec: str) -> dict[str, str | None]:
    """What a run record holds of its inputs' content (content_fingerprint): the source's (checkpoints
    or models) and the masks' files (a segmentation file, a Mask R-CNN's checkpoint folders; none for
    'gt', 'none', 'plane'), so a network trained again in the same folder makes another run."""
    if masks_spec.startswith("maskrcnn:"):
        from patchvote.segment.sources import maskrcnn_options

        mask_files = maskrcnn_options(masks_spec)[0]
    else:
        mask_files = [masks_spec] if Path(masks_spec).is_file() else []
    return {"source_content": content_fingerprint([source]), "masks_content": content_fingerprint(mask_files)}


def run_record(spec: MethodSpec, masks_spec: str, split: str, targets_file: str | Path | None,
               instances: int | None, config, min_score: float = 0.0) -> dict:
    """What produces a results CSV's rows, kept beside it (see ResultsAppender): the method, its
    source and objects, its settings (``config``, the estimator's whole configuration tree), the masks,
    the split, the targets, the least score written, the code, and the content of the source's and the
    masks' files (input_content)."""
    resolved = lambda p: str(Path(p).resolve()) if p is not None and Path(p).exists() else p  # noqa: E731
    return {"method": spec.method, "source": resolved(spec.source),
            "objects": list(spec.obj_ids) if spec.obj_ids is not None else None,
            "masks": resolved(masks_spec), "split": split, "targets": resolved(targets_file),
            "instances": instances, "settings": dataclasses.asdict(config), "min_score": min_score,
            "code": code_fingerprint(), **input_content(spec.source, masks_spec)}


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


def _drop_torn_line(path: Path) -> None:
    """Cut a log file after its last newline (a run killed mid-line, a full disk), so that lines
    appended next stay whole."""
    if not path.exists():
        return
    with open(path, "rb+") as fh:
        data = fh.read()
        if data and not data.endswith(b"\n"):
            fh.truncate(data.rfind(b"\n") + 1)


def _run(jobs, init, workers: int, ray_address: str | None) -> Iterator:
    if not jobs:
        return
    if ray_address:
        import ray
        from ray.util import ActorPool

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 include_dashboard=False, log_to_driver=False)
        n = max(1, workers)
        # A worker that dies (a node lost, a process killed) is restarted and its image estimated again.
        worker = ray.remote(num_cpus=1, max_restarts=RAY_RETRIES, max_task_retries=RAY_RETRIES)(_RayWorker)
        pool = ActorPool([worker.remote(*init, 1) for _ in range(n)])
        try:
            yield from pool.map_unordered(lambda actor, job: actor.work.remote(job), jobs)
        except ray.exceptions.RayActorError as e:  # died more often than it is restarted
            raise PatchvoteError(f"a Ray worker died more than {RAY_RETRIES} times ({e.__class__.__name__}); the images "
                                 f"estimated are kept: re-run to estimate the rest") from None
        return
    if workers <= 1:  # in this process, whose state estimate_dataset prepared
        for job in jobs:
            yield _work(job)
        return
    with mp.get_context("spawn").Pool(workers, initializer=_init_pool_worker, initargs=(*init, 1)) as pool:
        yield from pool.imap_unordered(_work, jobs)
