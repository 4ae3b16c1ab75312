"""Fixtures of the baseline tests: a self-made non-symmetric object as a BOP models folder, the real
LM-O models when present, and a renderer of posed instances to object clouds."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from patchvote.bop.io import ModelInfo, load_model, save_models_info
from patchvote.geometry.camera import depth_to_cloud
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import make_T, transform_points
from patchvote.synth.render import Renderer

LMO = Path(__file__).resolve().parents[3] / "shared" / "data" / "lmo"
K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])  # the LM camera
W, H = 640, 480
BLOCK_ID = 7


def block_mesh() -> Mesh:
    """A non-symmetric part, mm: a 120x60x30 base, a cylindrical post (r 18, h 50) on one end, a
    30x20x20 lug on one side and a half-sunk ball (r 15) on top."""
    parts = [trimesh.creation.box((120, 60, 30)),
             trimesh.creation.cylinder(18, 50, sections=32, transform=make_T(np.eye(3), [40, 5, 40])),
             trimesh.creation.box((30, 20, 20), make_T(np.eye(3), [-20, -40, 0])),
             trimesh.creation.icosphere(2, 15).apply_translation([-30, 10, 15])]
    m = trimesh.util.concatenate(parts)
    return Mesh(np.array(m.vertices, float), np.array(m.faces, np.int64), np.array(m.vertex_normals, float))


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
def lmo_models() -> Path:
    if not (LMO / "models" / "models_info.json").is_file():
        pytest.skip(f"{LMO}: LM-O data not present")
    return LMO / "models"


def pose(rotvec_deg: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    """T_m2c (4, 4) from a rotation vector in degrees and a translation in mm."""
    return make_T(Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix(), t)


def render_cloud(mesh: Mesh, poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Noiseless depth (H, W) mm of the posed instances and the cloud (N, 3) mm of all of them."""
    r = Renderer({0: mesh}).render(K, W, H, [(0, T) for T in poses])
    return r.depth, depth_to_cloud(r.depth, K, r.visible >= 0)[0]


def add(T_est: np.ndarray, T_gt: np.ndarray, mesh: Mesh) -> float:
    """ADD over the mesh vertices, mm."""
    return float(np.linalg.norm(transform_points(T_est, mesh.vertices) - transform_points(T_gt, mesh.vertices), axis=1).mean())
