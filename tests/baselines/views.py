"""Rendered views for the baseline tests: a self-made non-symmetric part, posed instances rendered
with the LM camera into object clouds, and ADD."""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from patchvote.geometry.camera import depth_to_cloud
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import make_T, transform_points
from patchvote.synth.render import Renderer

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
