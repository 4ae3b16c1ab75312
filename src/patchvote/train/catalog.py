"""Training a catalogue of objects at once: one process per object on this machine (one torch thread
each) or one Ray task per object on a cluster. Each object trains into its own checkpoint folder and
resumes on its own; the parent shows one progress line per object. The same for any list of jobs
(``train_jobs``: e.g. one object under several configurations, as the bench's ablations)."""
from __future__ import annotations

import json
import multiprocessing as mp
from multiprocessing.managers import SyncManager
import queue as queue_lib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from tqdm import tqdm

from patchvote.bop.io import ModelInfo
from patchvote.config import Config
from patchvote.errors import PatchvoteError
from patchvote.train.checkpoint import checkpoint_dir
from patchvote.workers import die_with_parent, use_threads

__all__ = ["ObjectRun", "TrainJob", "train_objects", "train_jobs"]


@dataclass(frozen=True)
class ObjectRun:
    """The outcome of one job (an object): folder; epochs done; seconds of this call; metrics: the last
    epoch's log line; error: why it failed (None when it trained or was already complete)."""

    obj_id: int
    folder: Path
    epochs: int
    seconds: float
    metrics: dict
    error: str | None = None


def _complete(folder: Path) -> bool:
    """A checkpoint whose last saved epoch is the last of its own schedule."""
    try:
        meta = json.loads((folder / "config.json").read_text())
        return int(meta["epoch"]) >= Config.from_dict(meta["config"]).train.epochs - 1
    except (OSError, ValueError, KeyError, TypeError, PatchvoteError):
        return False


@dataclass(frozen=True)
class TrainJob:
    """One network to train: ``mesh`` (PLY, mm, or in the units ``model_scale`` converts to mm) of object
    ``obj_id`` (``info`` its models_info entry, in mm) into ``out_root/obj_XXXXXX/`` with ``cfg``; ``label``
    names its progress line."""

    mesh: Path
    obj_id: int
    info: ModelInfo
    out_root: Path
    cfg: Config
    label: str
    model_scale: float = 1.0


def _train_one(index: int, job: TrainJob, resume: bool, minutes: float | None, threads: int | None, events) -> ObjectRun:
    """One job, in a worker: ``threads`` threads (``workers.use_threads``; None: as set), progress sent to ``events`` as
    (index, epoch, epochs, ok), first (index, None, None, None) when it starts."""
    from patchvote.train.loop import train

    if threads:
        use_threads(threads)

    def report(line: dict) -> None:
        v = line.get("val_views") or line.get("val_model") or {}
        events.put((index, line["epoch"] + 1, line["epochs"], v.get("within_15deg_0.1d")))

    folder = checkpoint_dir(job.out_root, job.obj_id)
    events.put((index, None, None, None))
    try:
        r = train(job.mesh, job.obj_id, job.info, job.out_root, job.cfg, resume=resume, progress=False, minutes=minutes,
                  on_epoch=report, model_scale=job.model_scale)
        return ObjectRun(job.obj_id, r.folder, r.epochs, r.seconds, r.metrics)
    except PatchvoteError as e:
        return ObjectRun(job.obj_id, folder, 0, 0.0, {}, f"{type(e).__name__}: {e}")


def train_objects(models: str | Path, infos: dict[int, ModelInfo], obj_ids: list[int], out_root: str | Path,
                  cfg: Config, workers: int = 1, ray_address: str | None = None, resume: bool = False,
                  minutes: float | None = None, progress: bool = True, model_scale: float = 1.0) -> list[ObjectRun]:
    """Train each of ``obj_ids`` (models/obj_XXXXXX.ply, ``infos`` its models_info in mm, the meshes
    scaled by ``model_scale``) into ``out_root/obj_XXXXXX/`` (``train_jobs``, one job per object)."""
    jobs = [TrainJob(Path(models) / f"obj_{o:06d}.ply", o, infos[o], Path(out_root), cfg, f"train obj {o}", model_scale)
            for o in obj_ids]
    return train_jobs(jobs, workers, ray_address, resume, minutes, progress)


def train_jobs(jobs: list[TrainJob], workers: int = 1, ray_address: str | None = None, resume: bool = False,
               minutes: float | None = None, progress: bool = True) -> list[ObjectRun]:
    """Train every job; with ``resume`` a job whose checkpoint is complete is left as it is and an
    interrupted one continues. Args: workers: processes on this machine (1: in this process);
    ray_address: a Ray cluster ('local' starts one here), one CPU per job; minutes: each job's
    wall-clock budget. Returns: one ObjectRun per job, in order; a failed job does not stop the others
    (its ``error`` says why)."""
    runs: dict[int, ObjectRun] = {}
    todo = []
    for i, j in enumerate(jobs):
        folder = checkpoint_dir(j.out_root, j.obj_id)
        if resume and _complete(folder):
            runs[i] = ObjectRun(j.obj_id, folder, Config.from_dict(json.loads((folder / "config.json").read_text())["config"]).train.epochs, 0.0, {})
        else:
            todo.append(i)
    threads = 1 if workers > 1 or ray_address else None
    bars = {i: tqdm(total=jobs[i].cfg.train.epochs, desc=jobs[i].label, unit="epoch", position=row, disable=not progress, leave=True)
            for row, i in enumerate(todo)}

    started: set[int] = set()

    def show(event) -> None:
        index, epoch, epochs, ok = event
        bar = bars[index]
        if epoch is None:  # a worker takes the job up: its clock starts now, not when it was queued
            bar.reset()
            return
        if index not in started:  # the epochs of an earlier run (resumed) do not count in the rate
            started.add(index)
            bar.initial = bar.n = bar.last_print_n = epoch - 1
        bar.total = epochs
        bar.update(epoch - bar.n)
        if ok is not None:
            bar.set_postfix(ok=f"{ok:.2f}")

    args = {i: (i, jobs[i], resume, minutes, threads) for i in todo}
    if todo and ray_address:
        import ray
        from ray.util.queue import Queue

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 include_dashboard=False, log_to_driver=False)
        events = Queue()
        task = ray.remote(num_cpus=1)(_train_one)
        pending = {task.remote(*args[i], events): i for i in todo}
        while pending:
            done, _ = ray.wait(list(pending), timeout=0.5)
            while not events.empty():
                show(events.get())
            for ref in done:
                runs[pending.pop(ref)] = ray.get(ref)
    elif todo and workers <= 1:
        for i in todo:
            runs[i] = _train_one(*args[i], SimpleNamespace(put=show))
    elif todo:
        ctx = mp.get_context("spawn")
        manager = SyncManager(ctx=ctx)
        manager.start(die_with_parent)
        with manager, ctx.Pool(workers, initializer=die_with_parent) as pool:
            events = manager.Queue()
            pending = {i: pool.apply_async(_train_one, (*args[i], events)) for i in todo}
            while pending:
                try:
                    show(events.get(timeout=0.5))
                except queue_lib.Empty:
                    pass
                for i in [i for i, r in pending.items() if r.ready()]:
                    while not events.empty():
                        show(events.get())
                    runs[i] = pending.pop(i).get()
    for bar in bars.values():
        bar.close()
    return [runs[i] for i in range(len(jobs))]
