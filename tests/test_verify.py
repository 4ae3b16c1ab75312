"""Pose verification against the whole depth image (patchvote.verify), on rendered frames of a demo part
standing before a table plane, with and without an occluder."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from patchvote.errors import ConfigError, PatchvoteError
from patchvote.geometry.camera import LM_K, LM_SIZE
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import make_T
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.objects import compute_model_info, demo_objects
from patchvote.synth.render import Renderer
from patchvote.verify import FrameContext, VerifyConfig, VerifyModel, verify

W, H = LM_SIZE
DISTANCE = 700.0


def _box(extents, colour) -> Mesh:
    tm = trimesh.creation.box(extents)
    return Mesh(np.array(tm.vertices), np.array(tm.faces, dtype=np.int64), np.array(tm.vertex_normals),
                np.tile(np.asarray(colour, float), (len(tm.vertices), 1)))


@pytest.fixture(scope="module")
def part():
    """The chamfered L-block (obj 3, D = 121 mm), its verification model, the renderer, and its true pose."""
    mesh = demo_objects()[3]
    D = compute_model_info(mesh).diameter
    model = VerifyModel.from_mesh(mesh, D, 3000, np.random.default_rng(0))
    renderer = Renderer({"part": mesh, "table": _box((1500, 1500, 10), (0.5, 0.4, 0.3)),
                         "occluder": _box((60, 300, 60), (0.2, 0.2, 0.9))})
    T = make_T(axis_angle_to_matrix(np.array([0.5, -0.7, 0.2])), [25.0, -15.0, DISTANCE])
    return mesh, D, model, renderer, T


def _frame(part, occluder: float | None = None, K=LM_K, size=(W, H), table: bool = True):
    """Rendering of the part at its true pose, the table 150 mm behind it and optionally an occluder box
    150 mm in front, its centre on the part's line of sight shifted sideways by ``occluder`` mm."""
    _, D, _, renderer, T = part
    instances = [("part", T)]
    if table:
        instances.append(("table", make_T(np.eye(3), [0.0, 0.0, DISTANCE + 150])))
    if occluder is not None:
        z = DISTANCE - 150
        instances.append(("occluder", make_T(np.eye(3), [T[0, 3] * z / DISTANCE + occluder, T[1, 3] * z / DISTANCE, z])))
    return renderer.render(K, *size, instances)


def _along_ray(T: np.ndarray, shift: float) -> np.ndarray:
    """T moved by ``shift`` mm along the viewing ray through its origin (> 0: away from the camera)."""
    out = T.copy()
    out[:3, 3] *= 1 + shift / np.linalg.norm(T[:3, 3])
    return out


def test_the_true_pose_scores_high_and_poses_off_the_surface_low(part):
    _, D, model, _, T = part
    depth = _frame(part).depth
    res = verify(model, np.stack([T, _along_ray(T, -0.2 * D), _along_ray(T, 0.2 * D)]), FrameContext(depth, LM_K))
    right, toward, behind = (res.score[i] for i in range(3))
    assert right > 0.9 and res.agree[0] > 0.9 and res.violation[0] < 0.05
    # in front of the surface: the model would hide the part the camera sees
    assert toward < 0.1 and res.violation[1] > 0.8
    # behind it: the part itself occludes the model, which agrees nowhere
    assert behind < 0.3 and res.agree[2] < 0.2 and res.occluded[2] > 0.7
    assert all(0 <= x <= 1 for term in (res.score, res.agree, res.violation, res.occluded, res.explained) for x in term)
    assert np.allclose(res.agree + res.violation + res.occluded, 1)
    assert res.colour is None


def test_an_occluded_right_pose_keeps_its_score(part):
    _, D, model, _, T = part
    clean = verify(model, T[None], FrameContext(_frame(part).depth, LM_K))
    occ = _frame(part, occluder=24)  # over about half of the part
    seen = ((occ.visible == 0).sum() / occ.masks[0].sum())
    assert 0.3 < seen < 0.7
    res = verify(model, T[None], FrameContext(occ.depth, LM_K))
    assert res.occluded[0] > 0.3
    assert abs(res.score[0] - clean.score[0]) < 0.05 and res.score[0] > 0.9
    # moved toward the camera it is still rejected, occluder or not
    assert verify(model, _along_ray(T, -0.2 * D)[None], FrameContext(occ.depth, LM_K)).score[0] < 0.1


def test_the_cells_a_pose_explains(part):
    _, D, model, _, T = part
    depth = _frame(part).depth
    aside = T.copy()
    aside[0, 3] += 2 * D
    res = verify(model, np.stack([T, _along_ray(T, 0.01 * D), aside]), FrameContext(depth, LM_K))
    # in view and unoccluded, the agreeing cells are the explained share of the visible ones
    assert len(res.agreeing[0]) == round(res.explained[0] * res.cells[0]) > 50
    assert len(np.unique(res.agreeing[0])) == len(res.agreeing[0])
    # a pose of the same instance a hair away explains nearly the same cells, a pose elsewhere none of them
    assert np.isin(res.agreeing[1], res.agreeing[0]).mean() > 0.9
    assert not np.isin(res.agreeing[2], res.agreeing[0]).any()


def test_a_pose_in_free_space_is_rejected(part):
    _, D, model, _, T = part
    # no depth where the pose is: nothing explains it
    no_table = _frame(part, table=False).depth
    aside = T.copy()
    aside[0, 3] += 2 * D
    res = verify(model, aside[None], FrameContext(no_table, LM_K))
    assert res.score[0] == 0 and res.explained[0] == 0 and res.cells[0] > 50
    # in front of the table, where the camera sees the table far behind: free space violated
    res = verify(model, aside[None], FrameContext(_frame(part).depth, LM_K))
    assert res.score[0] < 0.01 and res.violation[0] > 0.95
    # behind the camera, or outside the image: no cell at all
    away = T.copy()
    away[2, 3] = -DISTANCE
    off = T.copy()
    off[0, 3] += 5 * DISTANCE
    res = verify(model, np.stack([away, off]), FrameContext(no_table, LM_K))
    assert np.all(res.cells == 0) and np.all(res.score == 0)


def _perturbed(T: np.ndarray, rng: np.random.Generator, angle_deg: float, shift: float, n: int) -> np.ndarray:
    """n poses: T turned by ``angle_deg`` about random axes through its origin and shifted by ``shift`` mm in
    random directions."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    out = np.repeat(T[None], n, axis=0)
    out[:, :3, :3] = axis_angle_to_matrix(axes * np.radians(angle_deg)) @ T[:3, :3]
    out[:, :3, 3] += dirs * shift
    return out


def test_batched_equals_one_by_one(part):
    _, D, model, _, T = part
    depth = _frame(part, occluder=-40).depth
    rng = np.random.default_rng(3)
    Ts = np.concatenate([_perturbed(T, rng, a, s * D, 4) for a, s in ((2, 0.01), (20, 0.05), (60, 0.2))])
    batch = verify(model, Ts, FrameContext(depth, LM_K))
    for i, Ti in enumerate(Ts):
        one = verify(model, Ti[None], FrameContext(depth, LM_K))
        for name in ("score", "agree", "violation", "occluded", "explained", "cells"):
            assert getattr(one, name)[0] == pytest.approx(getattr(batch, name)[i], abs=1e-12), name
        assert np.array_equal(one.agreeing[0], batch.agreeing[i])
    assert len(np.unique(batch.score.round(6))) > 6  # the poses are told apart


def test_half_the_resolution_changes_the_scores_little(part):
    _, D, model, _, T = part
    rng = np.random.default_rng(4)
    Ts = np.concatenate([T[None], _perturbed(T, rng, 3, 0.02 * D, 3), _perturbed(T, rng, 30, 0.1 * D, 4)])
    K2 = LM_K.copy()
    K2[:2, :2] /= 2
    K2[:2, 2] = (LM_K[:2, 2] + 0.5) / 2 - 0.5  # pixel centres at integer coordinates
    full = verify(model, Ts, FrameContext(_frame(part, occluder=24).depth, LM_K))
    half = verify(model, Ts, FrameContext(_frame(part, occluder=24, K=K2, size=(W // 2, H // 2)).depth, K2))
    assert np.all(half.cells < full.cells / 3)  # a quarter of the cells
    # the right poses keep their scores; the wrong ones, between right and rejected, move a little
    assert np.abs(full.score[:4] - half.score[:4]).max() < 0.05
    assert np.abs(full.score[4:] - half.score[4:]).mean() < 0.1
    assert np.abs(full.occluded - half.occluded).max() < 0.1 and np.abs(full.violation - half.violation).max() < 0.1
    for res in (full, half):
        assert res.score[4:].max() < res.score[:4].min()


def test_rotated_poses_score_below_right_ones_on_noisy_depth(part):
    _, D, model, _, T = part
    r = _frame(part, occluder=-30)
    depth = apply_depth_noise(r.depth, r.normals, LM_K, DepthNoise(), np.random.default_rng(5))
    rng = np.random.default_rng(6)
    right = _perturbed(T, rng, 1.0, 0.01 * D, 10)
    wrong = np.concatenate([_perturbed(T, rng, a, 0.0, 5) for a in (30, 45, 60, 90)])
    res = verify(model, np.concatenate([right, wrong]), FrameContext(depth, LM_K))
    assert res.score[:10].min() > 0.8
    assert res.score[10:].max() < res.score[:10].min()


def test_the_colour_factor(part):
    mesh, D, model, _, T = part
    r = _frame(part)
    config = VerifyConfig(colour_tolerance=15)
    shaded = r.colors * (0.5 + 0.5 * np.abs(r.normals[..., 2:]))  # brightness varies, hue does not
    res = verify(model, T[None], FrameContext(r.depth, LM_K, (shaded * 255).astype(np.uint8)), config)
    plain = verify(model, T[None], FrameContext(r.depth, LM_K))
    assert res.colour[0] > 0.9 and res.score[0] == pytest.approx(plain.score[0] * res.colour[0])
    recoloured = np.where((r.visible == 0)[..., None], shaded[..., ::-1], shaded)  # the part's blue turned red
    res = verify(model, T[None], FrameContext(r.depth, LM_K, recoloured), config)
    assert res.colour[0] < 0.1 and res.score[0] < 0.1
    # off with no tolerance, and without model colours
    assert verify(model, T[None], FrameContext(r.depth, LM_K, shaded), VerifyConfig(colour_tolerance=0)).colour is None
    grey = VerifyModel(model.points, model.normals, D)
    assert verify(grey, T[None], FrameContext(r.depth, LM_K, shaded), config).colour is None


def test_a_pose_half_beyond_the_border_explains_half(part):
    """The same right pose in the image cut at the part's centre column: half the surface to show for it."""
    _, D, model, _, T = part
    r = _frame(part)
    full = verify(model, T[None], FrameContext(r.depth, LM_K))
    centre = int(round(LM_K[0, 0] * T[0, 3] / T[2, 3] + LM_K[0, 2]))
    cut = verify(model, T[None], FrameContext(np.ascontiguousarray(r.depth[:, :centre]), LM_K))
    assert full.explained[0] > 0.8 and full.agree[0] > 0.9
    assert cut.agree[0] > 0.9  # what is inside still agrees...
    assert 0.25 * full.explained[0] < cut.explained[0] < 0.75 * full.explained[0]  # ...but shows half of it


def test_bad_input_is_refused_clearly(part):
    _, D, model, _, T = part
    depth = _frame(part).depth
    with pytest.raises(PatchvoteError, match=r"T_m2c must be \(H, 4, 4\)"):
        verify(model, T, FrameContext(depth, LM_K))
    with pytest.raises(PatchvoteError, match="depth must be an"):
        verify(model, T[None], FrameContext(depth[None], LM_K))
    with pytest.raises(PatchvoteError, match="rgb must be"):
        verify(model, T[None], FrameContext(depth, LM_K, np.zeros((10, 10, 3))))
    with pytest.raises(PatchvoteError, match="frame: K"):
        verify(model, T[None], FrameContext(depth, np.eye(2)))
    with pytest.raises(PatchvoteError, match="points and normals"):
        VerifyModel(model.points, model.normals[:10], D)
    with pytest.raises(ConfigError, match="tolerance"):
        VerifyConfig(tolerance=0)
    with pytest.raises(ConfigError, match="cell_px"):
        VerifyConfig(cell_px=0)
    assert verify(model, np.zeros((0, 4, 4)), FrameContext(depth, LM_K)).score.shape == (0,)
