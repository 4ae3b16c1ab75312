import numpy as np

from patchvote.geometry.lrf import local_frames
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import compose, invert, make_T, transform_points


def _patches(rng, m=30, n=64):
    """Curved, anisotropic surface patches with a skewed point distribution, normals roughly +z."""
    uv = rng.normal(size=(m, n, 2)) * [20, 8] + rng.exponential(5, (m, n, 1)) * [1, 0]
    z = 0.002 * uv[..., 0] ** 2 - 0.004 * uv[..., 1] ** 2
    centres = rng.normal(0, 100, (m, 1, 3))
    return np.concatenate([uv, z[..., None]], -1) + centres, np.tile([0.0, 0.0, 1.0], (m, 1))


def test_frame_is_right_handed_and_centred():
    patches, normals = _patches(np.random.default_rng(0))
    T, degenerate = local_frames(patches, normals)
    R = T[:, :3, :3]
    assert not degenerate.any()
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-10) and np.allclose(np.linalg.det(R), 1)
    local = np.stack([transform_points(t, p) for t, p in zip(T, patches)])
    assert np.allclose(local.mean(1), 0, atol=1e-9)
    assert np.all(R[:, 2, 2] > 0)  # normal axis along the reference normal
    assert np.all((local[..., 0] ** 3).mean(1) > 0)  # positive third moment on e1


def test_equivariance():
    """Moving the patch by T moves its frame: T_g2l(T p) = T_g2l(p) . T^-1."""
    rng = np.random.default_rng(1)
    patches, normals = _patches(rng)
    T_g2l, _ = local_frames(patches, normals)
    for _ in range(5):
        T = make_T(axis_angle_to_matrix(rng.normal(size=3)), rng.normal(0, 500, 3))
        moved = transform_points(T, patches)
        T2, degenerate = local_frames(moved, normals @ T[:3, :3].T)
        assert not degenerate.any()
        assert np.allclose(T2, compose(T_g2l, invert(T)), atol=1e-8)
        # ...and the patch looks the same in its own frame, whatever the point order.
        perm = rng.permutation(patches.shape[1])
        T3, _ = local_frames(moved[:, perm], normals @ T[:3, :3].T)
        assert np.allclose(T3, T2, atol=1e-8)


def test_degenerate_patches_are_flagged():
    rng = np.random.default_rng(2)
    sphere = rng.normal(size=(1, 2000, 3))
    sphere /= np.linalg.norm(sphere, axis=-1, keepdims=True)
    line = np.zeros((1, 50, 3))
    line[0, :, 0] = np.linspace(0, 10, 50)
    single = np.zeros((1, 8, 3))
    patches, _ = _patches(rng, m=1)
    for pts in (sphere, line, single):
        T, degenerate = local_frames(pts, np.array([[0.0, 0.0, 1.0]]))
        assert degenerate.all() and np.all(np.isfinite(T))
    flat = patches.copy()
    flat[..., 2] = 0.0
    T, degenerate = local_frames(flat, np.array([[1.0, 0.0, 0.0]]))  # normal reference in the patch plane
    assert degenerate.all() and np.all(np.isfinite(T))
