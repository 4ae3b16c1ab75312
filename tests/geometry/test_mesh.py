import numpy as np
import pytest
import trimesh

from patchvote.errors import MeshError
from patchvote.geometry.mesh import Mesh, sample_surface
from patchvote.geometry.se3 import compose, invert, make_T, transform_points
from patchvote.geometry.rotations import axis_angle_to_matrix


def test_sample_surface_on_a_box():
    tm = trimesh.creation.box((40.0, 20.0, 10.0))
    m = Mesh(np.array(tm.vertices), np.array(tm.faces), np.array(tm.vertex_normals))
    pts, normals = sample_surface(m, 5000, np.random.default_rng(0))
    half = np.array([20.0, 10.0, 5.0])
    on_face = np.isclose(np.abs(pts), half, atol=1e-9)
    assert np.all(on_face.any(1)) and np.all(np.abs(pts) <= half + 1e-9)
    # Outward normals: unit, along an axis of a face the point lies on, with the point's sign.
    axis = np.abs(normals).argmax(1)
    i = np.arange(5000)
    assert np.allclose(np.abs(normals[i, axis]), 1) and on_face[i, axis].all()
    assert np.all(normals[i, axis] == np.sign(pts[i, axis]))
    # Area-uniform: the share of points on the two large faces is their share of the area.
    assert abs((axis == 2).mean() - 2 * 800 / (2 * (800 + 400 + 200))) < 0.03
    a, _ = sample_surface(m, 10, np.random.default_rng(1))
    b, _ = sample_surface(m, 10, np.random.default_rng(1))
    assert np.array_equal(a, b)
    flat = Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 3)))
    with pytest.raises(MeshError, match="zero surface area"):
        sample_surface(flat, 10, np.random.default_rng(0))


def test_se3():
    rng = np.random.default_rng(0)
    A = make_T(axis_angle_to_matrix(rng.normal(size=(5, 3))), rng.normal(size=(5, 3)))
    B = make_T(axis_angle_to_matrix(rng.normal(size=(5, 3))), rng.normal(size=(5, 3)))
    assert np.allclose(compose(A, invert(A)), np.eye(4))
    p = rng.normal(size=(5, 7, 3))
    assert np.allclose(transform_points(compose(A, B), p), transform_points(A, transform_points(B, p)))
