"""Pose errors and BOP scores against hand-computed answers, and `patchvote evaluate` end to end on a
tiny synthetic BOP dataset (two objects, two images, one image with several instances of an object and
one instance hidden behind another)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from patchvote import metrics, pose_error
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import ResultRow, write_results
from patchvote.cli import main
from patchvote.errors import BopFormatError, ConfigError
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import make_T
from patchvote.synth.render import Renderer
from tests.conftest import make_part

I3, O3 = np.eye(3), np.zeros(3)


def rot(axis, deg) -> np.ndarray:
    return axis_angle_to_matrix(np.radians(deg) * np.asarray(axis, dtype=float) / np.linalg.norm(axis))


def box_corners(sx=60.0, sy=40.0, sz=20.0) -> np.ndarray:
    return np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)])


def flips() -> tuple[np.ndarray, ...]:
    """The 180-degree turns about x, y and z: the discrete symmetries of a box, as T_m2m."""
    out = []
    for a in np.eye(3):
        T = np.eye(4)
        T[:3, :3] = rot(a, 180)
        out.append(T)
    return tuple(out)


# ------------------------------------------------------------------------------------------ ADD, ADD-S
def test_add_of_identity_is_zero_and_of_a_translation_is_its_length():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 30
    assert pose_error.add(I3, O3, I3, O3, pts) == 0.0
    assert pose_error.adi(I3, O3, I3, O3, pts) == 0.0
    t = np.array([3.0, -4.0, 12.0])
    assert pose_error.add(I3, t, I3, O3, pts) == pytest.approx(13.0, abs=1e-12)
    assert pose_error.add(rot([1, 2, 3], 40), [10, 20, 500] + t, rot([1, 2, 3], 40), [10, 20, 500], pts) == pytest.approx(13.0)


def test_add_of_a_rotation_of_a_ring_is_its_chord():
    # Points on a circle of radius 50 about z, and two on the z axis: a turn by theta about z moves the
    # ring's points by the chord 2 r sin(theta / 2) and the axis points not at all.
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([50 * np.cos(ang), 50 * np.sin(ang), np.zeros(12)], 1)
    pts = np.vstack([ring, [[0, 0, 30], [0, 0, -30]]])
    expected = 12 / 14 * 2 * 50 * np.sin(np.radians(30) / 2)
    assert pose_error.add(rot([0, 0, 1], 30), O3, I3, O3, pts) == pytest.approx(expected, rel=1e-12)


def test_adds_of_a_symmetric_flip_is_zero_while_add_is_large():
    pts = box_corners()
    R = rot([0, 0, 1], 180)  # corners map onto corners: (x, y, z) -> (-x, -y, z)
    assert pose_error.adi(R, [0, 0, 600], I3, [0, 0, 600], pts) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.add(R, [0, 0, 600], I3, [0, 0, 600], pts) == pytest.approx(2 * np.hypot(30, 20))
    assert pose_error.add_or_adi(R, O3, I3, O3, pts, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.add_or_adi(R, O3, I3, O3, pts, symmetric=False) == pytest.approx(2 * np.hypot(30, 20))


# ------------------------------------------------------------------------------------------ MSSD, MSPD
def test_symmetry_transforms_as_bop_toolkit():
    info = io.ModelInfo(80.0, -np.ones(3) * 40, np.ones(3) * 80, symmetries_discrete=flips()[:1])
    syms = info.symmetry_transforms()
    assert syms.shape == (2, 4, 4) and np.allclose(syms[0], np.eye(4))
    cyl = io.ModelInfo(80.0, -np.ones(3) * 40, np.ones(3) * 80,
                       symmetries_continuous=((np.array([0, 0, 2.0]), np.array([5.0, 0, 0])),))
    syms = cyl.symmetry_transforms(0.01)
    assert len(syms) == int(np.ceil(np.pi / 0.01)) == 315
    assert np.allclose(syms[0], np.eye(4))
    # Each step turns by 2 pi / 315 about the axis through the offset: the offset point stays put.
    assert np.allclose(syms[:, :3, :3] @ [5.0, 0, 0] + syms[:, :3, 3], [5.0, 0, 0])
    assert np.allclose(syms[1, :3, :3], rot([0, 0, 1], 360 / 315))
    both = io.ModelInfo(80.0, -np.ones(3) * 40, np.ones(3) * 80, symmetries_discrete=flips()[:1],
                        symmetries_continuous=cyl.symmetries_continuous)
    assert len(both.symmetry_transforms()) == 2 * 315


def test_mssd_of_a_symmetric_flip_is_zero():
    pts = box_corners()
    syms = np.stack([np.eye(4), *flips()])
    R_g, t_g = rot([1, 1, 0], 35), np.array([20.0, -10, 700])
    for flip in flips():
        R_e = R_g @ flip[:3, :3]
        assert pose_error.mssd(R_e, t_g, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-9)
        assert pose_error.mssd(R_e, t_g, R_g, t_g, pts, np.eye(4)[None]) > 20
    # Without a symmetry to explain it, MSSD is the largest displacement: here a pure translation.
    assert pose_error.mssd(R_g, t_g + [0, 0, 7], R_g, t_g, pts, syms) == pytest.approx(7.0)


def test_mssd_of_a_continuous_symmetry_is_below_the_discretisation_step():
    ang = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    r = 40.0
    pts = np.concatenate([np.stack([r * np.cos(ang), r * np.sin(ang), np.full(90, z)], 1) for z in (-30, 30)])
    info = io.ModelInfo(100.0, np.array([-r, -r, -30]), np.array([2 * r, 2 * r, 60]),
                        symmetries_continuous=((np.array([0, 0, 1.0]), np.zeros(3)),))
    syms = info.symmetry_transforms()
    R_e = rot([0, 0, 1], 123.4)
    e = pose_error.mssd(R_e, [0, 0, 600], I3, [0, 0, 600], pts, syms)
    assert e <= r * np.pi / 315 + 1e-9  # at most half a step's travel of the farthest point
    assert pose_error.mssd(R_e, [0, 0, 600], I3, [0, 0, 600], pts, np.eye(4)[None]) > 70


def test_mspd_of_an_in_plane_shift_is_the_shift():
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    flat = np.random.default_rng(1).uniform(-30, 30, (50, 3)) * [1, 1, 0]  # all at depth 500
    t = np.array([0, 0, 500.0])
    no_sym = np.eye(4)[None]
    assert pose_error.mspd(I3, t, I3, t, K, flat, no_sym) == 0.0
    assert pose_error.mspd(I3, t + [10, 0, 0], I3, t, K, flat, no_sym) == pytest.approx(200 * 10 / 500)
    assert pose_error.mspd(I3, t + [6, 8, 0], I3, t, K, flat, no_sym) == pytest.approx(200 * 10 / 500)
    # With depth, the nearest point moves the most: fx * dx / z_min.
    pts = box_corners()
    assert pose_error.mspd(I3, t + [10, 0, 0], I3, t, K, pts, no_sym) == pytest.approx(200 * 10 / 490)
    # A symmetric flip costs nothing with the symmetry, and projects elsewhere without it.
    flip = flips()[2]
    assert pose_error.mspd(flip[:3, :3], t, I3, t, K, pts, np.stack([np.eye(4), flip])) == pytest.approx(0.0, abs=1e-9)
    assert pose_error.mspd(flip[:3, :3], t, I3, t, K, pts, no_sym) > 10


# --------------------------------------------------------------------------------------------------- VSD
def test_vsd_by_hand_on_distance_images():
    # Ground truth visible at 4 pixels, the estimate covers 3 of them (one 20 mm off) and 1 more.
    test = np.array([[100.0, 100, 100, 100, 0, 300]])
    gt = np.array([[100.0, 100, 100, 100, 0, 0]])
    est = np.array([[100.0, 100, 120, 0, 100, 0]])
    # visib_gt = px 0-3; visib_est = px 0, 1, 2 (in visib_gt and covered) + px 4 (no scene depth).
    # union 5, intersection 3 (dists 0, 0, 20), complement 2.
    e = pose_error.vsd_from_distances(test, gt, est, delta=15, taus=(0.1, 0.3), diameter=100)
    assert e == pytest.approx([(1 + 2) / 5, (0 + 2) / 5])
    # An estimate more than delta behind the scene is not visible (except under the GT's visible mask).
    behind = np.array([[0.0, 0, 0, 0, 0, 330]])
    assert pose_error.vsd_from_distances(test, gt, behind, 15, (0.1,), 100) == pytest.approx([1.0])
    assert pose_error.vsd_from_distances(test, np.zeros_like(gt), np.zeros_like(gt), 15, (0.1,), 100) == [1.0]


def test_depth_to_distance():
    K = np.array([[100.0, 0, 1], [0, 100.0, 0], [0, 0, 1]])
    depth = np.array([[500.0, 0, 200]])
    d = pose_error.depth_to_distance(depth, K)
    assert d[0, 0] == pytest.approx(500 * np.sqrt(1 + 0.01 ** 2))
    assert d[0, 1] == 0 and d[0, 2] == pytest.approx(200 * np.sqrt(1 + 0.01 ** 2))


def test_vsd_of_the_ground_truth_is_zero_and_of_a_pose_50mm_behind_is_one(tmp_path):
    mesh = io.load_model(_write_box(tmp_path / "box.ply", (50, 30, 16)))
    renderer = Renderer({1: mesh})
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    R, t = rot([1, 0.5, 0], 30), np.array([5.0, -3, 450])
    scene = renderer.render(K, 160, 120, [(1, make_T(R, t))]).depth
    d = float(np.linalg.norm([50, 30, 16]))  # 60.4 mm: 0.5 d < 50 mm, so every tau fails
    assert np.all(pose_error.vsd(R, t, R, t, scene, K, renderer, 1, d) == 0.0)
    e = pose_error.vsd(R, t + [0, 0, 50], R, t, scene, K, renderer, 1, d)
    assert e.shape == (10,) and np.all(e == 1.0)
    # 5 mm behind: within every tolerance but the smallest (0.05 d = 3 mm) on the overlap; the smaller
    # silhouette leaves a complement.
    e = pose_error.vsd(R, t + [0, 0, 5], R, t, scene, K, renderer, 1, d)
    assert 0 < e[-1] < 0.2 and e[0] > 0.9


# ----------------------------------------------------------------------------------- matching, F1, AUC
def test_greedy_matching_and_f1_on_a_duplicate():
    # 2 GT (A, B), 3 estimates: a duplicate of A with the highest score but a worse error, the better
    # estimate of A, and B. Greedy by score: dup -> A, better-A finds A taken and B too far -> FP,
    # B -> B. TP 2, FP 1, FN 0.
    errors = np.array([[0.03, 0.9], [0.01, 0.8], [0.7, 0.02]])
    scores = np.array([0.95, 0.9, 0.5])
    m = metrics.match_greedy(errors, scores, 0.1)
    assert m.tolist() == [0, -1, 1]
    tp, fp = int((m >= 0).sum()), int((m < 0).sum())
    f = metrics.precision_recall_f1(tp, fp, 2 - tp)
    assert f == pytest.approx({"precision": 2 / 3, "recall": 1.0, "f1": 0.8})
    # By score, not by error: swapping the scores lets the better estimate of A win, the duplicate loses.
    assert metrics.match_greedy(errors, scores[[1, 0, 2]], 0.1).tolist() == [-1, 0, 1]
    # An invalid GT is never matched; the threshold is strict.
    assert metrics.match_greedy(errors, scores, 0.1, np.array([False, True])).tolist() == [-1, -1, 1]
    assert metrics.match_greedy(errors, scores, 0.02).tolist() == [-1, 0, -1]
    assert metrics.precision_recall_f1(0, 0, 3) == {"precision": 0.0, "recall": 0.0, "f1": 0.0}


def test_score_separation_by_hand():
    # Right 0.9, 0.8, 0.5 against wrong 0.8, 0.1: of the 6 pairs the right one scores higher in 4, ties once.
    score, right = np.array([0.9, 0.8, 0.8, 0.5, 0.1]), np.array([1, 1, 0, 1, 0], dtype=bool)
    assert metrics.auroc(score, right) == pytest.approx(4.5 / 6)
    assert metrics.auroc(-score, right) == pytest.approx(1.5 / 6) and np.isnan(metrics.auroc(score, np.ones(5, bool)))
    # Precision over the estimates scoring at least the threshold; the tie at 0.8 is never split.
    assert metrics.precision_threshold(score, right, 0.95) == (0.9, pytest.approx(1 / 3))
    assert metrics.precision_threshold(score, right, 0.7) == (0.5, 1.0)
    assert metrics.precision_threshold(score, right, 0.6) == (0.1, 1.0)
    assert metrics.precision_threshold(score, ~right | True, 0.5)[0] == 0.1
    assert metrics.precision_threshold(score[[2, 4]], right[[2, 4]], 0.5) == (float("inf"), 0.0)
    assert metrics.precision_threshold(np.zeros(0), np.zeros(0, bool)) == (float("inf"), 0.0)
    assert metrics.score_separation(score, right) == {"right": 3, "wrong": 2, "auroc": pytest.approx(0.75),
                                                      "precision": 0.95, "threshold": 0.9, "recall": pytest.approx(1 / 3)}
    assert metrics.score_separation(score[:2], right[:2])["auroc"] is None


def test_auc_is_the_area_under_the_accuracy_curve():
    assert metrics.auc(np.array([0.0, 0.05, np.inf, 0.2]), 0.1) == pytest.approx((1 + 0.5 + 0 + 0) / 4)
    # Against a fine numerical integration of accuracy(t) = fraction of errors below t.
    e = np.random.default_rng(2).uniform(0, 0.15, 40)
    ts = np.linspace(0, 0.1, 100001)
    numeric = np.trapezoid([(e < t).mean() for t in ts[::100]], ts[::100]) / 0.1
    assert metrics.auc(e, 0.1) == pytest.approx(numeric, abs=2e-3)


def test_settings_are_bop19():
    s = metrics.EvalSettings()
    assert s.vsd_taus == s.vsd_ths == s.mssd_ths and len(s.vsd_taus) == 10
    assert s.vsd_taus[0] == pytest.approx(0.05) and s.vsd_taus[-1] == pytest.approx(0.5)
    assert s.mspd_ths == tuple(float(x) for x in range(5, 51, 5))
    assert (s.vsd_delta, s.visib_gt_min, s.max_sym_disc_step, s.add_th) == (15.0, 0.1, 0.01, 0.1)


# ---------------------------------------------------------------------------- a tiny synthetic dataset
def _write_box(path: Path, extents) -> Path:
    trimesh.creation.box(extents=extents).export(path)
    return path


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    v, u = np.nonzero(mask)
    return (int(u.min()), int(v.min()), int(u.max() - u.min() + 1), int(v.max() - v.min() + 1)) if len(u) else (-1, -1, -1, -1)


# Image 0: a non-symmetric part (1) and a box (2). Image 1: the part, two boxes, and a third box hidden
# right behind the first one (visib_fract 0: it neither counts nor penalises).
SCENE = {
    0: [(1, rot([1, 0, 0], 20), [-40.0, 0, 500]), (2, rot([0, 1, 1], 40), [40.0, 10, 520])],
    1: [(1, rot([0, 1, 0], -30), [0.0, -38, 520]), (2, rot([1, 0, 0], 10), [-35.0, 20, 480]),
        (2, rot([0, 0, 1], 70), [40.0, 25, 500]), (2, rot([1, 0, 0], 10), [-49.0, 28, 700])],
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny")
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    w, h = 160, 120
    io.save_camera(root / "camera.json", io.Camera(K, w, h, 0.1))
    paths = {1: root / "part.ply", 2: _write_box(root / "b.ply", (50, 30, 16))}
    make_part().export(paths[1])
    meshes = {o: io.load_model(p) for o, p in paths.items()}
    infos = {}
    for o, m in meshes.items():
        v = m.vertices
        diameter = float(np.linalg.norm(v[:, None] - v[None], axis=-1).max())
        infos[o] = io.ModelInfo(diameter, v.min(0), v.max(0) - v.min(0), symmetries_discrete=flips() if o == 2 else ())
    for folder in ("models", "models_eval"):
        io.save_models_info(root / folder / "models_info.json", infos)
        for o, p in paths.items():
            (root / folder / f"obj_{o:06d}.ply").write_bytes(p.read_bytes())
    renderer = Renderer(meshes)
    scene = root / "test" / "000001"
    cams, gts, gt_infos, targets = {}, {}, {}, []
    for im_id, insts in SCENE.items():
        r = renderer.render(K, w, h, [(o, make_T(R, t)) for o, R, t in insts])
        io.save_depth(scene / "depth" / f"{im_id:06d}.png", r.depth, 0.1)
        cams[im_id] = io.SceneCamera(K, 0.1)
        gts[im_id] = [io.GtPose(o, R, np.array(t)) for o, R, t in insts]
        gt_infos[im_id] = []
        for i, mask in enumerate(r.masks):
            visib = r.visible == i
            gt_infos[im_id].append(io.GtInfo(_bbox(mask), _bbox(visib), int(mask.sum()), int(mask.sum()),
                                             int(visib.sum()), float(visib.sum() / max(mask.sum(), 1))))
        for o in sorted({o for o, _, _ in insts}):
            n = sum(g.obj_id == o and i.visib_fract >= 0.1 for g, i in zip(gts[im_id], gt_infos[im_id]))
            targets.append({"scene_id": 1, "im_id": im_id, "obj_id": o, "inst_count": n})
    io.save_scene_camera(scene / "scene_camera.json", cams)
    io.save_scene_gt(scene / "scene_gt.json", gts)
    io.save_scene_gt_info(scene / "scene_gt_info.json", gt_infos)
    io.save_test_targets(root / "test_targets_bop19.json", targets)
    assert gt_infos[1][3].visib_fract == 0.0 and all(i.visib_fract > 0.5 for i in gt_infos[1][:3])
    return root


def gt_rows(offsets: dict[tuple[int, int], list[float]] | None = None) -> list[ResultRow]:
    """The ground truth as estimates (the hidden box last by score); ``offsets`` moves chosen ones."""
    rows = []
    for im_id, insts in SCENE.items():
        for gt_id, (o, R, t) in enumerate(insts):
            shift = np.array((offsets or {}).get((im_id, gt_id), [0, 0, 0]), dtype=float)
            rows.append(ResultRow(1, im_id, o, 1.0 - 0.1 * gt_id, R, np.array(t) + shift, 0.25 + im_id))
    return rows


def test_evaluate_ground_truth_scores_one(tiny):
    res = metrics.evaluate(BopDataset(tiny), gt_rows(), progress=False)
    assert res["models"] == "models_eval" and res["targets"] == "test_targets_bop19.json"
    assert res["counts"]["gt_valid"] == 5 and res["multi_instance"]
    assert res["objects"]["2"]["add"]["error"] == "ADD-S" and res["objects"]["1"]["add"]["error"] == "ADD"
    for block in list(res["objects"].values()) + [res["mean"], res["all"]]:
        assert block["add"]["accuracy"] == 1.0 and block["add"]["auc"] == pytest.approx(1.0)
        assert block["f1"]["f1"] == 1.0
        assert block["bop"]["ar"] == 1.0
        assert block["bop"]["ar_vsd"] == block["bop"]["ar_mssd"] == block["bop"]["ar_mspd"] == 1.0
    assert res["all"]["f1"]["ignored"] == 1  # the hidden box's estimate matched its invisible GT
    assert res["time_per_image_s"] == pytest.approx(0.75)
    json.dumps(res)


def test_evaluate_garbage_scores_zero(tiny):
    res = metrics.evaluate(BopDataset(tiny), gt_rows({(i, g): [300, 0, 0] for i in SCENE for g in range(4)}), progress=False)
    for block in list(res["objects"].values()) + [res["all"]]:
        assert block["add"]["accuracy"] == 0.0 and block["add"]["auc"] == 0.0
        assert block["bop"]["ar"] == 0.0
        assert block["f1"]["tp"] == 0
    assert res["all"]["f1"]["fp"] == 6 and res["all"]["f1"]["fn"] == 5


def test_evaluate_one_miss_and_the_top_n_rule(tiny):
    # The part in image 0 is 300 mm off: the part scores 1/2, the boxes 1, all instances 4/5.
    res = metrics.evaluate(BopDataset(tiny), gt_rows({(0, 0): [300, 0, 0]}), progress=False)
    assert res["objects"]["1"]["bop"]["ar"] == 0.5 and res["objects"]["1"]["add"]["accuracy"] == 0.5
    assert res["objects"]["2"]["bop"]["ar"] == 1.0
    assert res["all"]["bop"]["ar"] == pytest.approx(0.8) and res["mean"]["bop"]["ar"] == pytest.approx(0.75)
    f1 = dict(res["all"]["f1"])
    p_ci, r_ci = f1.pop("precision_ci95"), f1.pop("recall_ci95")
    assert f1 == pytest.approx({"tp": 4, "fp": 1, "fn": 1, "ignored": 1, "precision": 0.8, "recall": 0.8, "f1": 0.8})
    assert p_ci == r_ci == pytest.approx(metrics.wilson_interval(4, 5))
    # The scores: the wrong part (1.0) outscores three right estimates and ties with one; the hidden
    # box's estimate (matched to an ignored ground truth) is left out.
    sep = res["all"]["score"]
    assert sorted(map(tuple, sep.pop("scored"))) == [(0.8, 1), (0.9, 1), (0.9, 1), (1.0, 0), (1.0, 1)]
    assert sep == {"right": 4, "wrong": 1, "auroc": pytest.approx(0.5 / 4), "precision": 0.95, "threshold": None, "recall": 0.0}
    assert res["objects"]["2"]["score"]["auroc"] is None and "scored" not in res["objects"]["2"]["score"]
    # Image 1 has inst_count 2 for the boxes: only the 2 best-scored estimates count. A wrong estimate
    # scored above both pushes one correct estimate out of the top 2.
    rows = gt_rows() + [ResultRow(1, 1, 2, 5.0, I3, np.array([0.0, 0, 900]), 1.25)]
    res = metrics.evaluate(BopDataset(tiny), rows, metrics=("bop",), progress=False)
    assert res["objects"]["2"]["bop"]["ar"] == pytest.approx(2 / 3)
    assert "add" not in res["objects"]["2"] and res["counts"]["estimates_top_n"] == 5


def test_evaluate_rejects_bad_rows(tiny):
    ds = BopDataset(tiny)
    bad = gt_rows() + [ResultRow(1, 0, 99, 0.5, I3, np.array([0, 0, 500.0]), 0.25)]
    with pytest.raises(BopFormatError, match=r"row 7.*object 99 is not in the dataset"):
        metrics.evaluate(ds, bad, progress=False)
    with pytest.raises(BopFormatError, match=r"image 42 is not in scene 1"):
        metrics.evaluate(ds, [ResultRow(1, 42, 1, 0.5, I3, np.zeros(3))], progress=False)
    with pytest.raises(BopFormatError, match=r"scene 7 is not in split 'test'"):
        metrics.evaluate(ds, [ResultRow(7, 0, 1, 0.5, I3, np.zeros(3))], progress=False)
    with pytest.raises(ConfigError, match="metrics"):
        metrics.evaluate(ds, gt_rows(), metrics=("adds",), progress=False)


def test_cli_evaluate_writes_json_and_prints_table(tiny, tmp_path, capsys):
    csv = tmp_path / "gt_tiny-test.csv"
    write_results(csv, gt_rows({(0, 0): [300, 0, 0]}))
    assert main(["evaluate", "--dataset", str(tiny), "--results", str(csv)]) == 0
    out = capsys.readouterr().out
    for word in ("ADD(-S)@0.1d", "AUC", "F1", "AR_VSD", "AR_MSSD", "AR_MSPD", "mean", "all"):
        assert word in out
    assert "80.0" in out  # the pooled AR, in percent
    res = json.loads((tmp_path / "gt_tiny-test_eval.json").read_text())
    assert res["all"]["bop"]["ar"] == pytest.approx(0.8)
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    out_json = tmp_path / "sub" / "e.json"
    assert main(["evaluate", "--dataset", str(tiny), "--results", str(csv), "--metrics", "add", "--out", str(out_json)]) == 0
    res = json.loads(out_json.read_text())
    assert res["metrics"] == ["add"] and "bop" not in res["all"]


def test_cli_evaluate_bad_results_give_a_clear_error(tiny, tmp_path, capsys):
    csv = tmp_path / "bad_tiny-test.csv"
    write_results(csv, gt_rows() + [ResultRow(1, 0, 99, 0.5, I3, np.array([0, 0, 500.0]), 0.25)])
    assert main(["evaluate", "--dataset", str(tiny), "--results", str(csv)]) == 2
    err = capsys.readouterr().err
    assert "bad_tiny-test.csv" in err and "row 7" in err and "object 99" in err
    assert not (tmp_path / "bad_tiny-test_eval.json").exists()
    assert main(["evaluate", "--dataset", str(tiny), "--results", str(csv), "--metrics", "add,foo"]) == 2
    assert "foo" in capsys.readouterr().err


# ------------------------------------------------------------------------------------- real LM-O data
def test_real_lmo_symmetric_object_flipped_by_its_symmetry(lmo_dir):
    ds = BopDataset(lmo_dir, models_dir="models_eval")
    gt = next(i for i in ds.frame(2, 3, load_rgb=False, load_masks=False).instances if i.obj_id == 10)  # eggbox
    info, pts = ds.models_info[10], ds.model(10).vertices
    T_e = gt.T_m2c @ info.symmetries_discrete[0]
    R_e, t_e, R_g, t_g = T_e[:3, :3], T_e[:3, 3], gt.T_m2c[:3, :3], gt.T_m2c[:3, 3]
    syms = info.symmetry_transforms()
    assert pose_error.add(R_g, t_g, R_g, t_g, pts) == 0.0
    assert pose_error.add(R_e, t_e, R_g, t_g, pts) > 0.5 * info.diameter
    assert pose_error.adi(R_e, t_e, R_g, t_g, pts) < 0.02 * info.diameter  # the symmetry is nearly exact
    assert pose_error.mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-6)
    assert pose_error.mspd(R_e, t_e, R_g, t_g, ds.camera.K, pts, syms) == pytest.approx(0.0, abs=1e-6)


def test_evaluate_thresholds_relative_to_diameter_and_image_width(tiny):
    ds = BopDataset(tiny)
    d1 = ds.models_info[1].diameter
    # The part in image 0 moved 0.12 d along z: MSSD = 0.12 d exactly, so it fails at 0.05 and 0.10 only.
    res = metrics.evaluate(ds, gt_rows({(0, 0): [0, 0, 0.12 * d1]}), metrics=("bop",), progress=False)
    assert res["objects"]["1"]["bop"]["recall_mssd"] == [0.5, 0.5] + [1.0] * 8
    # 6 mm sideways: MSPD (160 px wide image) is scaled by 640 / 160 before the 5..50 px thresholds.
    o, R, t = SCENE[0][0]
    e = pose_error.mspd(R, np.array(t) + [6, 0, 0], R, np.array(t), ds.camera.K, ds.model(1).vertices, np.eye(4)[None]) * 4
    assert 5 < e < 50
    res = metrics.evaluate(ds, gt_rows({(0, 0): [6, 0, 0]}), metrics=("bop",), progress=False)
    assert res["objects"]["1"]["bop"]["recall_mspd"] == [0.5 + 0.5 * (e < th) for th in range(5, 51, 5)]


def test_evaluate_ignores_row_order_and_derives_missing_targets(tiny, tmp_path):
    rows = gt_rows({(0, 0): [0, 0, 9], (1, 2): [4, 0, 0]})
    ref = metrics.evaluate(BopDataset(tiny), rows, progress=False)
    shuffled = [rows[i] for i in np.random.default_rng(3).permutation(len(rows))]
    assert metrics.evaluate(BopDataset(tiny), shuffled, progress=False)["objects"] == ref["objects"]
    copy = tmp_path / "no_targets"
    shutil.copytree(tiny, copy)
    (copy / "test_targets_bop19.json").unlink()
    res = metrics.evaluate(BopDataset(copy), rows, progress=False)
    assert res["targets"].startswith("derived") and res["objects"] == ref["objects"]


def test_evaluate_needs_depth_for_vsd_only(tiny, tmp_path):
    copy = tmp_path / "no_depth"
    shutil.copytree(tiny, copy)
    shutil.rmtree(copy / "test" / "000001" / "depth")
    with pytest.raises(BopFormatError, match="depth image needed for VSD"):
        metrics.evaluate(BopDataset(copy), gt_rows(), progress=False)
    res = metrics.evaluate(BopDataset(copy), gt_rows(), metrics=("add", "f1"), progress=False)
    assert res["all"]["add"]["accuracy"] == 1.0 and "bop" not in res["all"]


def test_wilson_interval_against_known_values():
    # Wilson's 95 % score interval: 8 of 10 -> [0.490, 0.943]; 0 of 20 -> [0, 0.161]; 20 of 20 -> [0.839, 1]
    assert metrics.wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert metrics.wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert metrics.wilson_interval(20, 20) == pytest.approx((0.8389, 1.0), abs=1e-4)
    assert metrics.wilson_interval(3, 0) is None


def test_mcnemar_against_known_values():
    # exact two-sided: 9 discordant against 1 -> 2 * 11 / 2^10 = 0.0215; 2 against 2 -> 1; none -> 1
    a = [1] * 9 + [0] + [1] * 5 + [0] * 3
    b = [0] * 9 + [1] + [1] * 5 + [0] * 3
    assert metrics.mcnemar(a, b) == {"only_a": 9, "only_b": 1, "p": pytest.approx(22 / 1024)}
    assert metrics.mcnemar(b, a)["p"] == pytest.approx(22 / 1024)  # symmetric
    assert metrics.mcnemar([1, 0, 1, 0], [0, 1, 0, 1]) == {"only_a": 2, "only_b": 2, "p": 1.0}
    assert metrics.mcnemar([1, 1], [1, 1]) == {"only_a": 0, "only_b": 0, "p": 1.0}
    with pytest.raises(ValueError, match="3 against 2 ground truths"):
        metrics.mcnemar([1, 0, 1], [1, 0])
