"""ICP: the closest-sample table, and poses recovered from perturbed starts, alone or in a batch."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from patchvote.geometry.mesh import load_mesh, sample_surface
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import make_T, transform_points
from patchvote import refine
from patchvote.refine import CELL, SCHEDULE, ModelCloud, refine_icp, scene_cloud


@pytest.fixture(scope="module")
def model(part_models):
    points, normals = sample_surface(load_mesh(part_models / "obj_000001.ply"), 3000, np.random.default_rng(0))
    v = load_mesh(part_models / "obj_000001.ply").vertices
    return ModelCloud(points, normals, float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1))))


@pytest.fixture(scope="module")
def view(model):
    """The camera-facing half of the part 600 mm in front of the camera, with 0.5 mm noise: the truth
    T_m2c and the segment (M, 3) mm."""
    truth = make_T(axis_angle_to_matrix(np.array([0.4, -0.3, 0.2])), np.array([20.0, -10.0, 600.0]))
    p = transform_points(truth, model.points)
    facing = np.einsum("ij,ij->i", model.normals @ truth[:3, :3].T, p) < 0
    rng = np.random.default_rng(1)
    return truth, scene_cloud(p[facing] + rng.normal(0, 0.5, (int(facing.sum()), 3)), model.diameter)


def _perturbed(truth: np.ndarray, n: int, degrees: float, mm: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes *= np.radians(degrees) / np.linalg.norm(axes, axis=1, keepdims=True)
    shift = rng.normal(size=(n, 3))
    shift *= mm / np.linalg.norm(shift, axis=1, keepdims=True)
    return truth @ make_T(axis_angle_to_matrix(axes), shift)


def test_the_table_gives_the_nearest_sample_to_within_a_cell(model):
    rng = np.random.default_rng(2)
    p = model.points[rng.choice(len(model.points), 2000)] + rng.uniform(-1, 1, (2000, 3)) * 0.08 * model.diameter
    exact, _ = cKDTree(model.points).query(p)
    looked_up = np.linalg.norm(p - model.points[model.closest(p)], axis=1)
    assert np.all(looked_up >= exact - 1e-9)
    assert np.all(looked_up <= exact + np.sqrt(3) * CELL * model.diameter + 1e-9)
    assert np.mean(looked_up - exact < 1e-9) > 0.5  # mostly the nearest one itself
    far = model.points.max(axis=0) + 5 * model.diameter  # outside the table: a sample beyond reach
    assert np.linalg.norm(far - model.points[model.closest(far[None])[0]]) > model.reach


def test_icp_recovers_poses_from_perturbed_starts(model, view):
    truth, scene = view
    starts = _perturbed(truth, 8, 8.0, 0.04 * model.diameter, seed=3)
    res = refine_icp(model, scene, starts)
    assert res.T_m2c.shape == (8, 4, 4) and res.fitness.shape == (8,)
    err = np.linalg.norm(transform_points(res.T_m2c, model.points) - transform_points(truth, model.points), axis=-1).mean(axis=1)
    assert np.all(err < 0.01 * model.diameter), err
    assert np.all(res.fitness > 0.95)


def test_each_pose_is_refined_as_if_alone(model, view):
    truth, scene = view
    starts = _perturbed(truth, 5, 20.0, 0.08 * model.diameter, seed=4)
    batch = refine_icp(model, scene, starts, schedule=(0.1,))
    for i, T in enumerate(starts):
        alone = refine_icp(model, scene, T[None], schedule=(0.1,))
        assert np.allclose(alone.T_m2c[0], batch.T_m2c[i], atol=1e-9) and alone.fitness[0] == batch.fitness[i]


def test_stopping_converged_poses_early_keeps_them_where_every_step_would(model, view, monkeypatch):
    truth, scene = view
    starts = _perturbed(truth, 8, 10.0, 0.05 * model.diameter, seed=6)
    early = refine_icp(model, scene, starts)
    monkeypatch.setattr(refine, "CONVERGED", 0.0)
    every = refine_icp(model, scene, starts)
    d = np.linalg.norm(transform_points(early.T_m2c, model.points) - transform_points(every.T_m2c, model.points), axis=-1)
    assert np.all(d.mean(axis=1) < 0.002 * model.diameter), d.mean(axis=1) / model.diameter
    assert np.allclose(early.fitness, every.fitness, atol=0.02)


def test_a_refined_pose_moves_with_the_object(model, view):
    """The segment moved by G (in the camera frame) and the start moved alike give the pose moved
    alike: to the table's resolution, since the model frame itself does not move."""
    truth, scene = view
    G = make_T(axis_angle_to_matrix(np.array([0.0, 0.3, 0.1])), np.array([-40.0, 25.0, 80.0]))
    start = _perturbed(truth, 1, 6.0, 0.03 * model.diameter, seed=5)
    here = refine_icp(model, scene, start).T_m2c[0]
    moved = refine_icp(model, transform_points(G, scene), G @ start).T_m2c[0]
    d = np.linalg.norm(transform_points(G @ here, model.points) - transform_points(moved, model.points), axis=1)
    assert d.mean() < 1e-6 * model.diameter


def test_a_pose_far_from_the_segment_finds_no_counterpart(model, view):
    truth, scene = view
    away = truth @ make_T(np.eye(3), np.array([0.0, 0.0, 3 * model.diameter]))
    res = refine_icp(model, scene, away[None])
    assert res.fitness[0] == 0.0 and np.allclose(res.T_m2c[0], away)


def test_a_schedule_beyond_the_table_is_refused(model, view):
    truth, scene = view
    with pytest.raises(ValueError, match="beyond the model table"):
        refine_icp(model, scene, truth[None], schedule=(2 * max(SCHEDULE),))


def test_within_a_distance_is_exact_where_the_table_decides(model):
    rng = np.random.default_rng(7)
    p = model.points[rng.choice(len(model.points), 4000)] + rng.normal(0, 0.04, (4000, 3)) * model.diameter
    p = np.concatenate([p, model.points.max(axis=0) + rng.uniform(0, 0.3, (500, 3)) * model.diameter])  # off the table
    exact, _ = cKDTree(model.points).query(p)
    for radius in (0.02, 0.05, 0.2):
        within = model.within(p.reshape(9, 500, 3), radius * model.diameter)
        assert within.shape == (9, 500)
        assert np.array_equal(within.reshape(-1), exact < radius * model.diameter)
