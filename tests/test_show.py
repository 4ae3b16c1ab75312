"""Pictures: overlays judge estimates as evaluation does (GT poses all correct, shifted ones wrong,
several instances matched greedily, unannotated images neutral), refuse results that do not belong to
the dataset, and write readable PNGs; vote pictures of one segment."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from patchvote import cli
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import ResultRow, write_results
from patchvote.errors import EstimationError, PatchvoteError
from patchvote.estimate import FrameContext, PatchVoteEstimator
from patchvote.segment.masks import object_cloud
from patchvote.show import CORRECT, PALETTE, UNKNOWN, WRONG, mask_overlay, show_results, vote_picture
from patchvote.synth.scenes import SynthConfig, generate_dataset

SHIFT = 0.3  # of the diameter


@pytest.fixture(scope="module")
def dataset(part_models, tmp_path_factory):
    """1 scene x 2 images, two instances of the part, one distractor."""
    out = tmp_path_factory.mktemp("show") / "synth"
    cfg = SynthConfig(scenes=1, images=2, instances=2, distractors=1, distance_mm=(450.0, 650.0), seed=3)
    return generate_dataset(part_models, out, cfg)


def _results(dataset, path, shift=0.0, score=0.9, rows=None):
    ds = BopDataset(dataset)
    d = ds.models_info[1].diameter
    rows = list(rows or [])
    for f in ds.frames(load_rgb=False, load_masks=False):
        for x in f.instances:
            rows.append(ResultRow(f.scene_id, f.im_id, x.obj_id, score - 0.1 * x.gt_id, x.T_m2c[:3, :3],
                                  x.T_m2c[:3, 3] + [shift * d, 0.0, 0.0], 0.5))
    write_results(path, rows)
    return path, rows


def _pixels(png, colour):
    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)[:480]  # the image, without the legend band
    return int(np.all(img == colour, axis=2).sum())


def test_gt_poses_are_all_correct_and_green(dataset, tmp_path):
    csv, rows = _results(dataset, tmp_path / "gt_synth-test.csv")
    index = json.loads(show_results(dataset, csv, tmp_path / "out", progress=False).read_text())
    assert [(e["scene_id"], e["im_id"]) for e in index["images"]] == [(0, 0), (0, 1)]
    assert index["counts"] == {"poses": len(rows), "correct": len(rows), "wrong": 0, "unknown": 0} and len(rows) == 4
    for e in index["images"]:
        assert e["source"] == "rgb" and e["annotated"]
        assert sorted(p["gt_id"] for p in e["poses"]) == [0, 1]  # each instance matched to itself
        assert all(p["correct"] and p["add_over_d"] < 1e-6 for p in e["poses"])
        png = tmp_path / "out" / e["png"]
        img = cv2.imread(str(png))
        assert img.shape[1] == 640 and img.shape[0] > 480
        assert _pixels(png, CORRECT) > 100 and _pixels(png, WRONG) == 0


def test_shifted_poses_are_wrong_and_red(dataset, tmp_path):
    csv, _ = _results(dataset, tmp_path / "shifted_synth-test.csv", shift=SHIFT)
    index = json.loads(show_results(dataset, csv, tmp_path / "out", progress=False).read_text())
    assert index["counts"]["wrong"] == 4 and index["counts"]["correct"] == 0
    for e in index["images"]:
        for p in e["poses"]:
            assert p["correct"] is False and p["gt_id"] is None
            assert p["add_over_d"] == pytest.approx(SHIFT, abs=1e-6)  # ADD of a pure translation
        png = tmp_path / "out" / e["png"]
        assert _pixels(png, WRONG) > 100 and _pixels(png, CORRECT) == 0


def test_mixed_results_match_greedily_by_score(dataset, tmp_path):
    # shifted copies scored higher than the true poses: they still cannot take a ground truth
    _, good = _results(dataset, tmp_path / "a_synth-test.csv", score=0.5)
    csv, rows = _results(dataset, tmp_path / "mix_synth-test.csv", shift=SHIFT, score=0.95, rows=good)
    index = json.loads(show_results(dataset, csv, tmp_path / "out", images=1, progress=False).read_text())
    assert len(index["images"]) == 1 and len(list((tmp_path / "out").glob("*.png"))) == 1
    poses = index["images"][0]["poses"]
    assert [p["correct"] for p in poses] == [False, False, True, True]  # sorted by score
    assert [p["score"] for p in poses] == sorted((p["score"] for p in poses), reverse=True)


def test_unannotated_and_rgb_less_datasets(dataset, tmp_path):
    csv, _ = _results(dataset, tmp_path / "gt_synth-test.csv")
    bare = tmp_path / "bare"
    shutil.copytree(dataset, bare)
    (bare / "test" / "000000" / "scene_gt.json").unlink()
    shutil.rmtree(bare / "test" / "000000" / "rgb")
    index = json.loads(show_results(bare, csv, tmp_path / "out", progress=False).read_text())
    assert index["counts"]["unknown"] == 4
    e = index["images"][0]
    assert e["source"] == "depth" and not e["annotated"] and all(p["correct"] is None for p in e["poses"])
    assert _pixels(tmp_path / "out" / e["png"], UNKNOWN) > 100


def test_no_gt_shows_how_the_models_lie_on_the_depth(dataset, tmp_path, capsys):
    # The ground-truth poses, ignoring the ground truth: all yellow, and their models lie on the noisy
    # depth (median distance ~ the sensor's noise); poses shifted by 0.3 d lie off it.
    csv, _ = _results(dataset, tmp_path / "gt_synth-test.csv")
    index = json.loads(show_results(dataset, csv, tmp_path / "out", progress=False, no_gt=True).read_text())
    assert index["counts"] == {"poses": 4, "correct": 0, "wrong": 0, "unknown": 4}
    on = [p["surface_mm"] for e in index["images"] for p in e["poses"]]
    assert not any(e["annotated"] for e in index["images"]) and max(on) < 1.5, on
    assert _pixels(tmp_path / "out" / index["images"][0]["png"], UNKNOWN) > 100
    csv, _ = _results(dataset, tmp_path / "shift_synth-test.csv", shift=SHIFT)
    index = json.loads(show_results(dataset, csv, tmp_path / "out2", progress=False, no_gt=True).read_text())
    off = [p["surface_mm"] for e in index["images"] for p in e["poses"]]
    assert min(off) > 5.0, off
    # With ground truth, as before: no surface figure; the CLI flag.
    index = json.loads(show_results(dataset, csv, tmp_path / "out3", progress=False).read_text())
    assert all(p["surface_mm"] is None for e in index["images"] for p in e["poses"])
    assert cli.main(["show", "--dataset", str(dataset), "--results", str(csv), "--out", str(tmp_path / "o"), "--quiet",
                     "--no-gt"]) == 0
    assert "4 poses drawn (0 correct, 0 wrong, 4 without ground truth)" in capsys.readouterr().out


def test_results_not_of_this_dataset_are_refused(dataset, tmp_path):
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    out = tmp_path / "out"
    for row, message in ((ResultRow(0, 99, 1, 1.0, R, t), "image 99 is not in scene 0"),
                         (ResultRow(5, 0, 1, 1.0, R, t), "scene 5 is not in split 'test'"),
                         (ResultRow(0, 0, 7, 1.0, R, t), "object 7 is not in the dataset")):
        csv = tmp_path / "bad_synth-test.csv"
        write_results(csv, [row])
        with pytest.raises(PatchvoteError, match=message):
            show_results(dataset, csv, out, progress=False)
    assert not out.exists()


def test_cli_show(dataset, tmp_path, capsys):
    csv, _ = _results(dataset, tmp_path / "gt_synth-test.csv")
    assert cli.main(["show", "--dataset", str(dataset), "--results", str(csv), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    assert "4 poses drawn (4 correct, 0 wrong" in capsys.readouterr().out
    assert cli.main(["show", "--dataset", str(dataset), "--results", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "results file not found" in capsys.readouterr().err


def _is_png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_vote_picture(dataset, tiny_checkpoints, tmp_path):
    est = PatchVoteEstimator.load(tiny_checkpoints)
    frame = BopDataset(dataset).frame(0, 0)
    inst = frame.instances[0]
    cloud = object_cloud(frame.depth, frame.K, inst.mask_visib)
    pic = vote_picture(est, 1, cloud, tmp_path / "votes.png", inst.T_m2c, FrameContext(frame.depth, frame.K))
    _, P, _ = est.vote(1, cloud)
    assert pic.votes == len(P) > 0 and 0.0 <= pic.in_basin <= 1.0 and pic.estimate.shape == (4, 4)
    assert list(pic.clusters) == sorted(pic.clusters, reverse=True)
    img = cv2.imread(str(pic.png))
    assert _is_png(pic.png) and img.shape[1] > 1200 and 300 < img.shape[0] < 800 and img.std() > 10
    plain = vote_picture(est, 1, cloud, tmp_path / "plain.png")  # no truth, no frame: 3 panels
    assert plain.in_basin is None and plain.estimate is None and _is_png(plain.png)
    assert cv2.imread(str(plain.png)).shape[1] < img.shape[1]
    with pytest.raises(EstimationError, match="no vote"):
        vote_picture(est, 1, cloud[:5], tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_cli_show_votes(dataset, tiny_checkpoints, tmp_path, capsys):
    base = ["show-votes", "--dataset", str(dataset), "--checkpoints", str(tiny_checkpoints), "--scene", "0",
            "--image", "1", "--obj-id", "1", "--out", str(tmp_path / "v.png")]
    assert cli.main(base) == 0
    assert "votes" in capsys.readouterr().out and _is_png(tmp_path / "v.png")
    assert cli.main(base + ["--instance", "5"]) == 2
    assert "has 2 instances of object 1" in capsys.readouterr().err
    other = tmp_path / "other"  # the same dataset with another model as object 1
    shutil.copytree(dataset, other)
    trimesh.creation.box(extents=(50, 60, 70)).export(other / "models" / "obj_000001.ply")
    assert cli.main(base[:2] + [str(other)] + base[3:]) == 2
    assert "trained on another model" in capsys.readouterr().err


def test_legend_is_capped(dataset):
    from patchvote.bop.io import load_model
    from patchvote.show import PoseVerdict, overlay
    from patchvote.synth.render import Renderer

    frame = BopDataset(dataset).frame(0, 0)
    renderer = Renderer({1: load_model(dataset / "models" / "obj_000001.ply")})
    rows = [ResultRow(0, 0, 1, 1.0 - i / 100, frame.instances[0].T_m2c[:3, :3], frame.instances[0].T_m2c[:3, 3], 1.0)
            for i in range(20)]
    verdicts = [PoseVerdict(1, r.score, 0.0, 0, True) for r in rows]
    few = overlay(frame.rgb, frame.K, renderer, rows[:3], verdicts[:3])
    many = overlay(frame.rgb, frame.K, renderer, rows, verdicts, legend=12)
    assert few.shape[0] == 480 + 3 * 18 + 8 and many.shape[0] == 480 + 12 * 18 + 8


def test_mask_overlay_tints_each_mask_in_its_colour():
    image = np.full((60, 80, 3), 100, np.uint8)
    a, b = np.zeros((60, 80), bool), np.zeros((60, 80), bool)
    a[10:30, 10:30], b[35:55, 40:70] = True, True
    out = mask_overlay(image, [("obj 1 0.90", a), ("obj 5 0.70", b)], alpha=0.5)
    assert out.shape == image.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[20, 20], ((100 + np.array(PALETTE[0])) / 2).astype(np.uint8))  # inside, tinted
    np.testing.assert_array_equal(out[45, 55], ((100 + np.array(PALETTE[1])) / 2).astype(np.uint8))
    np.testing.assert_array_equal(out[5, 75], image[5, 75])  # outside every mask, untouched
    np.testing.assert_array_equal(image, 100)  # the input is not drawn on


def test_show_writes_a_rerun_recording_of_the_same_images(dataset, tmp_path):
    from rerun.chunk import RrdReader

    csv, rows = _results(dataset, tmp_path / "gt_synth-test.csv")
    index = json.loads(show_results(dataset, csv, tmp_path / "out", progress=False, rerun=tmp_path / "seen.rrd").read_text())
    assert index["rerun"] == "../seen.rrd"
    chunks = RrdReader(tmp_path / "seen.rrd").stream().to_chunks()
    rows_of = lambda entity: sum(c.num_rows for c in chunks if c.entity_path == entity)  # noqa: E731
    assert rows_of("/world/scene") == rows_of("/overlay") == rows_of("/world/camera") == len(index["images"]) == 2
    for n in range(2):  # two instances a frame: two estimates, two ground truths, each with its mesh
        assert rows_of(f"/world/estimates/{n}_obj_000001/mesh") == rows_of(f"/world/ground_truth/{n}_obj_000001/mesh") == 2
    got = []
    for c in chunks:
        if c.entity_path.startswith("/world/estimates/") and c.entity_path.count("/") == 3:
            batch = c.to_record_batch()
            column = next(n for n in batch.schema.names if n.endswith("Transform3D:translation"))
            got += [t[0] for t in batch.column(column).to_pylist()]
    want = [r.t for r in rows]
    assert len(got) == len(want)
    for t in got:  # every logged pose is one of the results
        assert min(np.abs(np.array(t) - w).max() for w in want) < 1e-4
