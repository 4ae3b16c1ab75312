import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from patchvote.bop.io import load_model, load_models_info
from patchvote.geometry.mesh import Mesh, sample_surface
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.synth.objects import compute_model_info, demo_objects, write_demo_models


def test_parts_are_closed_outward_and_sized():
    objs = demo_objects()
    assert 3 <= len(objs) <= 4
    for obj_id, m in objs.items():
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, obj_id
        assert 60 <= compute_model_info(m).diameter <= 200
        assert np.allclose(m.vertices.min(0), -m.vertices.max(0))  # centred on the bounding box
        assert m.vertex_colors is not None and m.vertex_colors.shape == m.vertices.shape
        # Sampled normals point outward: a step along them leaves the solid.
        pts, normals = sample_surface(m, 300, np.random.default_rng(obj_id))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))

        def inside(p):
            return scene.compute_occupancy(o3d.core.Tensor(p.astype(np.float32))).numpy() > 0

        assert not inside(pts + 0.3 * normals).any() and inside(pts - 0.3 * normals).mean() > 0.95


def _min_symmetry_distance(m) -> float:
    """The smallest, over candidate rotations (about a principal axis by 360/n, n = 2..6; by 180 deg
    about axes in the planes of two principal axes), of the 99th-percentile distance (mm) from the
    rotated surface samples to the surface samples."""
    pts, _ = sample_surface(m, 12000, np.random.default_rng(0))
    pts = pts - pts.mean(0)
    _, axes = np.linalg.eigh(np.cov(pts.T))
    tree = cKDTree(pts)
    probe = pts[:1500]
    candidates = [axes[:, i] * 2 * np.pi / n for i in range(3) for n in range(2, 7)]
    for i in range(3):
        j, k = [x for x in range(3) if x != i]
        candidates += [np.pi * (np.cos(a) * axes[:, j] + np.sin(a) * axes[:, k]) for a in np.linspace(0, np.pi, 8, endpoint=False)]
    return min(np.percentile(tree.query(probe @ axis_angle_to_matrix(rv).T)[0], 99) for rv in candidates)


def test_parts_are_not_symmetric():
    for obj_id, m in demo_objects().items():
        assert _min_symmetry_distance(m) > 3.0, obj_id
    # The measure does find the symmetry of a plain stepped shaft and of a box.
    shaft = trimesh.creation.revolve(np.array([(0, 0), (15, 0), (15, 40), (10, 40), (10, 100), (0, 100)], float), sections=72)
    for tm in (shaft, trimesh.creation.box((90, 60, 30))):
        assert _min_symmetry_distance(Mesh(np.array(tm.vertices), np.array(tm.faces), np.array(tm.vertex_normals))) < 2.0


def test_written_models_are_deterministic_bop(tmp_path):
    a, b = write_demo_models(tmp_path / "a"), write_demo_models(tmp_path / "b")
    names = sorted(p.name for p in a.iterdir())
    assert names == ["models_info.json", "obj_000001.ply", "obj_000002.ply", "obj_000003.ply", "obj_000004.ply"]
    assert all((a / n).read_bytes() == (b / n).read_bytes() for n in names)
    infos = load_models_info(a / "models_info.json")
    for obj_id, m in demo_objects().items():
        loaded = load_model(a / f"obj_{obj_id:06d}.ply")
        assert np.allclose(loaded.vertices, m.vertices, atol=1e-5) and loaded.vertex_colors is not None
        pair = np.linalg.norm(m.vertices[:, None] - m.vertices[None], axis=-1).max()
        assert infos[obj_id].diameter == np.float64(pair) or abs(infos[obj_id].diameter - pair) < 1e-9
        assert np.allclose(infos[obj_id].min + infos[obj_id].size, m.vertices.max(0))
