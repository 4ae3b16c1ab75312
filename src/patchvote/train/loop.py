"""The training loop: Adam with step decay, one coherent batch a step, validation of the votes,
a checkpoint every epoch, exact resumption, and DDP when launched by torchrun.

Every random choice of epoch e derives from (seed, e) alone, and the state at the end of each epoch is
saved, so a run killed at any point and resumed ends exactly where an uninterrupted run does.
"""
from __future__ import annotations

import atexit
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from patchvote.bop.io import ModelInfo, atomic_write, load_model
from patchvote.config import Config
from patchvote.errors import ConfigError, PatchvoteError
from patchvote.geometry.mesh import sample_surface
from patchvote.geometry.rotations import rotation_angle
from patchvote.model.net import PatchVoteNet
from patchvote.synth.noise import preset_parameters
from patchvote.synth.objects import write_model
from patchvote.train import data
from patchvote.train.checkpoint import CheckpointInfo, checkpoint_dir, file_sha256, load_resume, save_checkpoint, save_resume
from patchvote.train.loss import hypotheses_loss, point_matching_distances
from patchvote.voting import votes

__all__ = ["TrainResult", "train", "training_network", "training_optimizer", "native_bf16", "budget_epochs", "vote_errors"]

log = logging.getLogger(__name__)

LOSS_POINTS = 512
# Continuous symmetries are discretised more coarsely for the loss than for evaluation.
LOSS_SYMMETRY_STEP = 0.1


@dataclass(frozen=True)
class TrainResult:
    """folder: the checkpoint folder; epochs: epochs completed; seconds: wall time of this call;
    metrics: the last epoch's log line."""

    folder: Path
    epochs: int
    seconds: float
    metrics: dict


def vote_errors(P: np.ndarray, T_m2c: np.ndarray, symmetries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Errors of pose votes against the truth, the best over the object's symmetries.

    Args: P (m, 4, 4) votes; T_m2c (4, 4) truth; symmetries (S, 4, 4). Returns: rotation error (m,)
    degrees, translation error (m,) mm, of the symmetry with the smallest rotation error per vote."""
    truths = T_m2c[None] @ symmetries  # (S, 4, 4)
    rel = np.einsum("mji,sjk->msik", P[:, :3, :3], truths[:, :3, :3])  # R_vote^T R_true
    rot = np.degrees(rotation_angle(rel))  # (m, S)
    best = rot.argmin(axis=1)
    trans = np.linalg.norm(P[:, None, :3, 3] - truths[None, :, :3, 3], axis=-1)
    rows = np.arange(len(P))
    return rot[rows, best], trans[rows, best]


def _distributed() -> tuple[int, int]:
    """(rank, world size) under torchrun, else (0, 1). The process group lives as long as the process and
    is destroyed at its exit, before the interpreter's finalisation (gloo's worker threads abort a process
    that leaves it alive)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        atexit.register(_destroy_process_group)
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _destroy_process_group() -> None:
    """At exit: the group ``_distributed`` created, unless the caller has destroyed it already."""
    if dist.is_initialized():
        dist.destroy_process_group()


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CUDA GPU that supports it, or a CPU with AMX
    or AVX-512 BF16 (elsewhere bfloat16 is emulated, slower than float32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # a torch without these probes
        return False


def training_network(cfg: Config, device: torch.device) -> PatchVoteNet:
    """The network as training builds it: ``cfg``'s architecture on ``device``, its backbone in
    bfloat16 while training where ``cfg.train.bf16`` asks for it and the device has it natively."""
    net = PatchVoteNet(cfg.net, cfg.patch.neighbours).to(device)
    net.backbone.bf16 = cfg.train.bf16 and native_bf16(device)
    return net


def training_optimizer(net: PatchVoteNet, cfg: Config) -> torch.optim.Adam:
    """Adam at ``cfg.train.lr``, fused into one kernel over all parameters (a third of the per-tensor
    loop's cost on a CPU)."""
    return torch.optim.Adam(net.parameters(), lr=cfg.train.lr, fused=True)


def _lr(cfg: Config, epoch: int) -> float:
    return cfg.train.lr * 0.1 ** sum(epoch >= s for s in cfg.train.lr_steps)


class _Trainer:
    def __init__(self, mesh_path: Path, obj_id: int, info: ModelInfo, cfg: Config, device: torch.device, rank: int, world: int,
                 model_scale: float = 1.0):
        self.cfg, self.device, self.rank, self.world = cfg, device, rank, world
        self.diameter = info.diameter
        self.r = cfg.patch.radius * info.diameter
        self.mesh = load_model(mesh_path, info, model_scale)
        self.symmetries = info.symmetry_transforms()
        rng = np.random.default_rng([cfg.train.seed, 1])
        pts = sample_surface(self.mesh, LOSS_POINTS, rng)[0]
        loss_sym = info.symmetry_transforms(LOSS_SYMMETRY_STEP)
        sym_pts = np.einsum("sij,pj->spi", loss_sym[:, :3, :3], pts) + loss_sym[:, None, :3, 3]
        self.loss_points = torch.as_tensor(sym_pts / self.r, dtype=torch.float32, device=device)
        self.views_train, self.views_val, self.model, self.model_train, self.model_val = [], [], None, None, None
        if cfg.data.source in ("views", "both"):
            views = data.render_views(self.mesh, cfg, cfg.data.views, np.random.default_rng([cfg.train.seed, 2]))
            n_val = max(1, int(round(cfg.data.val_fraction * len(views))))
            self.views_train, self.views_val = views[:-n_val], views[-n_val:]
            if len(self.views_train) < world:
                raise ConfigError(f"data.views: {len(self.views_train)} training views cannot be shared by {world} processes")
        if cfg.data.source in ("model", "both"):
            self.model = data.model_patches(self.mesh, self.diameter, cfg, np.random.default_rng([cfg.train.seed, 3]))
            order = np.random.default_rng([cfg.train.seed, 4]).permutation(len(self.model))
            n_val = max(1, int(round(cfg.data.val_fraction * len(order))))
            self.model_val, self.model_train = np.sort(order[:n_val]), np.sort(order[n_val:])
        # Validation batches are cut once, with a fixed seed, so epochs are comparable.
        vrng = np.random.default_rng([cfg.train.seed, 5])
        self.val_batches = [b for v in self.views_val if (b := data.view_batch(v, self.diameter, cfg.replace(data={"occlusion": 0.0}), vrng))]
        self.val_model = data.model_batches(self.model, self.model_val, self.r, 256, vrng) if self.model is not None else []

    def epoch_batches(self, epoch: int) -> list[data.Batch]:
        rng = np.random.default_rng([self.cfg.train.seed, 100 + epoch])
        batches = []
        if self.views_train:
            order = rng.permutation(len(self.views_train))
            per_rank = len(order) // self.world
            for i in order[self.rank * per_rank:(self.rank + 1) * per_rank]:
                if (b := data.view_batch(self.views_train[i], self.diameter, self.cfg, rng)) is not None:
                    batches.append(b)
        if self.model is not None:
            mb = data.model_batches(self.model, self.model_train, self.r, self.cfg.train.batch, rng)
            per_rank = len(mb) // self.world
            batches += mb[self.rank * per_rank:(self.rank + 1) * per_rank]
        order = rng.permutation(len(batches))
        return [batches[i] for i in order]

    def forward(self, net, b: data.Batch):
        d = self.device
        raw = net(b.points.to(d), b.centres.to(d), b.neighbours.to(d), b.omega.to(d), b.geometry.to(d))
        return raw

    def loss(self, net: PatchVoteNet, raw: torch.Tensor, b: data.Batch) -> torch.Tensor:
        R, t, logits = net.decode(raw)
        dist = point_matching_distances(R, t, b.T_l2o.to(self.device), self.loss_points)
        return hypotheses_loss(dist, logits, self.cfg.train.relax, self.cfg.train.confidence_weight)

    def step(self, net: PatchVoteNet, model, optimizer: torch.optim.Optimizer, b: data.Batch, epoch: int) -> float:
        """One optimisation step on batch ``b`` (``model``: ``net`` or its DDP wrapper). Returns the loss."""
        loss = self.loss(net, self.forward(model, b), b)
        if not torch.isfinite(loss):
            raise PatchvoteError(f"training diverged at epoch {epoch} (non-finite loss); lower --lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    @torch.no_grad()
    def validate(self, net: PatchVoteNet, batches: list[data.Batch]) -> dict:
        """The votes of held-out patches against the truth: the loss, median errors and the share
        within 15 deg and 0.1 D of each patch's most confident hypothesis (its vote), and of its best
        hypothesis (``any_within_15deg_0.1d``: whether some hypothesis is right)."""
        if not batches:
            return {}
        net.eval()
        rot, trans, good_any, losses = [], [], [], []
        for b in batches:
            raw = self.forward(net, b)
            losses.append(float(self.loss(net, raw, b)))
            R, t, logits = net.decode(raw)
            B, M = t.shape[:2]
            T_l2o = np.tile(np.eye(4), (B, M, 1, 1))
            T_l2o[..., :3, :3], T_l2o[..., :3, 3] = R.cpu().double().numpy(), t.cpu().double().numpy() * self.r
            T_g2l = np.repeat(b.T_g2l.numpy(), M, axis=0)
            re, te = vote_errors(votes(T_g2l, T_l2o.reshape(-1, 4, 4)), b.T_m2c.numpy(), self.symmetries)
            re, te = re.reshape(B, M), te.reshape(B, M)
            top = logits.argmax(dim=1).cpu().numpy()
            rot.append(re[np.arange(B), top])
            trans.append(te[np.arange(B), top])
            good_any.append(((re < 15) & (te < 0.1 * self.diameter)).any(axis=1))
        rot, trans = np.concatenate(rot), np.concatenate(trans)
        net.train()
        return {"loss": float(np.mean(losses)), "rot_median_deg": float(np.median(rot)),
                "trans_median_mm": float(np.median(trans)),
                "within_15deg_0.1d": float(np.mean((rot < 15) & (trans < 0.1 * self.diameter))),
                "any_within_15deg_0.1d": float(np.mean(np.concatenate(good_any)))}


def _average_buffers(net: torch.nn.Module, world: int) -> None:
    """Average the floating-point buffers (BatchNorm running means and variances) over the DDP ranks:
    each rank's are a moving average of its own batches since the last call, the same on every rank
    then, so their mean is the moving average of the ranks' mean batch statistics."""
    for b in net.buffers():
        if b.is_floating_point():
            dist.all_reduce(b)
            b /= world


def budget_epochs(budget_s: float, elapsed_s: float, epoch_s: float) -> int:
    """Epochs that fit a wall-clock budget, one of them done: ``elapsed_s`` spent so far (setup and
    the first epoch), ``epoch_s`` per further epoch, with a 5 % margin. Returns: at least 1."""
    return 1 + max(0, math.floor(0.95 * (budget_s - elapsed_s) / max(epoch_s, 1e-9)))


def train(mesh_path: str | Path, obj_id: int, info: ModelInfo, out_root: str | Path, cfg: Config,
          resume: bool = False, progress: bool = True, minutes: float | None = None,
          on_epoch: Callable[[dict], None] | None = None, model_scale: float = 1.0) -> TrainResult:
    """Train 3DPVNet for one object from its mesh alone, into ``out_root/obj_{obj_id:06d}/``.

    Args: mesh_path: the object model (PLY, mm, or in the units ``model_scale`` converts to mm); info:
    its models_info entry in mm (diameter, symmetries; ``io.load_models_info(..., scale=model_scale)``);
    cfg: configuration; resume: continue from ``resume.safetensors`` if present (the configuration
    must equal the saved one, and so must the noise preset's parameters where the checkpoint records
    them); progress: show a progress bar; minutes: a wall-clock budget: after the
    first epoch the schedule is scaled to the epochs that fit (``Config.with_epochs``, saved with the
    checkpoint, so ``resume`` goes on with it), and training stops early if epochs slow down; a
    resumed run counts the time already logged (its clock, and so its budget, goes on);
    on_epoch: called with each epoch's log line (rank 0); model_scale: the mesh's factor to mm, recorded
    in the checkpoint, whose model.ply is then the scaled mesh (what estimation uses).
    Returns: TrainResult. Launched by torchrun (WORLD_SIZE > 1), trains with DDP; rank 0 writes.
    """
    start = time.perf_counter()
    if minutes is not None and not minutes > 0:
        raise ConfigError(f"minutes: expected a positive training budget, got {minutes}")
    folder = checkpoint_dir(out_root, obj_id)
    cfg_file = folder / "config.json"
    if cfg_file.exists() and not resume:  # before the process group: every DDP rank stops here
        raise PatchvoteError(f"{folder}: a checkpoint exists already; pass --resume to continue it or choose another --out")
    rank, world = _distributed()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    if resume and cfg_file.exists():
        meta = json.loads(cfg_file.read_text())
        saved = Config.from_dict(meta["config"])
        if minutes is not None:  # the budget fixed the epochs of the saved schedule
            cfg = cfg.with_epochs(saved.train.epochs)
        if saved != cfg:
            raise ConfigError(f"{cfg_file}: the saved configuration differs from the requested one; resume with the same options")
        if meta.get("model_scale", 1.0) != model_scale:
            raise ConfigError(f"{cfg_file}: trained with --model-scale {meta.get('model_scale', 1.0):g}, resumed with "
                              f"{model_scale:g}; resume with the same scale")
        noise = preset_parameters(cfg.data.noise)
        if meta.get("noise_model", noise) != noise:  # a checkpoint without the record is taken as it is
            raise ConfigError(f"{cfg_file}: its views were rendered with other parameters of the noise preset "
                              f"'{cfg.data.noise}' than this version's; train into another --out")
    torch.manual_seed(cfg.train.seed)
    trainer = _Trainer(Path(mesh_path), obj_id, info, cfg, device, rank, world, model_scale)
    net = training_network(cfg, device)
    optimizer = training_optimizer(net, cfg)
    first = 0
    if resume and (folder / "resume.safetensors").exists():
        first = load_resume(folder, net, optimizer) + 1
    # Each rank's BatchNorm statistics follow its own batches (synchronised only at the start), averaged
    # over the ranks after each epoch.
    model = torch.nn.parallel.DistributedDataParallel(net, forward_sync_buffers=False) if world > 1 else net
    writer = None
    if rank == 0:
        folder.mkdir(parents=True, exist_ok=True)
        if not (folder / "model.ply").exists():  # the checkpoint carries its CAD model in mm (ICP, scoring)
            if model_scale == 1.0:
                atomic_write(folder / "model.ply", lambda tmp: shutil.copyfile(mesh_path, tmp))
            else:
                write_model(folder / "model.ply", trainer.mesh)
        ckpt = CheckpointInfo(obj_id, info.diameter, file_sha256(folder / "model.ply"), trainer.symmetries.tolist(),
                              first - 1, model_scale)
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(folder / "tensorboard"), purge_step=first)
    log_path = folder / "metrics.jsonl"
    lines = log_path.read_text().splitlines() if log_path.exists() else []
    kept = [line for line in lines if line and json.loads(line)["epoch"] < first]
    if rank == 0 and log_path.exists():  # drop lines of epochs that were logged but not saved
        log_path.write_text("".join(line + "\n" for line in kept))
    start -= json.loads(kept[-1])["seconds"] if kept else 0.0  # a resumed run's clock and budget go on
    bar = tqdm(desc=f"train obj {obj_id}", disable=not progress or rank != 0, initial=first, total=cfg.train.epochs, unit="epoch")
    last: dict = {}
    epoch, epoch_s = first, 0.0
    while epoch < cfg.train.epochs:
        out_of_time = minutes is not None and time.perf_counter() - start + epoch_s > 60 * minutes
        if world > 1:
            flag = torch.tensor([int(out_of_time)])
            dist.broadcast(flag, 0)
            out_of_time = bool(flag)
        if out_of_time:
            log.warning("obj %d: the %.1f-minute budget is spent after %d of %d epochs", obj_id, minutes, epoch, cfg.train.epochs)
            break
        t_epoch = time.perf_counter()
        for g in optimizer.param_groups:
            g["lr"] = _lr(cfg, epoch)
        gen = torch.Generator(device=device).manual_seed(cfg.train.seed * 100_003 + epoch * 1_009 + rank)
        if net.wnff is not None:
            net.wnff.generator = gen
        net.train()
        losses = [trainer.step(net, model, optimizer, b, epoch) for b in trainer.epoch_batches(epoch)]
        if world > 1:
            _average_buffers(net, world)
        if rank == 0:
            val = trainer.validate(net, trainer.val_batches)
            val_model = trainer.validate(net, trainer.val_model)
        epoch_s = time.perf_counter() - t_epoch
        if minutes is not None and epoch == 0:  # scale the schedule to the budget, the same on every rank
            E = torch.tensor([budget_epochs(60 * minutes, time.perf_counter() - start, epoch_s)])
            if world > 1:
                dist.broadcast(E, 0)
            cfg = cfg.with_epochs(int(E))
            bar.total = cfg.train.epochs
        if rank == 0:
            last = {"epoch": epoch, "lr": _lr(cfg, epoch), "bf16": net.backbone.bf16,
                    "train_loss": float(np.mean(losses)) if losses else math.nan,
                    "val_views": val, "val_model": val_model, "seconds": time.perf_counter() - start}
            with open(log_path, "a") as f:
                f.write(json.dumps(last) + "\n")
            save_resume(folder, net, optimizer, epoch)
            save_checkpoint(folder, net, cfg, replace(ckpt, epoch=epoch))
            writer.add_scalar("loss/train", last["train_loss"], epoch)
            for name, v in (("views", val), ("model", val_model)):
                for key, x in v.items():
                    writer.add_scalar(f"val_{name}/{key}", x, epoch)
            shown = val or val_model
            bar.update(1)
            bar.set_postfix(loss=f"{last['train_loss']:.3f}", rot=f"{shown.get('rot_median_deg', math.nan):.1f}deg",
                            trans=f"{shown.get('trans_median_mm', math.nan):.1f}mm", ok=f"{shown.get('within_15deg_0.1d', 0):.2f}")
            if on_epoch is not None:
                on_epoch({**last, "epochs": cfg.train.epochs})
        epoch += 1
    bar.close()
    if writer is not None:
        writer.close()
    if world > 1:
        dist.barrier()
    return TrainResult(folder, epoch, time.perf_counter() - start, last)
