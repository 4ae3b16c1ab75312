import json

import numpy as np
import pytest

from patchvote.errors import BopFormatError
from patchvote.segment.coco import Segmentation, mask_bbox, read_segmentations, rle_decode, rle_encode, write_segmentations


@pytest.mark.parametrize("kind", ["random", "empty", "full", "blob"])
def test_rle_round_trip(kind):
    rng = np.random.default_rng(3)
    h, w = 37, 53
    mask = {"random": rng.random((h, w)) > 0.5, "empty": np.zeros((h, w), bool), "full": np.ones((h, w), bool),
            "blob": np.pad(np.ones((10, 20), bool), ((5, h - 15), (7, w - 27)))}[kind]
    rle = rle_encode(mask)
    assert rle["size"] == [h, w] and isinstance(rle["counts"], str)
    json.dumps(rle)  # JSON-serialisable as is
    np.testing.assert_array_equal(rle_decode(rle), mask)


def test_uncompressed_rle_column_major():
    # COCO RLE runs go down the columns, starting with a run of zeros.
    mask = rle_decode({"size": [2, 3], "counts": [1, 2, 3]})
    np.testing.assert_array_equal(mask, [[False, True, False], [True, False, False]])
    with pytest.raises(ValueError, match="summing"):
        rle_decode({"size": [2, 3], "counts": [1, 2]})
    with pytest.raises(ValueError, match="size"):
        rle_decode({"size": [2], "counts": "abc"})


def test_mask_bbox():
    m = np.zeros((10, 12), bool)
    m[2:5, 3:9] = True
    assert mask_bbox(m) == [3, 2, 6, 3]
    assert mask_bbox(np.zeros((4, 4), bool)) == [-1, -1, -1, -1]


def test_results_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    segs = [Segmentation.from_mask(1, i, 5 + i, 0.9 - 0.1 * i, rng.random((20, 30)) > 0.7, 0.25) for i in range(3)]
    path = tmp_path / "segm.json"
    write_segmentations(path, segs)
    data = json.loads(path.read_text())
    assert set(data[0]) == {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"}
    back = read_segmentations(path)
    for a, b in zip(segs, back):
        assert (a.scene_id, a.image_id, a.obj_id, a.bbox, a.time) == (b.scene_id, b.image_id, b.obj_id, b.bbox, b.time)
        assert b.score == pytest.approx(a.score)
        np.testing.assert_array_equal(a.mask, b.mask)
    write_segmentations(path, [])
    assert read_segmentations(path) == []


@pytest.mark.parametrize("entry, field", [
    ({"scene_id": 1, "image_id": "x", "category_id": 1, "segmentation": {"size": [2, 2], "counts": [4]}}, "[0].image_id"),
    ({"scene_id": 1, "image_id": 0, "category_id": 1, "score": None, "segmentation": {"size": [2, 2], "counts": [4]}}, "[0].score"),
    ({"scene_id": 1, "image_id": 0, "category_id": 1, "segmentation": {"counts": [4]}}, "[0].segmentation"),
    ({"scene_id": 1, "image_id": 0, "category_id": 1, "segmentation": {"size": [2, 2], "counts": 5}}, "[0].segmentation"),
])
def test_bad_results_file_names_the_field(tmp_path, entry, field):
    path = tmp_path / "segm.json"
    path.write_text(json.dumps([entry]))
    with pytest.raises(BopFormatError, match=field.replace("[", r"\[").replace("]", r"\]")):
        read_segmentations(path)
    path.write_text("{}")
    with pytest.raises(BopFormatError, match="list"):
        read_segmentations(path)


def test_results_file_without_bbox_gets_the_mask_box(tmp_path):
    m = np.zeros((6, 8), bool)
    m[1:3, 2:7] = True
    path = tmp_path / "segm.json"
    path.write_text(json.dumps([{"scene_id": 2, "image_id": 3, "category_id": 4, "segmentation": rle_encode(m)}]))
    (s,) = read_segmentations(path)
    assert s.bbox == (2, 1, 5, 2) and s.score == 1.0 and s.shape == (6, 8)
    np.testing.assert_array_equal(s.mask, m)
