import numpy as np
import pytest

from patchvote.errors import EstimationError
from patchvote.geometry.camera import depth_to_cloud
from patchvote.segment.masks import depth_discontinuities, erode_mask, object_cloud

K = np.array([[500.0, 0, 40], [0, 500.0, 30], [0, 0, 1]])


def scene():
    """A 20x20 px object at 500 mm in front of a wall at 1000 mm; 80x60 px."""
    depth = np.full((60, 80), 1000.0, np.float32)
    depth[20:40, 30:50] = 500.0
    obj = np.zeros((60, 80), bool)
    obj[20:40, 30:50] = True
    return depth, obj


def test_discontinuities_mark_both_sides_of_a_jump_only():
    depth, obj = scene()
    disc = depth_discontinuities(depth, 20.0)
    assert disc[20, 35] and disc[19, 35] and not disc[21, 35] and not disc[5, 5]
    depth[0, 0] = 0  # a jump to missing depth is not a discontinuity
    assert not depth_discontinuities(depth, 20.0)[0, 1]
    assert not depth_discontinuities(depth, 600.0).any()


def test_exact_mask_loses_a_border_of_erode_px_plus_one_at_a_depth_edge():
    depth, obj = scene()
    flat = np.full_like(depth, 500.0)
    for e in (1, 2, 3):
        kept = erode_mask(obj, flat, e, 20.0)  # mask border only
        assert kept.sum() == (20 - 2 * e) ** 2
        assert kept[20 + e, 30 + e] and not kept[20 + e - 1, 30 + e]
        # at a depth edge the object's own edge pixels are discontinuity pixels: e + 1 px go
        assert erode_mask(obj, depth, e, 20.0).sum() == (20 - 2 * (e + 1)) ** 2


def test_too_large_mask_drops_the_background_it_covers():
    depth, obj = scene()
    big = np.zeros_like(obj)
    big[17:43, 27:53] = True  # 3 px too large on every side: 3-px rims of wall at 1000 mm
    cloud = object_cloud(depth, K, big, erode_px=2, depth_jump_mm=20.0)
    assert np.all(cloud[:, 2] == 500.0) and len(cloud) == 14 ** 2
    raw = object_cloud(depth, K, big, erode_px=0)
    assert (raw[:, 2] == 1000.0).sum() == 26 ** 2 - 20 ** 2


def test_no_erosion_is_the_plain_back_projection():
    depth, obj = scene()
    np.testing.assert_array_equal(object_cloud(depth, K, obj, erode_px=0), depth_to_cloud(depth, K, obj)[0])


def test_object_cut_by_the_image_border_keeps_its_border_pixels():
    depth = np.full((60, 80), 800.0, np.float32)
    obj = np.zeros((60, 80), bool)
    obj[:10, :10] = True
    assert erode_mask(obj, depth, 2).sum() == 8 * 8


def test_small_mask_falls_back_to_the_uneroded_mask():
    depth, obj = scene()
    small = np.zeros_like(obj)
    small[25:28, 35:38] = True  # 3x3 px: erosion by 2 px leaves nothing
    assert len(object_cloud(depth, K, small, min_points=5)) == 9
    with pytest.raises(EstimationError, match="at least 10"):
        object_cloud(depth, K, small, min_points=10)
    with pytest.raises(EstimationError, match="empty mask"):
        object_cloud(depth, K, np.zeros_like(obj))
