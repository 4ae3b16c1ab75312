import re

import numpy as np
import pytest

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.errors import ConfigError
from patchvote.segment.coco import Segmentation, write_segmentations
from patchvote.segment.masks import object_cloud
from patchvote.segment.sources import Detection, GtMasks, MaskRCNNMasks, SegmentationFile, open_mask_source


@pytest.fixture(scope="module")
def frames(tiny_dataset):
    return list(BopDataset(tiny_dataset).frames())


@pytest.fixture(scope="module")
def gt_json(frames, tmp_path_factory):
    """A segmentation file made from the ground-truth visible masks."""
    path = tmp_path_factory.mktemp("segm") / "gt_segm.json"
    write_segmentations(path, [Segmentation.from_mask(f.scene_id, f.im_id, i.obj_id, 1.0, i.mask_visib)
                               for f in frames for i in f.instances if i.mask_visib.any()])
    return path


def test_sources_give_identical_clouds_for_identical_masks(frames, gt_json):
    gt, js = open_mask_source("gt"), open_mask_source(str(gt_json))
    assert isinstance(gt, GtMasks) and isinstance(js, SegmentationFile) and (gt.name, js.name) == ("gt", "json")
    n = 0
    for f in frames:
        a, b = gt.masks(f, [1, 2, 3]), js.masks(f, [1, 2, 3])
        key = lambda d: (d.obj_id, int(d.mask.sum()))  # noqa: E731
        a, b = sorted(a, key=key), sorted(b, key=key)
        assert [(d.obj_id, d.score) for d in a] == [(d.obj_id, d.score) for d in b] and len(a) > 0
        for da, db in zip(a, b):
            np.testing.assert_array_equal(object_cloud(f.depth, f.K, da.mask), object_cloud(f.depth, f.K, db.mask))
            n += 1
    assert n >= len(frames) * 2


def test_sources_filter_objects_and_images(frames, gt_json):
    f = frames[0]
    only = f.instances[0].obj_id
    for src in (GtMasks(), SegmentationFile(gt_json)):
        dets = src.masks(f, [only])
        assert dets and all(d.obj_id == only for d in dets)
        assert src.masks(f, [99]) == []
    other = Frame(7, 0, f.K, f.rgb, f.depth, ())  # an image the file has no detection for
    assert SegmentationFile(gt_json).masks(other, [1, 2, 3]) == []
    assert GtMasks().masks(other, [1, 2, 3]) == []
    assert SegmentationFile(gt_json, score_threshold=1.5).masks(f, [1, 2, 3]) == []


def test_maskrcnn_source_format(tiny_checkpoint, tiny_dataset, frames):
    src = open_mask_source(f"maskrcnn:{tiny_checkpoint}", BopDataset(tiny_dataset), score_threshold=0.0)
    assert isinstance(src, MaskRCNNMasks) and src.obj_ids == (1, 2, 3) and src.name == "maskrcnn"
    dets = src.masks(frames[0], [1, 2, 3])
    assert all(isinstance(d, Detection) and d.mask.shape == (120, 160) and d.mask.dtype == bool
               and d.obj_id in (1, 2, 3) and 0 <= d.score <= 1 for d in dets)
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    assert all(d.obj_id == 2 for d in src.masks(frames[0], [2]))
    blank = Frame(1, 99, frames[0].K, np.zeros_like(frames[0].rgb), frames[0].depth, ())
    assert MaskRCNNMasks(tiny_checkpoint, score_threshold=1.0).masks(blank, [1, 2, 3]) == []
    # an object the checkpoint lacks gets no detection, with the reason; the frame's others still come
    both = src.masks(frames[0], [1, 42])
    assert [d.obj_id for d in both] == [d.obj_id for d in dets if d.obj_id == 1]
    assert src.cannot(1) is None and "trained for objects [1, 2, 3], not 42" in src.cannot(42)


def test_maskrcnn_source_flips_unless_told(tiny_checkpoint):
    assert open_mask_source(f"maskrcnn:{tiny_checkpoint}").segmenter.flip
    plain = open_mask_source(f"maskrcnn:{tiny_checkpoint},{tiny_checkpoint},flip=0").segmenter
    assert not plain.flip and len(plain.models) == 2
    for spec, says in ((f"maskrcnn:{tiny_checkpoint},flip=2", "expected the options flip=0|1, appearance=0|1, got 'flip=2'"),
                       (f"maskrcnn:{tiny_checkpoint},mirror=1", "got 'mirror=1'"),
                       ("maskrcnn:flip=0", "expected a checkpoint folder")):
        with pytest.raises(ConfigError, match=re.escape(says)):
            open_mask_source(spec)


def test_bad_specs(tmp_path):
    with pytest.raises(ConfigError, match="expected 'gt'"):
        open_mask_source("gtx")
    with pytest.raises(ConfigError, match="not found"):
        open_mask_source(str(tmp_path / "none.json"))
    from patchvote.errors import CheckpointError
    with pytest.raises(CheckpointError):
        open_mask_source(f"maskrcnn:{tmp_path}")
