"""Triangle meshes: loading (PLY/OBJ/STL, mm) and dense, seeded surface sampling with normals."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from patchvote.errors import MeshError

__all__ = ["Mesh", "load_mesh", "sample_surface"]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in the model frame (OCF), mm.

    vertices (V, 3) float64; faces (F, 3) int64; vertex_normals (V, 3) unit; vertex_colors (V, 3) in
    [0, 1] or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    vertex_colors: np.ndarray | None = None

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit normals by the right-hand rule on the face's vertex order."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    @property
    def face_areas(self) -> np.ndarray:
        """(F,) mm^2."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def to_open3d(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.faces.astype(np.int32)))
        m.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals)
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors)
        return m


def load_mesh(path: str | Path) -> Mesh:
    """Read a mesh file. Vertex normals are computed when the file has none. Raises MeshError for a
    missing/unreadable file or a mesh without vertices or faces."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    m = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(m.vertices, dtype=np.float64)
    faces = np.asarray(m.triangles, dtype=np.int64)
    if len(vertices) == 0:
        raise MeshError(f"{path}: mesh has no vertices (unreadable or empty file)")
    if len(faces) == 0:
        raise MeshError(f"{path}: mesh has no faces; a triangle mesh is needed to sample its surface")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{path}: mesh has non-finite vertex coordinates")
    if not m.has_vertex_normals():
        m.compute_vertex_normals()
    normals = np.asarray(m.vertex_normals, dtype=np.float64)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = np.asarray(m.vertex_colors, dtype=np.float64) if m.has_vertex_colors() else None
    return Mesh(vertices, faces, normals, colors)


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on the surface with face normals.

    Args: mesh; n points; rng seeded generator. Returns: points (n, 3) mm, normals (n, 3) unit.
    """
    areas = mesh.face_areas
    if areas.sum() <= 0:
        raise MeshError("mesh has zero surface area")
    face = rng.choice(len(areas), size=n, p=areas / areas.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    v = mesh.vertices[mesh.faces[face]]
    points = v[:, 0] + a[:, None] * (v[:, 1] - v[:, 0]) + b[:, None] * (v[:, 2] - v[:, 0])
    normals = mesh.face_normals[face]
    # Faces wound against their vertex normals (some scanned models) take the vertex normals' side.
    vn = mesh.vertex_normals[mesh.faces[face]].sum(axis=1)
    normals *= np.where(np.einsum("ij,ij->i", normals, vn) < 0, -1.0, 1.0)[:, None]
    return points, normals
