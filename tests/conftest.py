"""Shared fixtures: the real LM-O data beside the checkout (skipped when absent) and a small
non-symmetric CAD part made here."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


@pytest.fixture(scope="session")
def lmo_dir() -> Path:
    if not (LMO / "models" / "models_info.json").exists():
        pytest.skip("real LM-O data (../shared/data/lmo) not present")
    return LMO


def make_part() -> trimesh.Trimesh:
    """An L-shaped block with an off-centre peg: no symmetry, about 90 mm across."""
    base = trimesh.creation.box(extents=(60, 40, 15))
    wall = trimesh.creation.box(extents=(12, 40, 45))
    wall.apply_translation((24, 0, 30))
    peg = trimesh.creation.cylinder(radius=6, height=20, sections=24)
    peg.apply_translation((-15, 8, 17.5))
    part = trimesh.util.concatenate([base, wall, peg])
    part.apply_translation(-part.bounds.mean(axis=0))
    return part


@pytest.fixture(scope="session")
def part_models(tmp_path_factory) -> Path:
    """A BOP models folder holding the part as object 1."""
    from patchvote.bop.io import ModelInfo, save_models_info

    folder = tmp_path_factory.mktemp("models")
    part = make_part()
    part.export(folder / "obj_000001.ply")
    v = part.vertices
    diameter = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    save_models_info(folder / "models_info.json", {1: ModelInfo(diameter, v.min(0), v.max(0) - v.min(0))})
    return folder


@pytest.fixture(scope="session")
def tiny_checkpoints(part_models, tmp_path_factory) -> Path:
    """A checkpoints root holding obj_000001/, the part trained for 2 epochs with the tiny network of
    the training tests (seconds; its votes are poor, its shapes and files are real)."""
    from patchvote.bop.io import load_models_info
    from patchvote.train.loop import train
    from tests.tiny import tiny

    root = tmp_path_factory.mktemp("checkpoints")
    cfg = tiny(train={"epochs": 2})
    train(part_models / "obj_000001.ply", 1, load_models_info(part_models / "models_info.json")[1], root, cfg, progress=False)
    return root
