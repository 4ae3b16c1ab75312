"""Training Mask R-CNN on the RGB frames of a BOP dataset (e.g. synthetic frames from ``patchvote synth``).

Targets come from ``mask_visib``: one instance per annotated object whose visible fraction is at
least ``min_visib`` and whose visible mask has at least ``min_pixels`` pixels; its box is the mask's
tight box, its label the object's class index. Augmentation: colour jitter (brightness, contrast,
saturation), optionally camera effects (white balance, tone curve, blur or sharpening, noise, JPEG;
``camera_effects``) and horizontal flips, drawn from a seeded torch Generator. AdamW, linear warm-up, the
learning rate divided by 10 at each epoch of ``lr_steps``, gradient clipping; optionally an exponential
moving average of the weights, which the checkpoint then predicts with (``average``). A checkpoint is written
(atomically) after every epoch, and when training is interrupted (Ctrl-C, SIGTERM) or reaches its time
limit; ``resume`` continues from it, mid-epoch if need be. Before the first step the folder gets the
appearance check's templates of the dataset (patchvote.segment.templates), unless it has them. Every
random draw of a step (augmentation, torchvision's box samplers) derives from (seed, step) alone, and an
interruption is held back until the step in progress (forward pass, BatchNorm statistics, optimiser
update) is done, so a run resumed from any checkpoint ends where an uninterrupted one does.
"""
from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import math

import numpy as np
import torch
import torchvision.transforms.functional as TF
from torchvision.io import decode_jpeg, encode_jpeg
from tqdm import tqdm

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.errors import CheckpointError, ConfigError
from patchvote.segment.maskrcnn import (MaskRCNNConfig, TrainState, build_model, frame_tensor, initialise, load_segmenter,
                                        load_training_weights, save_segmenter)
from patchvote.segment.templates import Templates, build_templates

__all__ = ["TrainOptions", "frame_targets", "camera_effects", "augment", "train_segmenter"]

log = logging.getLogger(__name__)

TIME_DECAY = 0.75  # with a time limit, the fraction of it after which the rate is divided by 10


@dataclass(frozen=True)
class TrainOptions:
    """epochs: total epochs (a resumed run continues up to it); batch: images per step; lr: AdamW
    learning rate; lr_steps: epochs from which lr is divided by 10 (once per step passed; None: at
    3/4 of the epochs when there are at least 4, see ``steps``);
    weight_decay; warmup_steps: linear warm-up; min_visib / min_pixels: instance filter; jitter:
    colour-jitter strength in [0, 1); camera_effects: see ``camera_effects``; flip: horizontal flips;
    seed; average: the decay per step of an exponential moving average of the weights, which the
    checkpoint predicts with (0: none; the decay ramps up as (1 + step) / (10 + step) below it; a resumed
    run keeps its checkpoint's); time_limit_s: stop (with a
    checkpoint, resumable mid-epoch) once training has run this long; the rate is then also divided
    by 10 once ``TIME_DECAY`` of it has passed, if no epoch of ``steps`` came first, so that a budget
    shorter than the epochs still ends at the low rate."""

    epochs: int = 12
    batch: int = 2
    lr: float = 6e-4
    lr_steps: tuple[int, ...] | None = None
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_visib: float = 0.1
    min_pixels: int = 32
    jitter: float = 0.3
    camera_effects: bool = False
    flip: bool = True
    seed: int = 0
    average: float = 0.0
    time_limit_s: float | None = None

    def __post_init__(self):
        if self.epochs < 1 or self.batch < 1 or self.lr <= 0:
            raise ConfigError(f"epochs, batch and lr must be positive, got {self.epochs}, {self.batch}, {self.lr}")
        if not 0 <= self.average < 1:
            raise ConfigError(f"average: expected a decay in [0, 1), got {self.average}")
        if not 0 <= self.jitter < 1:
            raise ConfigError(f"jitter: expected a value in [0, 1), got {self.jitter}")
        if any(not 0 < e < self.epochs for e in self.steps):
            raise ConfigError(f"lr_steps: expected epochs between 1 and {self.epochs - 1}, got {self.lr_steps}")

    @property
    def steps(self) -> tuple[int, ...]:
        """The epochs from which the learning rate is divided by 10."""
        if self.lr_steps is not None:
            return self.lr_steps
        return (round(0.75 * self.epochs),) if self.epochs >= 4 else ()



@contextlib.contextmanager
def _step_uninterrupted():
    """Hold Ctrl-C and SIGTERM back until the block ends, then act on them as their handlers would.
    Python runs signal handlers in the main thread whichever thread the signal reached, so swapping the
    handlers holds them back reliably where a thread's signal mask does not."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: caught.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if caught:
        handler = previous[caught[0]]
        if callable(handler):
            handler(caught[0], None)
        elif handler != signal.SIG_IGN:
            raise KeyboardInterrupt

def frame_targets(frame: Frame, class_of: dict[int, int], min_visib: float = 0.1, min_pixels: int = 32) -> dict[str, torch.Tensor]:
    """torchvision detection targets of one frame. Args: class_of: obj_id -> class index (objects not
    in it are left out). Returns: boxes (N, 4) float x0, y0, x1, y1 px; labels (N,) int64; masks
    (N, H, W) uint8."""
    h, w = frame.rgb.shape[:2]
    boxes, labels, masks = [], [], []
    for inst in frame.instances:
        if inst.obj_id not in class_of or inst.mask_visib is None:
            continue
        if inst.info is not None and inst.info.visib_fract < min_visib:
            continue
        m = inst.mask_visib
        if m.sum() < min_pixels:
            continue
        v, u = np.nonzero(m)
        boxes.append([u.min(), v.min(), u.max() + 1, v.max() + 1])
        labels.append(class_of[inst.obj_id])
        masks.append(m)
    return {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "labels": torch.tensor(labels, dtype=torch.int64),
            "masks": torch.from_numpy(np.stack(masks).astype(np.uint8)) if masks else torch.zeros((0, h, w), dtype=torch.uint8)}


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * torch.rand(1, generator=gen).item()


def camera_effects(rgb: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """What a real camera does to an image and the renderer does not: a white balance (per-channel
    gain 0.75-1.25), a tone curve (gamma 0.7-1.4), a Gaussian blur (sigma 0.5-1.5 px, 30 % of the
    draws) or an unsharp mask (amount 0.5-1.5, 30 %), Gaussian noise (sigma 0-0.03) and JPEG
    compression (quality 30-90, half the draws). Args: rgb (3, H, W) float in [0, 1].
    Returns: (3, H, W) float in [0, 1] (a new tensor)."""
    gain = torch.tensor([_uniform(gen, 0.75, 1.25) for _ in range(3)])[:, None, None]
    rgb = (rgb * gain).clamp(0, 1) ** _uniform(gen, 0.7, 1.4)
    pick = torch.rand(1, generator=gen).item()
    if pick < 0.6:
        sigma = _uniform(gen, 0.5, 1.5) if pick < 0.3 else 1.0
        blurred = TF.gaussian_blur(rgb, [2 * math.ceil(3 * sigma) + 1] * 2, [sigma, sigma])
        rgb = blurred if pick < 0.3 else rgb + _uniform(gen, 0.5, 1.5) * (rgb - blurred)
    rgb = (rgb + _uniform(gen, 0.0, 0.03) * torch.randn(rgb.shape, generator=gen)).clamp(0, 1)
    if torch.rand(1, generator=gen).item() < 0.5:
        jpeg = encode_jpeg((rgb * 255).round().to(torch.uint8), quality=int(_uniform(gen, 30, 90)))
        rgb = decode_jpeg(jpeg).float() / 255
    return rgb


def augment(image: torch.Tensor, target: dict[str, torch.Tensor], gen: torch.Generator, jitter: float = 0.3,
            flip: bool = True, effects: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Colour jitter (of the RGB channels), camera effects when ``effects`` (see camera_effects) and
    horizontal flip. Args: image (C, H, W) float, RGB in [0, 1] first; target as frame_targets.
    Returns: the augmented pair (new tensors)."""
    if jitter > 0:
        b, c, s = (1 + jitter * (2 * torch.rand(3, generator=gen) - 1)).tolist()
        rgb = image[:3] * b
        mean = rgb.mean()
        rgb = (rgb - mean) * c + mean
        grey = (0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2])[None]
        image = torch.cat([((rgb - grey) * s + grey).clamp_(0, 1), image[3:]])
    if effects:
        image = torch.cat([camera_effects(image[:3], gen), image[3:]])
    if flip and torch.rand(1, generator=gen).item() < 0.5:
        w = image.shape[-1]
        image = image.flip(-1)
        boxes = target["boxes"].clone()
        boxes[:, [0, 2]] = w - target["boxes"][:, [2, 0]]
        target = {"boxes": boxes, "labels": target["labels"], "masks": target["masks"].flip(-1)}
    return image, target


def _optimizer(model: torch.nn.Module, opt: TrainOptions) -> torch.optim.Optimizer:
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=opt.lr, weight_decay=opt.weight_decay)


@torch.no_grad()
def _update_average(averaged: dict[str, torch.Tensor], model: torch.nn.Module, decay: float) -> None:
    """averaged <- decay * averaged + (1 - decay) * the model's weights (floating-point entries)."""
    for k, v in model.state_dict().items():
        if v.is_floating_point():
            averaged[k].mul_(decay).add_(v.detach(), alpha=1 - decay)
        else:
            averaged[k].copy_(v)


def train_segmenter(dataset: BopDataset, out: str | Path, config: MaskRCNNConfig | None, opt: TrainOptions,
          weights: str | Path | None = None, resume: bool = False, scene_ids: list[int] | None = None,
          progress: bool = True) -> TrainState:
    """Train (or resume training) a Mask R-CNN on the frames of ``dataset`` and checkpoint it to ``out``.

    Args: config: the network (ignored when resuming: the checkpoint's is used); weights: what to
    start from, None (scratch), 'imagenet', 'coco' or a state dict file (see maskrcnn.initialise); resume: continue the checkpoint in ``out``;
    scene_ids: restrict to these scenes. Returns: the final TrainState.
    Raises ConfigError (an existing ``out`` without ``resume``, no usable frame) or CheckpointError.
    """
    out = Path(out)
    exists = (out / "config.json").exists()
    if exists and not resume:
        raise ConfigError(f"{out}: a checkpoint exists already; pass --resume to continue it, or another --out")
    if resume and not exists:
        raise CheckpointError(f"{out}: no checkpoint to resume (no config.json)")
    if resume:
        model, config, state, opt_state = load_segmenter(out, with_optimizer=True)
        optimizer = _optimizer(model, opt)
        optimizer.load_state_dict(opt_state)
        state = replace(state, lr=opt.lr, batch=opt.batch)
        averaged = None
        if state.average:
            averaged = {k: v.clone() for k, v in model.state_dict().items()}
            model.load_state_dict(load_training_weights(out, state))
    else:
        if config is None:
            raise ConfigError("a network configuration is needed to start training")
        torch.manual_seed(opt.seed)  # the layers initialised at random
        model = build_model(config)
        log.info("starting from %s", initialise(model, config, weights))
        optimizer = _optimizer(model, opt)
        state = TrainState(seed=opt.seed, lr=opt.lr, batch=opt.batch, average=opt.average)
        averaged = {k: v.detach().clone() for k, v in model.state_dict().items()} if opt.average else None
    if Templates.load(out) is None:  # the appearance check's, made once per checkpoint
        build_templates(dataset, config.obj_ids, scene_ids, progress=progress).save(out)
    class_of = {o: c for c, o in config.class_to_obj().items()}
    unknown = sorted(set(dataset.models_info) - set(class_of))
    if unknown:
        log.warning("objects %s of the dataset are not classes of the network; their instances are ignored", unknown)

    items = [(f.scene_id, f.im_id) for f in dataset.frames(scene_ids, load_rgb=False, load_masks=False)]
    if not items:
        raise ConfigError(f"{dataset.root / dataset.split}: no frames to train on")
    model.train()
    start = time.monotonic()
    for epoch in range(state.epoch, opt.epochs):
        order = torch.randperm(len(items), generator=torch.Generator().manual_seed(state.seed * 100003 + epoch)).tolist()
        order = order[state.epoch_images:]  # a resumed epoch goes on with the images not yet seen
        batches = [order[i:i + opt.batch] for i in range(0, len(order), opt.batch)]
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{opt.epochs}", disable=not progress, unit="step")
        running = None
        try:
            for idx in bar:
                draw = 2 * (state.seed * 100003 + state.step)
                gen = torch.Generator().manual_seed(draw)
                torch.manual_seed(draw + 1)  # torchvision's RPN / RoI samplers use the global generator
                images, targets = [], []
                for i in idx:
                    frame = dataset.frame(*items[i])
                    image, target = augment(frame_tensor(frame, config), frame_targets(frame, class_of, opt.min_visib, opt.min_pixels),
                                            gen, opt.jitter, opt.flip, opt.camera_effects)
                    images.append(image)
                    targets.append(target)
                decay = 0.1 ** sum(epoch >= e for e in opt.steps)
                if decay == 1 and opt.time_limit_s is not None and time.monotonic() - start > TIME_DECAY * opt.time_limit_s:
                    decay = 0.1
                for g in optimizer.param_groups:
                    g["lr"] = opt.lr * decay * min(1.0, (state.step + 1) / max(opt.warmup_steps, 1))
                # An interruption waits for the step: the forward pass updates the BatchNorm statistics, so
                # the weights, those statistics and the step count saved on an interruption agree.
                with _step_uninterrupted():
                    losses = model(images, targets)
                    loss = sum(losses.values())
                    if not torch.isfinite(loss):
                        raise ConfigError(f"training diverged at step {state.step} (loss {loss.item()}); lower --lr")
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                    optimizer.step()
                    state = replace(state, step=state.step + 1, epoch_images=state.epoch_images + len(idx))
                    if averaged is not None:
                        _update_average(averaged, model, min(state.average, state.step / (state.step + 9)))
                running = loss.item() if running is None else 0.9 * running + 0.1 * loss.item()
                bar.set_postfix(loss=f"{running:.3f}", mask=f"{losses['loss_mask'].item():.3f}")
                if opt.time_limit_s is not None and time.monotonic() - start > opt.time_limit_s:
                    bar.close()
                    save_segmenter(out, model, config, state, optimizer, averaged)
                    log.info("time limit reached in epoch %d after %d images; checkpoint %s", epoch + 1, state.epoch_images, out)
                    return state
        except KeyboardInterrupt:
            bar.close()
            save_segmenter(out, model, config, state, optimizer, averaged)
            raise
        state = replace(state, epoch=epoch + 1, epoch_images=0)
        save_segmenter(out, model, config, state, optimizer, averaged)
        log.info("epoch %d: loss %.4f, checkpoint %s", epoch + 1, running, out)
    return state
