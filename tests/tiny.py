"""The tiny 3DPVNet configuration of the test suite: a small network trained for a moment (seconds;
its votes are poor, its shapes and files are real). One hypothesis per patch: an untrained head's
four hypotheses share each patch's weight evenly, and such scattered votes rarely form a cluster, while
the tests that use this network are about files, resumption and errors, not about votes."""
from __future__ import annotations

from patchvote.config import Config

TINY = dict(patch={"radius": 0.3, "points": 32, "patches": 24, "neighbours": 4},
            net={"backbone": (16, 32), "head": (64, 32), "hypotheses": 1},
            data={"views": 10, "distance_mm": (500.0, 700.0)},
            train={"epochs": 3, "lr_steps": (100,)})


def tiny(**over) -> Config:
    """The fast preset with TINY's sizes, then ``over`` (as Config.replace)."""
    return Config.preset("fast").replace(**TINY).replace(**over)


def train_again_in_place(checkpoints, obj_id: int = 1) -> None:
    """Change one weight of ``checkpoints/obj_XXXXXX/weights.safetensors``: the same folder, another
    network, as a training run again into it would leave."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    weights = f"{checkpoints}/obj_{obj_id:06d}/weights.safetensors"
    with safe_open(weights, "pt") as f:
        tensors, meta = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
    first = sorted(tensors)[0]
    tensors[first] = tensors[first] + 1e-3
    save_file(tensors, weights, metadata=meta)
