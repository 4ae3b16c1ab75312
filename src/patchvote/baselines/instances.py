"""What both baselines share: the per-object model built once from a BOP models folder."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
from tqdm import tqdm

from patchvote.bop.io import ModelInfo, load_model, load_models_info
from patchvote.errors import BopFormatError
from patchvote.geometry.mesh import Mesh, sample_surface
from patchvote.pipeline import PoseModel
from patchvote.refine import ModelCloud

__all__ = ["SampledModel", "sampled_model", "fit_models"]

F = TypeVar("F")


@dataclass(frozen=True)
class SampledModel:
    """One object as the baselines use it: obj_id; info (models_info.json entry); points (N, 3) mm and
    normals (N, 3) unit, a dense surface sampling in the model frame; icp: the same as a ModelCloud
    (the classic form's ICP); pose: the back-end's view of the object, as 3DPVNet's."""

    obj_id: int
    info: ModelInfo
    points: np.ndarray
    normals: np.ndarray
    icp: ModelCloud
    pose: PoseModel

    @property
    def diameter(self) -> float:
        return self.info.diameter


def sampled_model(obj_id: int, mesh: Mesh, info: ModelInfo, dense_points: int, seed: int) -> SampledModel:
    """Sample ``dense_points`` points of the mesh surface (seeded) into a SampledModel."""
    points, normals = sample_surface(mesh, dense_points, np.random.default_rng(seed))
    pose = PoseModel(obj_id, mesh, info.diameter, info.symmetry_transforms(), seed)
    return SampledModel(obj_id, info, points, normals, ModelCloud(points, normals, info.diameter), pose)


def fit_models(models_dir: str | Path, obj_ids: list[int] | None, dense_points: int, seed: int,
               fit: Callable[[SampledModel], F], desc: str) -> dict[int, tuple[SampledModel, F]]:
    """Build the SampledModel of each object of a BOP models folder and fit a method to it, once.

    Args: models_dir: folder with models_info.json and obj_XXXXXX.ply; obj_ids: objects to prepare
    (None = all in models_info.json); dense_points, seed: the surface sampling; fit: method-specific
    preparation of one model (e.g. PPF training); desc: progress bar label.
    Returns: obj_id -> (SampledModel, fit's result). Raises BopFormatError for unknown ids or files.
    """
    models_dir = Path(models_dir)
    infos = load_models_info(models_dir / "models_info.json")
    ids = sorted(infos) if obj_ids is None else [int(i) for i in obj_ids]
    missing = [i for i in ids if i not in infos]
    if missing:
        raise BopFormatError(models_dir / "models_info.json", f"no entry for object id(s) {missing}; it has {sorted(infos)}")
    out = {}
    for obj_id in tqdm(ids, desc=desc, unit="obj"):
        mesh = load_model(models_dir / f"obj_{obj_id:06d}.ply", infos[obj_id])
        model = sampled_model(obj_id, mesh, infos[obj_id], dense_points, seed)
        out[obj_id] = (model, fit(model))
    return out
