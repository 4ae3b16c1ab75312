"""Fixtures of the baseline tests: the self-made part as a BOP models folder, the real LM-O models."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from patchvote.bop.io import ModelInfo, load_model, save_models_info
from patchvote.geometry.mesh import Mesh
from tests.baselines.views import BLOCK_ID, block_mesh


@pytest.fixture(scope="session")
def block_models(tmp_path_factory) -> tuple[Path, Mesh, float]:
    """(BOP models folder holding the block as object BLOCK_ID, its Mesh as read back, diameter mm)."""
    root = tmp_path_factory.mktemp("block_models")
    mesh = block_mesh()
    o3d.io.write_triangle_mesh(str(root / f"obj_{BLOCK_ID:06d}.ply"), mesh.to_open3d(), write_ascii=True)
    v = mesh.vertices
    diameter = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    save_models_info(root / "models_info.json", {BLOCK_ID: ModelInfo(diameter, v.min(0), v.max(0) - v.min(0))})
    return root, load_model(root / f"obj_{BLOCK_ID:06d}.ply"), diameter


@pytest.fixture(scope="session")
def lmo_models(lmo_dir) -> Path:
    return lmo_dir / "models"
