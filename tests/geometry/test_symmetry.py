"""Near-symmetries of a model: found where the shape has them, refused where it has none."""
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from patchvote.geometry.symmetry import near_symmetries
from patchvote.geometry.se3 import transform_points
from tests.conftest import make_part


def _surface(mesh: trimesh.Trimesh, n: int = 3000) -> np.ndarray:
    return trimesh.sample.sample_surface(mesh, n, seed=0)[0]


def _angle(S: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(S[:3, :3]) - 1) / 2, -1, 1))))


def test_a_box_has_three_half_turns_about_its_axes():
    box = trimesh.creation.box(extents=(80.0, 50.0, 20.0))
    box.apply_translation((5.0, -3.0, 2.0))  # the turns are about the centroid, not the origin
    pts = _surface(box)
    d = float(np.linalg.norm([80, 50, 20]))
    S = near_symmetries(pts, d, 0.02, 8)
    assert len(S) == 3
    axes = sorted(int(np.argmax(np.diag(s[:3, :3]))) for s in S)  # the axis a half turn keeps
    assert axes == [0, 1, 2]
    tree = cKDTree(pts)
    for s in S:
        assert abs(_angle(s) - 180) < 5
        moved = transform_points(s, pts)
        assert tree.query(moved)[0].mean() < 0.02 * d  # the surface onto itself (ADD-S)
        assert np.linalg.norm(moved - pts, axis=1).mean() >= 0.1 * d  # yet another pose (ADD)
    # declared symmetries are the same pose: not offered again; the count caps the answer
    assert len(near_symmetries(pts, d, 0.02, 8, symmetries=np.concatenate([np.eye(4)[None], S]))) == 0
    assert len(near_symmetries(pts, d, 0.02, 1)) == 1 and len(near_symmetries(pts, d, 0.02, 0)) == 0


def test_the_test_part_has_none_at_a_strict_tolerance():
    part = make_part()
    d = float(np.max(np.linalg.norm(part.vertices[:, None] - part.vertices[None], axis=-1)))
    assert len(near_symmetries(_surface(part), d, 0.01, 8)) == 0
