"""Demo objects: procedural, non-symmetric, watertight CAD-like parts, written as BOP models.

Built without boolean operations, so that no CSG engine is needed:
- surfaces of revolution (``trimesh.creation.revolve``) made non-symmetric by milled flats, i.e. the
  vertices beyond a plane projected onto it (topology, hence watertightness, is kept);
- prisms of star-shaped polygons, capped by triangle fans from a point of the polygon's kernel.
Each part is centred on its bounding box, in mm, with one colour a part.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from patchvote.bop.io import ModelInfo, atomic_write, save_models_info
from patchvote.errors import MeshError
from patchvote.geometry.mesh import Mesh

__all__ = ["demo_objects", "compute_model_info", "write_demo_models", "write_model"]


def _flatten(vertices: np.ndarray, select: np.ndarray, direction, offset: float) -> None:
    """Mill a flat: selected vertices beyond ``offset`` along the unit ``direction`` are moved onto the
    plane ``x . direction = offset`` (in place)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    h = vertices @ d - offset
    move = select & (h > 0)
    vertices[move] -= h[move, None] * d


def _prism(polygon: np.ndarray, kernel: np.ndarray, height: float) -> trimesh.Trimesh:
    """Extrude a counter-clockwise, star-shaped polygon (P, 2) along z over [0, height]; ``kernel`` (2,)
    must see every edge (each fan triangle counter-clockwise)."""
    p = np.asarray(polygon, dtype=np.float64)
    n = len(p)
    a, b = p - kernel, np.roll(p, -1, axis=0) - kernel
    if np.any(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] <= 0):
        raise MeshError("prism: the kernel point does not see every polygon edge")
    ring0 = np.c_[p, np.zeros(n)]
    ring1 = np.c_[p, np.full(n, height)]
    vertices = np.vstack([ring0, ring1, [[*kernel, 0.0], [*kernel, height]]])
    i = np.arange(n)
    j = (i + 1) % n
    c0, c1 = 2 * n, 2 * n + 1
    sides = np.vstack([np.c_[i, j, n + j], np.c_[i, n + j, n + i]])
    bottom = np.c_[np.full(n, c0), j, i]
    top = np.c_[np.full(n, c1), n + i, n + j]
    return trimesh.Trimesh(vertices, np.vstack([sides, bottom, top]), process=True)


def _stepped_shaft() -> trimesh.Trimesh:
    # (r, z) profile: journal, collar, long step with a milled key flat, end chamfer; a second flat on
    # the journal, at 90 degrees to the key flat.
    profile = [(0, 0), (12, 0), (12, 5), (12, 30), (12, 35), (20, 35), (20, 55), (15, 55), (15, 75), (15, 120),
               (15, 127), (12, 130), (0, 130)]
    m = trimesh.creation.revolve(np.array(profile, float), sections=72)
    v = m.vertices.copy()
    r = np.linalg.norm(v[:, :2], axis=1)
    _flatten(v, (v[:, 2] >= 75 - 1e-6) & (v[:, 2] <= 120 + 1e-6) & (r < 15.5), [0, 1, 0], 8.0)
    _flatten(v, (v[:, 2] >= 5 - 1e-6) & (v[:, 2] <= 30 + 1e-6) & (r < 12.5), [1, 0, 0], 7.0)
    return trimesh.Trimesh(v, m.faces, process=True)


def _flanged_bushing() -> trimesh.Trimesh:
    # Closed (r, z) loop: bore 12, hub 22 x 45 high, flange 45 x 10; two wrench flats 115 deg apart.
    loop = [(12, 0), (45, 0), (45, 10), (22, 10), (22, 45), (12, 45), (12, 0)]
    m = trimesh.creation.revolve(np.array(loop, float), sections=72)
    v = m.vertices.copy()
    flange = np.linalg.norm(v[:, :2], axis=1) > 44
    for angle in (0.0, np.deg2rad(115)):
        _flatten(v, flange, [np.cos(angle), np.sin(angle), 0], 37.0)
    return trimesh.Trimesh(v, m.faces, process=True)


def _chamfered_l_block() -> trimesh.Trimesh:
    poly = [(0, 0), (90, 0), (90, 25), (35, 25), (35, 62), (27, 70), (0, 70)]
    return _prism(np.array(poly, float), np.array([10.0, 10.0]), 40.0)


def _gusset_bracket() -> trimesh.Trimesh:
    poly = [(0, 0), (80, 0), (80, 8), (30, 8), (8, 30), (8, 95), (0, 95)]
    return _prism(np.array(poly, float), np.array([4.0, 4.0]), 45.0)


# obj_id -> (name, builder, RGB colour in [0, 1])
_PARTS = {
    1: ("stepped-shaft", _stepped_shaft, (0.72, 0.74, 0.78)),
    2: ("flanged-bushing", _flanged_bushing, (0.85, 0.55, 0.15)),
    3: ("chamfered-l-block", _chamfered_l_block, (0.20, 0.45, 0.80)),
    4: ("gusset-bracket", _gusset_bracket, (0.25, 0.65, 0.30)),
}


def demo_objects() -> dict[int, Mesh]:
    """The demo parts by obj_id (1: stepped shaft with key flat, 2: flanged bushing with two wrench
    flats, 3: chamfered L-block, 4: gusset bracket). Each watertight, outward-wound, centred on its
    bounding box, mm, with vertex normals and colours. Deterministic."""
    out = {}
    for obj_id, (name, build, colour) in _PARTS.items():
        tm = build()
        if not (tm.is_watertight and tm.is_winding_consistent and tm.volume > 0):
            raise MeshError(f"demo object {name}: construction is not a closed, outward-wound surface")
        v = tm.vertices - (tm.vertices.min(0) + tm.vertices.max(0)) / 2
        tm = trimesh.Trimesh(v, tm.faces, process=False)
        out[obj_id] = Mesh(np.array(tm.vertices), np.array(tm.faces, dtype=np.int64),
                           np.array(tm.vertex_normals), np.tile(np.asarray(colour), (len(v), 1)))
    return out


def compute_model_info(mesh: Mesh) -> ModelInfo:
    """BOP model info: diameter = the largest distance between two vertices; min/size of the
    axis-aligned bounding box, mm. No symmetries are detected."""
    v = mesh.vertices
    hull = v[ConvexHull(v).vertices] if len(v) >= 4 else v
    lo, hi = v.min(0), v.max(0)
    return ModelInfo(float(pdist(hull).max()), lo, hi - lo)


def write_model(path: str | Path, mesh: Mesh) -> None:
    """Write a BOP model PLY (binary, vertex normals, vertex colours as uchar) atomically."""
    o3d_mesh = mesh.to_open3d()

    def write(tmp: Path) -> None:
        if not o3d.io.write_triangle_mesh(str(tmp), o3d_mesh, write_ascii=False, write_vertex_normals=True,
                                          write_vertex_colors=mesh.vertex_colors is not None):
            raise MeshError(f"{path}: could not write the mesh")

    atomic_write(Path(path).with_suffix(".ply"), write)


def write_demo_models(out_dir: str | Path) -> Path:
    """Write the demo objects as BOP models: ``OUT/obj_XXXXXX.ply`` and ``OUT/models_info.json``.
    Returns: the models folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    infos = {}
    for obj_id, mesh in demo_objects().items():
        write_model(out / f"obj_{obj_id:06d}.ply", mesh)
        infos[obj_id] = compute_model_info(mesh)
    save_models_info(out / "models_info.json", infos)
    return out
