"""2D detection / segmentation scores (patchvote.segment.evaluation, `patchvote segment evaluate`):
hand-made boxes with APs worked out by hand, a hand-made BOP dataset through the CLI, the rendered
ground-truth masks against the renderer and the synthetic frames' own masks, and bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.cli import main
from patchvote.segment import evaluation as ev
from patchvote.segment.coco import Segmentation, mask_bbox, write_segmentations
from patchvote.synth.render import Renderer

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "lmo-real-rgb"
LMO_MODELS = REAL.parent / "lmo" / "models"


def test_box_iou():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [20, 20, 5, 5], [5, 0, 10, 10], [0, 0, 10, 5], [3, 3, 0, 0]])
    # identical; disjoint; 50 of 150 px; 50 of 100 px; an empty box overlaps nothing
    np.testing.assert_allclose(ev.box_iou(a, b), [[1.0, 0.0, 1 / 3, 0.5, 0.0]])
    assert ev.box_iou(np.zeros((0, 4)), b).shape == (0, 5)


def _pooled(images, threshold=0.5):
    """Match each image's (scores, det boxes, gt boxes, positive) and pool the kept detections."""
    scores, true, n_pos = [], [], 0
    for s, d, g, pos in images:
        outcome, _ = ev.match(np.array(s), ev.box_iou(d, g), np.array(pos), threshold)
        scores += [x for x, o in zip(s, outcome) if o != ev.IGNORED]
        true += [o == ev.TRUE for o in outcome if o != ev.IGNORED]
        n_pos += sum(pos)
    return np.array(scores), np.array(true, bool), n_pos


def test_ap_of_hand_made_boxes():
    # 2 positives in 2 images, 3 detections: 0.9 on the first (TP), 0.8 beside it (FP), 0.7 on the second (TP).
    # By score: TP, FP, TP -> recall 0.5, 0.5, 1; precision 1, 1/2, 2/3, made non-increasing: 1, 2/3, 2/3.
    # At the 51 recall points 0..0.50 the precision is 1, at the 50 points 0.51..1 it is 2/3:
    # AP50 = (51 + 50 * 2/3) / 101 = 253/303.
    gt = np.array([[10, 10, 20, 20]])
    images = [([0.9, 0.8], np.array([[10, 10, 20, 20], [50, 50, 20, 20]]), gt, [True]),
              ([0.7], np.array([[11, 10, 20, 20]]), gt, [True])]
    assert ev.average_precision(*_pooled(images)) == pytest.approx(253 / 303, abs=1e-12)
    # Ranked TP, TP, FP instead, every recall point has precision 1.
    images[0] = ([0.9, 0.6], images[0][1], gt, [True])
    assert ev.average_precision(*_pooled(images)) == pytest.approx(1.0)
    # Half the positives never found: recall stops at 0.5, the 50 points beyond count 0.
    assert ev.average_precision(np.array([0.9]), np.array([True]), 2) == pytest.approx(51 / 101)
    assert ev.average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert np.isnan(ev.average_precision(np.zeros(0), np.zeros(0, bool), 0))


def test_iou_thresholds_and_duplicates():
    gt = np.array([[0, 0, 10, 10]])
    det = np.array([[0, 0, 10, 6.2]])  # IoU 0.62: a true positive at 0.50, 0.55 and 0.60 only
    aps = [ev.average_precision(*_pooled([([0.9], det, gt, [True])], t)) for t in ev.IOU_THRESHOLDS]
    assert aps == [1.0, 1.0, 1.0] + [0.0] * 7 and np.mean(aps) == pytest.approx(0.3)
    # A second detection of a matched ground truth is a false positive, whatever its IoU.
    outcome, matched = ev.match(np.array([0.8, 0.9]), ev.box_iou(np.vstack([gt, gt]), gt), np.array([True]), 0.5)
    assert outcome.tolist() == [ev.FALSE, ev.TRUE] and matched.tolist() == [-1, 0]


def test_ignore_regions():
    # A positive and a barely visible ground truth (an ignore region) side by side.
    gts = np.array([[0, 0, 10, 10], [30, 0, 10, 10]])
    pos = np.array([True, False])
    dets = np.array([[30, 0, 10, 10], [0, 0, 10, 10], [31, 0, 10, 10]])
    outcome, matched = ev.match(np.array([0.9, 0.8, 0.7]), ev.box_iou(dets, gts), pos, 0.5)
    # The detection on the ignore region is left out; a second one there is a false positive.
    assert outcome.tolist() == [ev.IGNORED, ev.TRUE, ev.FALSE] and matched.tolist() == [1, 0, -1]
    # Left out, it costs nothing: TP then FP -> AP 1 (were it a false positive ranked first, AP 1/2).
    assert ev.average_precision(*_pooled([([0.9, 0.8, 0.7], dets, gts, pos)])) == pytest.approx(1.0)
    # A detection overlapping both takes the positive, even where it overlaps the ignore region more.
    both = np.array([[0, 0, 10, 10], [2, 0, 10, 10]])
    outcome, matched = ev.match(np.array([0.9]), ev.box_iou(np.array([[2, 0, 10, 10]]), both),
                                np.array([True, False]), 0.5)
    assert outcome.tolist() == [ev.TRUE] and matched.tolist() == [0]


def test_threshold_curve_and_default():
    # By score: TP 0.9, TP 0.8, FP 0.7, TP 0.7, FP 0.4; 4 positives.
    curve = ev.threshold_curve(np.array([0.9, 0.7, 0.8, 0.4, 0.7]), np.array([1, 0, 1, 0, 1], bool), 4)
    assert curve["threshold"] == [0.9, 0.8, 0.7, 0.4]
    np.testing.assert_allclose(curve["precision"], [1, 1, 3 / 4, 3 / 5])
    np.testing.assert_allclose(curve["recall"], [1 / 4, 2 / 4, 3 / 4, 3 / 4])
    assert ev.default_threshold(curve, 0.9) == {"threshold": 0.8, "precision": 1.0, "recall": 0.5}
    assert ev.default_threshold(curve, 0.7)["threshold"] == 0.7
    assert ev.default_threshold(curve, 1.01) is None


# ------------------------------------------------------------------------ a hand-made BOP dataset
W, H = 80, 60
K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, 0.0, 600.0)
    return T


@pytest.fixture(scope="module")
def hand_made(part_models, tmp_path_factory):
    """Three images of the part (object 1) at 0.6 m: images 0 and 1 with a positive, image 2 with a
    ground truth 5 % visible (an ignore region); boxes the rendered silhouettes' tight boxes.
    Returns: dataset root, the silhouettes (image -> (H, W) bool)."""
    root = tmp_path_factory.mktemp("handmade")
    io.save_camera(root / "camera.json", io.Camera(K, W, H))
    scene = root / "test" / "000001"
    mesh = io.load_model(part_models / "obj_000001.ply")
    sil = {im: Renderer({1: mesh}).silhouette(1, _pose(x), K, W, H) for im, x in ((0, 0.0), (1, -40.0), (2, 40.0))}
    io.save_scene_camera(scene / "scene_camera.json", {im: io.SceneCamera(K) for im in sil})
    io.save_scene_gt(scene / "scene_gt.json", {im: [io.GtPose(1, np.eye(3), _pose(x)[:3, 3])]
                                               for im, x in ((0, 0.0), (1, -40.0), (2, 40.0))})
    box = {im: tuple(int(v) for v in np.subtract(mask_bbox(m), [0, 0, 1, 1])) for im, m in sil.items()}  # BOP's w = x_max - x_min
    io.save_scene_gt_info(scene / "scene_gt_info.json", {
        im: [io.GtInfo(box[im], box[im], int(m.sum()), int(m.sum()), int(m.sum()), 0.05 if im == 2 else 0.9)]
        for im, m in sil.items()})
    (root / "models").symlink_to(part_models, target_is_directory=True)
    return root, sil


def _detections(sil: dict, fp_score: float) -> list[Segmentation]:
    corner = np.zeros((H, W), bool)
    corner[:8, :8] = True
    return [Segmentation.from_mask(1, 0, 1, 0.9, sil[0]),       # right
            Segmentation.from_mask(1, 1, 1, fp_score, corner),  # wrong, on nothing
            Segmentation.from_mask(1, 1, 1, 0.6, sil[1]),       # right
            Segmentation.from_mask(1, 2, 1, 0.8, sil[2])]       # on the ignore region


def test_cli_on_a_hand_made_dataset(hand_made, tmp_path, capsys):
    root, sil = hand_made
    dets = tmp_path / "dets.json"
    write_segmentations(dets, _detections(sil, 0.95))
    out, plot = tmp_path / "report.json", tmp_path / "pr.png"
    assert main(["segment", "evaluate", "--dataset", str(root), "--detections", str(dets),
                 "--out", str(out), "--plot", str(plot)]) == 0
    printed = capsys.readouterr().out
    report = json.loads(out.read_text())
    row = report["objects"]["1"]
    # Kept by score: FP 0.95, TP 0.9, TP 0.6 (the 0.8 on the ignore region left out): precision 0, 1/2, 2/3
    # at recall 0, 1/2, 1, non-increasing 2/3 everywhere -> AP 2/3 at every IoU (the right boxes are exact).
    assert row["n_gt"] == 2 and row["n_det"] == 4
    assert row["ap50"] == pytest.approx(2 / 3) and row["ap"] == pytest.approx(2 / 3)
    # Image 0's best detection is right, image 1's (the 0.95 in the corner) is not; image 2 has no positive.
    assert row["top1_recall"] == 0.5
    # The right masks are the silhouettes the ground truth renders to.
    assert row["mask_iou"] == pytest.approx(1.0) and row["n_matched"] == 2
    assert report["default_threshold"] is None and "none: no threshold reaches" in printed
    assert "1  " in printed and "0.667" in printed and "mean" in printed
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_top1_and_default_threshold(hand_made):
    root, sil = hand_made
    report = ev.evaluate_segmentations(BopDataset(root), _detections(sil, 0.5))
    # Kept by score: TP 0.9, TP 0.6, FP 0.5 -> AP 1; the best detection is right in both images; at 0.6
    # precision 1 and recall 1, at 0.5 precision 2/3.
    row = report["objects"][1]
    assert row["ap50"] == pytest.approx(1.0) and row["top1_recall"] == 1.0
    assert report["default_threshold"] == {"threshold": 0.6, "precision": 1.0, "recall": 1.0}
    assert report["mean"]["ap50"] == pytest.approx(1.0) and report["mean"]["n_det"] == 4


def test_objects_score_those_alone(hand_made, tmp_path, capsys):
    root, sil = hand_made
    dets = _detections(sil, 0.95)
    assert ev.evaluate_segmentations(BopDataset(root), dets, objects={1})["objects"] == \
        ev.evaluate_segmentations(BopDataset(root), dets)["objects"]
    assert ev.evaluate_segmentations(BopDataset(root), dets, objects=set())["mean"] == \
        {"ap50": None, "ap": None, "top1_recall": None, "mask_iou": None, "n_gt": 0, "n_det": 0, "n_matched": 0}
    dets_file = tmp_path / "dets.json"
    write_segmentations(dets_file, dets)
    assert main(["segment", "evaluate", "--dataset", str(root), "--detections", str(dets_file), "--objects", "1,5"]) == 2
    assert f"objects [5]: not models of {root} (known: [1])" in capsys.readouterr().err
    nothing = ev.evaluate_segmentations(BopDataset(root), [])  # a segmenter that found nothing: AP 0
    assert nothing["objects"][1]["ap50"] == 0 and nothing["objects"][1]["top1_recall"] == 0
    assert nothing["curve"]["threshold"] == [] and nothing["default_threshold"] is None


def test_a_range_of_images_scores_those_alone(hand_made, tmp_path, capsys):
    root, sil = hand_made
    report = ev.evaluate_segmentations(BopDataset(root), _detections(sil, 0.95), images=(1, 2))
    # Image 0's right detection and its positive left out: the FP 0.95, then the TP 0.6 -> precision
    # 0, 1/2 at recall 0, 1 -> AP 1/2; image 1's best detection is wrong.
    row = report["objects"][1]
    assert row["n_gt"] == 1 and row["n_det"] == 3 and row["ap50"] == pytest.approx(0.5) and row["top1_recall"] == 0.0
    assert report["settings"]["images"] == 2 and report["settings"]["im_ids"] == [1, 2]
    dets = tmp_path / "dets.json"
    write_segmentations(dets, _detections(sil, 0.95))
    for bad, message in (("2-1", "expected FIRST-LAST"), ("x", "expected FIRST-LAST"), ("5-9", "no image of")):
        assert main(["segment", "evaluate", "--dataset", str(root), "--detections", str(dets), "--images", bad]) == 2
        assert message in capsys.readouterr().err, bad


def test_bad_detection_files(hand_made, tmp_path, capsys):
    root, sil = hand_made
    good = _detections(sil, 0.5)[0].to_json()
    cases = {"not JSON": ("[{", "not valid JSON"),
             "a missing field": (json.dumps([{k: v for k, v in good.items() if k != "category_id"}]),
                                 "field '[0].category_id': expected an integer, got None"),
             "an unknown image": (json.dumps([{**good, "image_id": 7}]),
                                  "field '[0]': scene 1 image 7 is not an image of the dataset"),
             "an unknown object": (json.dumps([{**good, "category_id": 9}]), "unknown object 9; known: [1]"),
             "another image size": (json.dumps([{**good, "segmentation": {"size": [2, 2], "counts": [4]}}]),
                                    "mask of size [2, 2], the dataset's images are [60, 80]")}
    for name, (text, message) in cases.items():
        path = tmp_path / "dets.json"
        path.write_text(text)
        out = tmp_path / "report.json"
        assert main(["segment", "evaluate", "--dataset", str(root), "--detections", str(path), "--out", str(out)]) == 2, name
        err = capsys.readouterr().err
        assert str(path) in err and message in err, (name, err)
        assert not out.exists(), name


# ------------------------------------------------------------ the rendered masks, on synthetic frames
def test_rendered_masks_are_the_renderers_silhouettes(tiny_dataset):
    ds = BopDataset(tiny_dataset)
    w, h = ds.camera.width, ds.camera.height
    truths = ev.load_truths(ds)
    renderer = Renderer({o: ds.model(o) for o in ds.models_info})
    shown = 0
    for frame in ds.frames(load_rgb=False):
        truth = truths[(frame.scene_id, frame.im_id)]
        masks = ev.rendered_masks(renderer, truth, w, h)
        scene = renderer.render(truth.K, w, h, list(zip(truth.obj_ids, truth.T_m2c)))
        sils = [renderer.silhouette(o, T, truth.K, w, h) for o, T in zip(truth.obj_ids, truth.T_m2c)]
        assert masks.sum(0).max() <= 1  # the ground truths occlude each other: no pixel is two objects'
        for i, (m, inst) in enumerate(zip(masks, frame.instances)):
            x, y, bw, bh = inst.info.bbox_visib
            boxed = np.zeros((h, w), bool)
            boxed[y:y + bh + 1, x:x + bw + 1] = bw >= 0  # BOP's box: w = x_max - x_min
            others = np.logical_or.reduce([s for j, s in enumerate(sils) if j != i] + [np.zeros((h, w), bool)])
            assert not (m & ~(sils[i] & boxed)).any()  # inside its own silhouette and visible box
            assert not (sils[i] & ~others & boxed & ~m).any()  # and all of it no other object covers
            # The synthetic frames' mask_visib (a depth test against the noisy depth) lies within it, and
            # what else it holds the distractor hides: the frame's depth lies in front of the object there.
            assert (inst.mask_visib & ~m).sum() <= 0.01 * inst.mask_visib.sum() + 1
            in_front = (frame.depth > 0) & (frame.depth < scene.depths[i] - 5.0)
            assert (m & ~inst.mask_visib & ~in_front).sum() <= 0.01 * m.sum() + 1
            shown += inst.mask_visib.sum()
    assert shown > 3000  # ten instances, most of them wholly visible


def test_mask_visib_detections_score_one(tiny_dataset):
    ds = BopDataset(tiny_dataset)
    segs = [Segmentation.from_mask(f.scene_id, f.im_id, i.obj_id, 0.9, i.mask_visib)
            for f in ds.frames(load_rgb=False) for i in f.instances if i.info.visib_fract >= 0.1]
    report = ev.evaluate_segmentations(ds, segs)
    # Their boxes are bbox_visib exactly (synth derives it from mask_visib): AP 1 at every IoU.
    assert report["mean"]["ap50"] == 1.0 and report["mean"]["ap"] == 1.0 and report["mean"]["top1_recall"] == 1.0
    assert report["default_threshold"]["recall"] == 1.0
    # Each match's mask IoU is mask_visib's against the rendered ground truth (which ignores the
    # distractor); the report's is their mean over the matches of each object, then over the objects.
    truths, renderer, per_object = ev.load_truths(ds), Renderer({o: ds.model(o) for o in ds.models_info}), {}
    for f in ds.frames(load_rgb=False):
        rendered = ev.rendered_masks(renderer, truths[(f.scene_id, f.im_id)], ds.camera.width, ds.camera.height)
        for m, i in zip(rendered, f.instances):
            if i.info.visib_fract >= 0.1:
                per_object.setdefault(i.obj_id, []).append((m & i.mask_visib).sum() / (m | i.mask_visib).sum())
    assert report["mean"]["mask_iou"] == pytest.approx(np.mean([np.mean(v) for v in per_object.values()]), abs=1e-12)


def test_ground_truth_detections_on_the_real_frames():
    # The real LM-O frames (skipped when absent): the rendered ground-truth masks given as detections.
    if not (REAL / "test" / "000002" / "scene_gt_info.json").exists() or not LMO_MODELS.is_dir():
        pytest.skip("real LM-O RGB frames (../shared/data/lmo-real-rgb) or the LM-O models not present")
    ds = BopDataset(REAL, models_dir=str(LMO_MODELS))
    truths = ev.load_truths(ds)
    renderer = Renderer({o: ds.model(o) for o in ds.models_info})
    segs = []
    for (scene, im), t in truths.items():
        for o, m, pos in zip(t.obj_ids, ev.rendered_masks(renderer, t, 640, 480), t.positive):
            if pos and m.any():
                segs.append(Segmentation.from_mask(scene, im, int(o), 0.9, m))
    report = ev.evaluate_segmentations(ds, segs)
    # 374 instances at least 10 % visible in the 50 images; the renders clipped to BOP's visible boxes
    # (computed from the real depth) overlap those boxes at IoU >= 0.5 every time.
    assert len(truths) == 50 and report["mean"]["n_gt"] == 374
    assert report["mean"]["ap50"] == 1.0 and report["mean"]["top1_recall"] == 1.0 and report["mean"]["mask_iou"] == 1.0
