"""Training: over-fitting a tiny set, checkpoints (round trip, refusal of foreign or corrupted ones),
exact resumption after a kill, a 2-process DDP run, a wall-clock budget, and a catalogue trained in
parallel processes."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from patchvote.bop.io import load_models_info
from patchvote.config import Config
from patchvote.errors import CheckpointError, ConfigError, PatchvoteError
from patchvote.synth import noise
from patchvote.train.checkpoint import load_checkpoint
from patchvote.train.loop import train
from tests.procs import group_alive
from tests.tiny import tiny

def _train(models: Path, out: Path, cfg: Config, **kw):
    info = load_models_info(models / "models_info.json")[1]
    return train(models / "obj_000001.ply", 1, info, out, cfg, progress=False, **kw)


def test_with_epochs_keeps_the_schedule_shape():
    fast = Config.preset("fast")  # 60 epochs, rate / 10 at 40 and 52
    assert fast.with_epochs(15).train.lr_steps == (10, 13) and fast.with_epochs(15).train.epochs == 15
    assert fast.with_epochs(120).train.lr_steps == (80, 104)
    assert fast.with_epochs(1).train.lr_steps == (1, 1) and fast.with_epochs(60) == fast
    with pytest.raises(PatchvoteError, match="epochs"):
        fast.with_epochs(0)


def test_overfits_a_tiny_set(part_models, tmp_path):
    # 48 fixed patches of the complete mesh (the paper's source), seen 150 times each; in float32:
    # bfloat16's rounding leaves this 16-32-wide backbone short of the fit in 150 epochs
    cfg = tiny(data={"source": "model", "model_patches": 60, "val_fraction": 0.2},
               train={"epochs": 150, "lr": 3e-3, "batch": 16, "lr_steps": (120,), "bf16": False})
    res = _train(part_models, tmp_path, cfg)
    log = [json.loads(line) for line in (res.folder / "metrics.jsonl").read_text().splitlines()]
    assert len(log) == 150
    first, last = log[0]["train_loss"], log[-1]["train_loss"]
    assert last < 0.6 * first, (first, last)  # 0.39-0.51 in float32 over the seeds 0-3
    assert last < 0.8 * log[-1]["val_model"]["loss"]  # it fits its own patches, not the held-out ones
    for name, t in load_file(str(res.folder / "weights.safetensors")).items():
        assert torch.isfinite(t).all(), name


def test_checkpoint_round_trip_and_refusals(part_models, tmp_path):
    res = _train(part_models, tmp_path, tiny(train={"epochs": 1}))
    net, cfg, info = load_checkpoint(res.folder)
    assert cfg == tiny(train={"epochs": 1}) and info.obj_id == 1 and info.epoch == 0
    assert (res.folder / "model.ply").exists()
    saved = load_file(str(res.folder / "weights.safetensors"))
    for k, v in net.state_dict().items():
        assert torch.equal(v, saved[k])
    # a second run into the same folder is refused rather than overwriting it
    with pytest.raises(PatchvoteError, match="checkpoint exists"):
        _train(part_models, tmp_path, tiny(train={"epochs": 1}))
    # corrupted weights
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((res.folder / "config.json").read_text())
    (bad / "weights.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="unreadable weights"):
        load_checkpoint(bad)
    # a foreign config (another program's checkpoint)
    (bad / "config.json").write_text(json.dumps({"model": "resnet"}))
    with pytest.raises(CheckpointError, match="format_version"):
        load_checkpoint(bad)
    # weights of another architecture
    (bad / "config.json").write_text((res.folder / "config.json").read_text().replace('"backbone": [\n        16,', '"backbone": [\n        8,'))
    (bad / "weights.safetensors").write_bytes((res.folder / "weights.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(bad)


def test_resuming_views_rendered_with_another_version_of_the_noise_preset_is_refused(part_models, tmp_path):
    res = _train(part_models, tmp_path, tiny(train={"epochs": 1}))
    meta = json.loads((res.folder / "config.json").read_text())
    assert meta["noise_model"]["sigma0_mm"] == noise.PRESETS[meta["config"]["data"]["noise"]].sigma0_mm
    meta["noise_model"]["sigma0_mm"] += 1.0
    (res.folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="other parameters of the noise preset"):
        _train(part_models, tmp_path, tiny(train={"epochs": 1}), resume=True)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "patchvote", *args]


def _tiny_args(models: Path, out: Path, epochs: int) -> list[str]:
    return ["train", "--models", str(models), "--obj-id", "1", "--out", str(out), "--epochs", str(epochs), "--quiet"]


def test_resume_after_kill_equals_uninterrupted(part_models, tmp_path):
    cfg = tiny(train={"epochs": 4})
    ref = _train(part_models, tmp_path / "ref", cfg)
    # the same run in a subprocess, killed once its second epoch is saved, then resumed
    script = (f"import sys; from tests.train.test_train import _train; from tests.tiny import tiny; from pathlib import Path; "
              f"_train(Path({str(part_models)!r}), Path({str(tmp_path / 'cut')!r}), tiny(train={{'epochs': 4}}))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2]), *sys.path]))
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, cwd=Path(__file__).parents[2])
    log = tmp_path / "cut" / "obj_000001" / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(log.read_text().splitlines())
    assert 2 <= done < 4, "the run was not interrupted mid-way"
    res = _train(part_models, tmp_path / "cut", cfg, resume=True)
    a = load_file(str(ref.folder / "weights.safetensors"))
    b = load_file(str(res.folder / "weights.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    epochs = [json.loads(line)["epoch"] for line in log.read_text().splitlines()]
    assert epochs == [0, 1, 2, 3]


def test_ddp_two_processes(part_models, tmp_path):
    """Both ranks end with identical weights and BatchNorm running statistics (each rank updates them from
    its own batches; they are averaged over the ranks at the end of every epoch), rank 0's are the
    checkpoint; a second run into the same folder stops every rank instead of leaving one blocked in an
    all-reduce."""
    torchrun = Path(sys.executable).with_name("torchrun")
    cfg = tiny(train={"epochs": 2})
    # the library entry point under torchrun (the CLI offers no tiny sizes); each rank also saves the
    # weights of the network it trained (the loop builds it from PatchVoteNet)
    code = (f"import os; from pathlib import Path; import patchvote.train.loop as loop\n"
            f"from safetensors.torch import save_file\n"
            f"from tests.train.test_train import _train; from tests.tiny import tiny\n"
            f"nets = []\n"
            f"class Net(loop.PatchVoteNet):\n"
            f"    def __init__(self, *a, **k):\n"
            f"        super().__init__(*a, **k); nets.append(self)\n"
            f"loop.PatchVoteNet = Net\n"
            f"_train(Path({str(part_models)!r}), Path({str(tmp_path)!r}), tiny(train={{'epochs': 2}}))\n"
            f"save_file({{k: v.detach().contiguous() for k, v in nets[-1].state_dict().items()}}, "
            f"str(Path({str(tmp_path)!r}) / f\"rank{{os.environ['RANK']}}.safetensors\"))\n")
    script = tmp_path / "ddp_entry.py"
    script.write_text(code)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2]), *sys.path]), OMP_NUM_THREADS="1")
    run = [str(torchrun), "--nproc_per_node=2", "--master_port=29533"]
    out = subprocess.run(run + [str(script)], env=env, cwd=Path(__file__).parents[2], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    net, loaded, info = load_checkpoint(tmp_path / "obj_000001")
    assert loaded == cfg and info.epoch == 1
    assert len((tmp_path / "obj_000001" / "metrics.jsonl").read_text().splitlines()) == 2
    ranks = [load_file(str(tmp_path / f"rank{r}.safetensors")) for r in (0, 1)]
    saved = load_file(str(tmp_path / "obj_000001" / "weights.safetensors"))
    assert ranks[0].keys() == ranks[1].keys() == saved.keys() and any("running_var" in k for k in saved)
    for k in ranks[0]:
        assert torch.equal(ranks[0][k], ranks[1][k]) and torch.equal(ranks[0][k], saved[k]), k
    again = subprocess.run(run + ["-m", "patchvote", *_tiny_args(part_models, tmp_path, 1)], env=env,
                           cwd=Path(__file__).parents[2], capture_output=True, text=True, timeout=300)
    # each rank stops on the error, or, where the other rank's failure comes first, on torchrun's SIGTERM
    errors = again.stderr.count("a checkpoint exists already")
    assert again.returncode != 0 and errors >= 1, again.stderr[-3000:]
    assert errors + again.stderr.count("patchvote train: interrupted") == 2, again.stderr[-3000:]
    assert "patchvote/train" not in again.stderr  # torchrun reports the exit codes; no traceback of ours


def test_minutes_scales_the_schedule_and_stops_within_the_budget(part_models, tmp_path):
    budget_s = 15.0
    cfg = tiny(train={"epochs": 1000, "lr_steps": (600, 900)})
    t0 = time.perf_counter()
    res = _train(part_models, tmp_path, cfg, minutes=budget_s / 60)
    wall = time.perf_counter() - t0
    _, saved, info = load_checkpoint(res.folder)
    assert 2 <= saved.train.epochs < 1000
    assert saved == cfg.with_epochs(saved.train.epochs)  # the same schedule shape, scaled to the budget
    assert info.epoch == res.epochs - 1
    log = [json.loads(line) for line in (res.folder / "metrics.jsonl").read_text().splitlines()]
    assert len(log) == res.epochs
    # the budget holds up to one epoch (the first may overrun it alone on a busy machine)
    epoch_s = max(b["seconds"] - a["seconds"] for a, b in zip(log, log[1:]))
    assert wall < max(budget_s, log[0]["seconds"]) + 2 * epoch_s + 1.0, (wall, log[0]["seconds"], epoch_s)
    with pytest.raises(PatchvoteError, match="minutes"):
        _train(part_models, tmp_path / "x", cfg, minutes=0)


def test_a_resumed_run_spends_what_is_left_of_its_budget(part_models, tmp_path):
    cfg = tiny(train={"epochs": 1000, "lr_steps": (600, 900)})

    class Killed(Exception):
        pass

    def kill(line):
        if line["epoch"] == 2:
            raise Killed

    with pytest.raises(Killed):  # killed after 3 epochs
        _train(part_models, tmp_path, cfg, on_epoch=kill)
    path = tmp_path / "obj_000001" / "metrics.jsonl"
    log = lambda: [json.loads(line) for line in path.read_text().splitlines()]  # noqa: E731
    spent = log()[-1]["seconds"]
    assert len(log()) == 3
    again = _train(part_models, tmp_path, cfg, resume=True, minutes=spent / 60)  # all of it spent: no epoch more
    assert again.epochs == 3 and len(log()) == 3
    more = _train(part_models, tmp_path, cfg, resume=True, minutes=(spent + 5) / 60)  # 5 s more, not a new budget
    lines = log()
    assert more.epochs == len(lines) > 3
    epoch_s = max(b["seconds"] - a["seconds"] for a, b in zip(lines, lines[1:]))
    assert spent < lines[-1]["seconds"] < spent + 5 + 2 * epoch_s + 2, (spent, lines[-1]["seconds"], epoch_s)


def test_budget_epochs():
    from patchvote.train.loop import budget_epochs

    assert budget_epochs(600, 20, 10) == 1 + 55  # 580 s left, 95 % of it in 10 s epochs
    assert budget_epochs(10, 30, 10) == 1  # the first epoch alone overran the budget


def _two_parts(part_models: Path, tmp_path: Path) -> Path:
    """A BOP models folder of two objects, both the test part."""
    from patchvote.bop.io import save_models_info

    models = tmp_path / "models"
    models.mkdir()
    info = load_models_info(part_models / "models_info.json")[1]
    for o in (1, 2):
        (models / f"obj_{o:06d}.ply").write_bytes((part_models / "obj_000001.ply").read_bytes())
    save_models_info(models / "models_info.json", {1: info, 2: info})
    return models


def test_catalogue_trains_objects_in_parallel_and_resumes_each(part_models, tmp_path):
    models, out = _two_parts(part_models, tmp_path), tmp_path / "ckpts"
    args = ["train", "--models", str(models), "--obj-id", "all", "--out", str(out), "--views", "6", "--epochs", "2",
            "--workers", "2", "--quiet"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2] / "src"), *sys.path]))
    run = subprocess.run([sys.executable, "-m", "patchvote", *args], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    for o in (1, 2):
        _, cfg, ckpt = load_checkpoint(out / f"obj_{o:06d}")
        assert ckpt.obj_id == o and ckpt.epoch == 1 and cfg.data.views == 6
        assert f"obj {o}: 2 epochs" in run.stdout
    # object 2 interrupted: its checkpoint removed; a resumed run trains it alone and keeps object 1
    before = (out / "obj_000001" / "weights.safetensors").read_bytes()
    for f in (out / "obj_000002").iterdir():
        if f.is_file():
            f.unlink()
    run = subprocess.run([sys.executable, "-m", "patchvote", *args, "--resume"], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "obj 1: complete already" in run.stdout and "obj 2: 2 epochs" in run.stdout
    assert (out / "obj_000001" / "weights.safetensors").read_bytes() == before
    assert load_checkpoint(out / "obj_000002")[2].epoch == 1


def test_catalogue_workers_end_with_a_parent_killed_alone(part_models, tmp_path):
    models, out = _two_parts(part_models, tmp_path), tmp_path / "ckpts"
    args = ["train", "--models", str(models), "--obj-id", "all", "--out", str(out), "--views", "6", "--epochs", "500",
            "--workers", "2", "--quiet"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[2] / "src"), *sys.path]))
    proc = subprocess.Popen([sys.executable, "-m", "patchvote", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 300
        logs = [out / f"obj_{o:06d}" / "metrics.jsonl" for o in (1, 2)]
        while time.time() < deadline and not all(f.exists() and f.read_text() for f in logs):
            time.sleep(0.1)
        assert all(f.exists() for f in logs), "the two trainings did not start"
        os.kill(proc.pid, signal.SIGKILL)  # the parent alone, mid-training
        proc.wait()
        deadline = time.time() + 30
        while time.time() < deadline and group_alive(proc.pid):
            time.sleep(0.1)
        assert not group_alive(proc.pid), "workers went on training after their parent died"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_configuration_saved_before_hypotheses_occlusion_and_bf16_reads_as_it_meant():
    old = Config.preset("fast").to_dict()
    del old["net"]["hypotheses"], old["train"]["bf16"]
    old["data"]["point_dropout"] = old["data"].pop("occlusion")
    cfg = Config.from_dict(old)
    assert cfg.net.hypotheses == 1 and cfg.data.occlusion == Config.preset("fast").data.occlusion
    assert cfg.train.bf16 is False
    assert Config.from_dict(Config.preset("fast").to_dict()) == Config.preset("fast")


def test_jobs_of_one_object_under_two_configurations_train_side_by_side(part_models, tmp_path):
    from patchvote.train.catalog import TrainJob, train_jobs

    info = load_models_info(part_models / "models_info.json")[1]
    cfgs = [tiny(data={"views": 6}, train={"epochs": 2}), tiny(data={"views": 6}, train={"epochs": 2}, patch={"neighbours": 2})]
    jobs = [TrainJob(part_models / "obj_000001.ply", 1, info, tmp_path / f"root{i}", c, f"k = {c.patch.neighbours}")
            for i, c in enumerate(cfgs)]
    runs = train_jobs(jobs, workers=2, progress=False)
    assert [r.folder for r in runs] == [tmp_path / "root0" / "obj_000001", tmp_path / "root1" / "obj_000001"]
    for run, job in zip(runs, jobs):
        assert run.error is None and run.epochs == 2
        assert load_checkpoint(run.folder)[1] == job.cfg  # each network under its own configuration
    assert [r.seconds for r in train_jobs(jobs, workers=2, resume=True, progress=False)] == [0.0, 0.0]  # complete: left
