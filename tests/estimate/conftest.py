"""A 3DPVNet checkpoint of the test part trained here, and synthetic frames of it."""
from __future__ import annotations

from pathlib import Path

import pytest

from patchvote.bop.io import load_models_info
from patchvote.config import Config
from patchvote.synth.scenes import SynthConfig, generate_dataset
from patchvote.train.loop import train

# Small but real: enough for the part's poses to be found on noisy synthetic frames.
PART_TRAINING = dict(data={"views": 160}, train={"epochs": 40, "lr_steps": (28, 35)})


@pytest.fixture(scope="session")
def part_checkpoints(part_models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpts")
    info = load_models_info(part_models / "models_info.json")[1]
    train(part_models / "obj_000001.ply", 1, info, out, Config.preset("fast").replace(**PART_TRAINING), progress=False)
    return out


@pytest.fixture(scope="session")
def part_scenes(part_models, tmp_path_factory) -> Path:
    """Noisy frames: 2 scenes x 3 images, two instances of the part each, distractors around."""
    out = tmp_path_factory.mktemp("data") / "part"
    return generate_dataset(part_models, out, SynthConfig(scenes=2, images=3, instances=2, distractors=3,
                                                          distance_mm=(500.0, 900.0), seed=3))
