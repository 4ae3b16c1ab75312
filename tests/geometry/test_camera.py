import numpy as np
import pytest

from patchvote.errors import PatchvoteError
from patchvote.geometry.camera import LM_K as K
from patchvote.geometry.camera import check_K, depth_to_cloud, pixel_rays, project


def test_depth_cloud_pixels_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(400, 1500, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0
    depth[0, 0] = np.nan
    points, pixels = depth_to_cloud(depth, K)
    assert len(points) == int((np.nan_to_num(depth) > 0).sum())
    assert np.allclose(project(points, K), pixels, atol=1e-9)
    assert np.allclose(points[:, 2], depth[pixels[:, 1], pixels[:, 0]])
    rays = pixel_rays(K, 64, 48)
    assert np.allclose(points, rays[pixels[:, 1], pixels[:, 0]] * points[:, 2:], rtol=1e-6)


def test_masked_cloud_and_shape_errors():
    depth = np.full((4, 5), 1000.0)
    mask = np.zeros((4, 5), bool)
    mask[1, 2] = True
    points, pixels = depth_to_cloud(depth, K, mask)
    assert points.shape == (1, 3) and pixels.tolist() == [[2, 1]]
    with pytest.raises(PatchvoteError, match=r"mask: expected shape \(4, 5\)"):
        depth_to_cloud(depth, K, np.ones((5, 4), bool))
    with pytest.raises(PatchvoteError, match=r"depth: expected an \(H, W\) image"):
        depth_to_cloud(np.zeros((4, 5, 1)), K)


def test_check_K():
    assert check_K(K, (480, 640)).dtype == np.float64
    bad = K.copy()
    bad[0, 0] = np.nan
    with pytest.raises(PatchvoteError, match="scene_camera.json: intrinsic matrix has non-finite"):
        check_K(bad, where="scene_camera.json")
    with pytest.raises(PatchvoteError, match="principal point"):
        check_K(K, (100, 100))
    with pytest.raises(PatchvoteError, match="3x3"):
        check_K(np.eye(4))
