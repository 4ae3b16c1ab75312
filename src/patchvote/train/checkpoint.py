"""Checkpoints: ``weights.safetensors`` + ``config.json`` per object (what inference loads), and
``resume.safetensors`` (weights, optimiser state and epoch in one atomic file) for ``--resume``.
Nothing is ever unpickled: tensors come from safetensors, everything else from JSON."""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from patchvote.bop.io import atomic_write, read_safetensors, save_json
from patchvote.config import Config
from patchvote.errors import CheckpointError, ConfigError
from patchvote.model.net import PatchVoteNet
from patchvote.synth.noise import preset_parameters

__all__ = ["FORMAT_VERSION", "CheckpointInfo", "checkpoint_dir", "file_sha256", "save_checkpoint", "load_checkpoint",
           "save_resume", "load_resume"]

FORMAT_VERSION = 1


@dataclass(frozen=True)
class CheckpointInfo:
    """What config.json records besides the configuration: the object (id, diameter mm, model-file
    SHA-256, symmetry transforms (S, 4, 4) as nested lists), the training epoch reached and the factor
    to mm the source mesh was scaled by (``train --model-scale``; model.ply is the scaled mesh)."""

    obj_id: int
    diameter: float
    model_sha256: str
    symmetries: list
    epoch: int
    model_scale: float = 1.0


def checkpoint_dir(root: str | Path, obj_id: int) -> Path:
    return Path(root) / f"obj_{obj_id:06d}"


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_checkpoint(folder: Path, net: PatchVoteNet, cfg: Config, info: CheckpointInfo) -> None:
    """Write weights then config, each atomically (config.json last: its presence marks a usable
    checkpoint); config.json keeps the parameters of the noise preset the views were rendered with."""
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    atomic_write(folder / "weights.safetensors", lambda tmp: save_file(state, str(tmp), metadata={"format_version": str(FORMAT_VERSION)}))
    save_json(folder / "config.json", {"format_version": FORMAT_VERSION, "obj_id": info.obj_id, "diameter": info.diameter,
                                       "model_sha256": info.model_sha256, "symmetries": info.symmetries,
                                       "epoch": info.epoch, "model_scale": info.model_scale, "config": cfg.to_dict(),
                                       "noise_model": preset_parameters(cfg.data.noise)})


def load_checkpoint(folder: str | Path, map_location: str = "cpu") -> tuple[PatchVoteNet, Config, CheckpointInfo]:
    """Load a checkpoint folder for inference (network in eval mode). Raises CheckpointError for a
    missing, foreign, corrupted or incompatible checkpoint."""
    folder = Path(folder)
    cfg_path, w_path = folder / "config.json", folder / "weights.safetensors"
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: checkpoint file not found")
    try:
        meta = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        got = meta.get("format_version") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{cfg_path}: field 'format_version': expected {FORMAT_VERSION}, got {got!r} "
                              "(not a patchvote 3DPVNet checkpoint, or one of another version)")
    try:
        cfg = Config.from_dict(meta.get("config"))
    except ConfigError as e:
        raise CheckpointError(f"{cfg_path}: field 'config': {e}") from None
    info = _info(meta, cfg_path)
    if folder.name.startswith("obj_") and folder.name != checkpoint_dir("", info.obj_id).name:
        raise CheckpointError(f"{folder}: the folder holds the checkpoint of object {info.obj_id} ('obj_id' in "
                              f"config.json); expected it in {checkpoint_dir(folder.parent, info.obj_id)}")
    model = folder / "model.ply"
    if model.is_file() and file_sha256(model) != info.model_sha256:
        raise CheckpointError(f"{model}: not the CAD model the network was trained on (SHA-256 differs from "
                              f"config.json's 'model_sha256' {info.model_sha256[:12]}...)")
    try:
        state = load_file(str(w_path), device=map_location)
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{w_path}: unreadable weights ({e})") from None
    net = PatchVoteNet(cfg.net, cfg.patch.neighbours)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{w_path}: weights do not fit the configured network ({str(e).splitlines()[0]})") from None
    for k, v in state.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise CheckpointError(f"{w_path}: tensor '{k}' has non-finite values")
    return net.eval(), cfg, info


def _info(meta: dict, path: Path) -> CheckpointInfo:
    """The object record of config.json, each field checked. Raises CheckpointError naming it."""

    def bad(field: str, expected: str):
        return CheckpointError(f"{path}: field '{field}': expected {expected}, got {meta.get(field)!r}")

    def integer(field: str, low: int) -> int:
        v = meta.get(field)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise bad(field, f"an integer >= {low}")
        return v

    d = meta.get("diameter")
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0:
        raise bad("diameter", "a finite number > 0 (mm)")
    sha = meta.get("model_sha256")
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise bad("model_sha256", "64 hexadecimal digits")
    syms = meta.get("symmetries")
    try:
        ok = isinstance(syms, list) and all(np.asarray(x, dtype=np.float64).shape == (4, 4) for x in syms) \
            and bool(np.isfinite(np.asarray(syms, dtype=np.float64)).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise bad("symmetries", "a list of finite 4x4 matrices")
    scale = meta.get("model_scale", 1.0)  # absent from checkpoints written before the option
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise bad("model_scale", "a finite number > 0")
    return CheckpointInfo(integer("obj_id", 1), float(d), sha, syms, integer("epoch", -1), float(scale))


def save_resume(folder: Path, net: torch.nn.Module, optimizer: torch.optim.Optimizer, epoch: int) -> None:
    """Everything needed to continue after ``epoch`` (completed), in one atomically written file."""
    tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    opt = optimizer.state_dict()
    for pid, st in opt["state"].items():
        for name, v in st.items():
            tensors[f"opt.{pid}.{name}"] = torch.as_tensor(v).detach().cpu().contiguous()
    meta = {"epoch": str(epoch), "param_groups": json.dumps(opt["param_groups"]), "format_version": str(FORMAT_VERSION)}
    atomic_write(folder / "resume.safetensors", lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def load_resume(folder: Path, net: torch.nn.Module, optimizer: torch.optim.Optimizer) -> int:
    """Restore net and optimiser from ``resume.safetensors``; returns the last completed epoch."""
    path = folder / "resume.safetensors"
    tensors, meta = read_safetensors(path, "resume state")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise CheckpointError(f"{path}: field 'format_version': expected {FORMAT_VERSION}, got {meta.get('format_version')!r}")
    try:
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")}, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: resume state does not fit the configured network ({str(e).splitlines()[0]})") from None
    try:
        state: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in tensors.items():
            if k.startswith("opt."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
        epoch = int(meta["epoch"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"{path}: malformed optimiser state or epoch ({type(e).__name__}: {e}); "
                              "delete it to train from the start") from None
    return epoch
