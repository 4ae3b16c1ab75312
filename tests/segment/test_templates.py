"""The appearance check: crops, the templates file, the re-scoring, and its place in training and prediction."""
import logging
import re
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from patchvote.bop.dataset import BopDataset
from patchvote.cli import main
from patchvote.errors import CheckpointError, ConfigError
from patchvote.segment.coco import read_segmentations
from patchvote.segment.maskrcnn import Segmenter
from patchvote.segment.sources import open_mask_source
from patchvote.segment.templates import (CROP_PX, FILL, PER_OBJECT, TEMPLATES_FILE, TOP_DETECTIONS, WEIGHT, Embedder,
                                         Templates, build_templates, crop)


@pytest.fixture(scope="module")
def embedder():
    return Embedder()


def _patterned(seed: int, shape=(120, 160)) -> np.ndarray:
    """An image of coloured blocks (8 x 8 px), different for each seed."""
    blocks = np.random.default_rng(seed).integers(0, 256, (shape[0] // 8, shape[1] // 8, 3), dtype=np.uint8)
    return np.kron(blocks, np.ones((8, 8, 1), np.uint8))


def test_a_crop_is_the_mask_in_a_grey_square(embedder):
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[..., 0] = 200
    mask = np.zeros((120, 160), bool)
    mask[50:60, 70:90] = True  # 20 x 10 px: the square's side is 20 + 2 (0.1 * 20 + 2) = 28 px
    c = crop(rgb, mask)
    assert c.shape == (CROP_PX, CROP_PX, 3) and c.dtype == np.uint8
    red = (c == (200, 0, 0)).all(-1).mean()
    assert red == pytest.approx(200 / 28 ** 2, abs=0.02)
    assert (c[0, 0] == FILL).all() and (c[CROP_PX // 2, CROP_PX // 2] == (200, 0, 0)).all()
    corner = np.zeros_like(mask)
    corner[:6, :6] = True  # the square reaches past the image: grey there
    c = crop(rgb, corner)
    assert (c[0, 0] == FILL).all() and (c[CROP_PX * 3 // 4, CROP_PX * 3 // 4] == (200, 0, 0)).all()
    f = embedder(np.stack([c, crop(rgb, mask)]))
    assert f.shape == (2, 1280) and np.allclose(np.linalg.norm(f, axis=1), 1, atol=1e-5)


def test_the_templates_file_round_trips_and_refuses_another(tmp_path):
    rng = np.random.default_rng(0)
    f = rng.normal(size=(6, 1280)).astype(np.float32)
    t = Templates(f / np.linalg.norm(f, axis=1, keepdims=True), np.array([1, 1, 2, 2, 3, 3]))
    assert Templates.load(tmp_path) is None
    t.save(tmp_path)
    u = Templates.load(tmp_path)
    np.testing.assert_allclose(u.features, t.features, atol=1e-3)
    np.testing.assert_array_equal(u.obj_ids, t.obj_ids)
    save_file({"features": torch.zeros(2, 8), "obj_ids": torch.zeros(2, dtype=torch.int64)}, str(tmp_path / TEMPLATES_FILE),
              metadata={"format_version": "1", "embedding": "resnet50"})
    with pytest.raises(CheckpointError, match="embedding efficientnet_lite0.*'resnet50'.*segment templates"):
        Templates.load(tmp_path)
    (tmp_path / TEMPLATES_FILE).write_bytes(b"not safetensors")
    with pytest.raises(CheckpointError, match="templates.safetensors: unreadable templates"):
        Templates.load(tmp_path)


def test_a_detection_like_its_templates_keeps_its_score_and_others_lose(embedder):
    """One image: object 1's templates are crops of its first pattern, so its detection there keeps its
    score; its others, on other patterns, score lower; an object without templates scores
    exp(-WEIGHT reference) of its own; detections past TOP_DETECTIONS keep their order, below the
    least of those checked."""
    rgb = np.concatenate([_patterned(s, (40, 160)) for s in range(3)])  # three bands of different patterns
    band = lambda b, x: np.pad(np.ones((24, 30), bool), ((40 * b + 8, 120 - 40 * b - 32), (x, 130 - x)))  # noqa: E731
    like = band(0, 10)
    templates = Templates(embedder(np.stack([crop(rgb, like), crop(rgb, band(0, 90))])), np.array([1, 1]))
    assert templates.reference == pytest.approx(float(templates.features[0] @ templates.features[1]))
    dets = [(1, 0.9, like), (1, 0.95, band(1, 60)), (2, 0.8, band(2, 10))]
    dets += [(1, 0.5 - 0.01 * i, band(2, 40 + 10 * i)) for i in range(TOP_DETECTIONS + 1)]
    dets.sort(key=lambda d: -d[1])
    out = templates.rescore(rgb, dets)
    assert [s for _, s, _ in out] == sorted((s for _, s, _ in out), reverse=True)
    score = {id(m): s for _, s, m in out}
    assert score[id(like)] == pytest.approx(0.9, rel=1e-5)
    assert score[id(dets[0][2])] < 0.95 and out[0][2] is like  # the other pattern fell below the templates' own
    assert score[id(dets[2][2])] == pytest.approx(0.8 * np.exp(-WEIGHT * templates.reference))
    low = [d for d in dets if d[0] == 1 and d[1] <= 0.5]
    checked, rest = low[:TOP_DETECTIONS - 2], low[TOP_DETECTIONS - 2:]  # two of object 1's checked are above 0.5
    least = min(score[id(m)] / s for _, s, m in [*dets[:2], *checked])
    assert least < 1 and [score[id(m)] for _, _, m in rest] == pytest.approx([s * least for _, s, _ in rest])


def test_training_makes_the_templates_and_prediction_checks_with_them(tiny_checkpoint, tiny_dataset, tmp_path, caplog):
    t = Templates.load(tiny_checkpoint)
    assert set(t.obj_ids) == {1, 2, 3} and max(np.bincount(t.obj_ids)) <= PER_OBJECT and 0 < t.reference < 1
    ck = tmp_path / "ck"  # rebuilt by the command, the same templates
    shutil.copytree(tiny_checkpoint, ck)
    (ck / TEMPLATES_FILE).unlink()
    with caplog.at_level(logging.WARNING):
        assert Segmenter.load(ck).templates is None
    assert "no templates" in caplog.text and "segment templates" in caplog.text
    assert main(["segment", "templates", "--checkpoint", str(ck), "--dataset", str(tiny_dataset)]) == 0
    np.testing.assert_array_equal(Templates.load(ck).features, t.features)
    dets = {}
    for name, flag in (("checked", []), ("plain", ["--no-appearance"])):
        assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint), "--out",
                     str(tmp_path / "dets.json"), "--score-threshold", "0", "--scenes", "0", *flag]) == 0
        dets[name] = [d for d in read_segmentations(tmp_path / "dets.json") if d.image_id == 0]
    rgb = next(BopDataset(tiny_dataset).frames()).rgb
    expected = t.rescore(rgb, [(d.obj_id, d.score, d.mask) for d in dets["plain"]])
    assert dets["plain"] and [round(d.score, 5) for d in dets["checked"]] == [round(s, 5) for _, s, _ in expected]
    assert [round(d.score, 5) for d in dets["checked"]] != [round(d.score, 5) for d in dets["plain"]]
    assert open_mask_source(f"maskrcnn:{tiny_checkpoint}").segmenter.templates is not None
    assert open_mask_source(f"maskrcnn:{tiny_checkpoint},appearance=0").segmenter.templates is None
    with pytest.raises(ConfigError, match=re.escape("expected the options flip=0|1, appearance=0|1, got 'appearance=no'")):
        open_mask_source(f"maskrcnn:{tiny_checkpoint},appearance=no")


def test_templates_need_a_visible_instance_of_each_object(tiny_dataset):
    with pytest.raises(ConfigError, match=r"no instance of objects \[99\]"):
        build_templates(BopDataset(tiny_dataset), [1, 99], progress=False)
