"""Training a catalogue of objects at once: one process per object on this machine (one torch thread
each) or one Ray task per object on a cluster. Each object trains into its own checkpoint folder and
resumes on its own; the parent shows one progress line per object."""
from __future__ import annotations

import json
import multiprocessing as mp
import queue as queue_lib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from tqdm import tqdm

from patchvote.bop.io import ModelInfo
from patchvote.config import Config
from patchvote.errors import PatchvoteError
from patchvote.train.checkpoint import checkpoint_dir

__all__ = ["ObjectRun", "train_objects"]


@dataclass(frozen=True)
class ObjectRun:
    """The outcome of one object: folder; epochs done; seconds of this call; metrics: the last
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


def _train_one(job: tuple, events) -> ObjectRun:
    """One object, in a worker: one torch thread, progress sent to ``events`` as (obj_id, epoch, epochs, ok),
    first (obj_id, None, None, None) when it starts."""
    import torch

    from patchvote.train.loop import train

    mesh, obj_id, info, out_root, cfg, resume, minutes, threads = job
    if threads:
        torch.set_num_threads(threads)

    def report(line: dict) -> None:
        v = line.get("val_views") or line.get("val_model") or {}
        events.put((obj_id, line["epoch"] + 1, line["epochs"], v.get("within_15deg_0.1d")))

    folder = checkpoint_dir(out_root, obj_id)
    events.put((obj_id, None, None, None))
    try:
        r = train(mesh, obj_id, info, out_root, cfg, resume=resume, progress=False, minutes=minutes, on_epoch=report)
        return ObjectRun(obj_id, r.folder, r.epochs, r.seconds, r.metrics)
    except PatchvoteError as e:
        return ObjectRun(obj_id, folder, 0, 0.0, {}, f"{type(e).__name__}: {e}")


def train_objects(models: str | Path, infos: dict[int, ModelInfo], obj_ids: list[int], out_root: str | Path,
                  cfg: Config, workers: int = 1, ray_address: str | None = None, resume: bool = False,
                  minutes: float | None = None, progress: bool = True) -> list[ObjectRun]:
    """Train each of ``obj_ids`` (models/obj_XXXXXX.ply, ``infos`` its models_info) into
    ``out_root/obj_XXXXXX/``; with ``resume`` an object whose checkpoint is complete is left as it is
    and an interrupted one continues. Args: workers: processes on this machine (1: in this process);
    ray_address: a Ray cluster ('local' starts one here), one CPU per object; minutes: each object's
    wall-clock budget. Returns: one ObjectRun per object, in ``obj_ids`` order; a failed object does
    not stop the others (its ``error`` says why)."""
    models, out_root = Path(models), Path(out_root)
    runs: dict[int, ObjectRun] = {}
    jobs = []
    for o in obj_ids:
        folder = checkpoint_dir(out_root, o)
        if resume and _complete(folder):
            runs[o] = ObjectRun(o, folder, Config.from_dict(json.loads((folder / "config.json").read_text())["config"]).train.epochs, 0.0, {})
        else:
            jobs.append((models / f"obj_{o:06d}.ply", o, infos[o], out_root, cfg, resume, minutes, 1 if workers > 1 or ray_address else None))
    bars = {j[1]: tqdm(total=cfg.train.epochs, desc=f"train obj {j[1]}", unit="epoch", position=i, disable=not progress, leave=True)
            for i, j in enumerate(jobs)}

    started: set[int] = set()

    def show(event) -> None:
        obj_id, epoch, epochs, ok = event
        bar = bars[obj_id]
        if epoch is None:  # a worker takes the object up: its clock starts now, not when it was queued
            bar.reset()
            return
        if obj_id not in started:  # the epochs of an earlier run (resumed) do not count in the rate
            started.add(obj_id)
            bar.initial = bar.n = bar.last_print_n = epoch - 1
        bar.total = epochs
        bar.update(epoch - bar.n)
        if ok is not None:
            bar.set_postfix(ok=f"{ok:.2f}")

    if jobs and ray_address:
        import ray
        from ray.util.queue import Queue

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                 include_dashboard=False, log_to_driver=False)
        events = Queue()
        task = ray.remote(num_cpus=1)(_train_one)
        pending = {task.remote(j, events): j[1] for j in jobs}
        while pending:
            done, _ = ray.wait(list(pending), timeout=0.5)
            while not events.empty():
                show(events.get())
            for ref in done:
                run = ray.get(ref)
                runs[run.obj_id] = run
                del pending[ref]
    elif jobs and workers <= 1:
        for j in jobs:
            run = _train_one(j, SimpleNamespace(put=show))
            runs[run.obj_id] = run
    elif jobs:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ctx.Pool(workers) as pool:
            events = manager.Queue()
            pending = {j[1]: pool.apply_async(_train_one, (j, events)) for j in jobs}
            while pending:
                try:
                    show(events.get(timeout=0.5))
                except queue_lib.Empty:
                    pass
                for o in [o for o, r in pending.items() if r.ready()]:
                    while not events.empty():
                        show(events.get())
                    runs[o] = pending.pop(o).get()
    for bar in bars.values():
        bar.close()
    return [runs[o] for o in obj_ids]
