"""A tiny synthetic BOP dataset for the segmentation tests: three of the demo parts on a textured
table with a distractor, 160 x 120 px, made by ``patchvote.synth.generate_dataset``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from patchvote.bop import io
from patchvote.synth.objects import write_demo_models
from patchvote.synth.scenes import LM_CAMERA, SynthConfig, generate_dataset

W, H = 160, 120


def write_dataset(root: Path, images: int = 4, seed: int = 0) -> Path:
    """A BOP dataset at ``root``: one scene of ``images`` frames of demo parts 1-3, seen from 0.3-0.45 m
    by the LineMOD camera scaled to W x H."""
    models = write_demo_models(root.parent / f"{root.name}_models")
    camera = root.parent / f"{root.name}_camera.json"
    K = LM_CAMERA.K * np.array([[W / 640], [H / 480], [1.0]])
    io.save_camera(camera, io.Camera(K, W, H))
    cfg = SynthConfig(scenes=1, images=images, objects=(1, 2, 3), distractors=1, camera=str(camera),
                      distance_mm=(300.0, 450.0), seed=seed)
    return generate_dataset(models, root, cfg)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("bop") / "tiny")


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A tiny MobileNet Mask R-CNN trained one epoch (2 steps of 2 images, 120 px) by the CLI."""
    from patchvote.cli import main

    out = tmp_path_factory.mktemp("ckpt") / "maskrcnn"
    assert main(["segment", "train", "--dataset", str(tiny_dataset), "--out", str(out), "--epochs", "1",
                 "--batch", "2", "--min-size", "120", "--max-size", "160"]) == 0
    return out
