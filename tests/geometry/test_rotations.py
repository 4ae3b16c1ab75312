import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from patchvote.geometry import rotations as rot


def _random_rotvecs(rng, n):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.r_[rng.uniform(0, np.pi, n - 6), 0.0, 1e-9, 1e-5, np.pi - 1e-5, np.pi - 1e-9, np.pi]
    return axis * angle[:, None]


def test_axis_angle_matches_scipy():
    rv = _random_rotvecs(np.random.default_rng(0), 200)
    R = rot.axis_angle_to_matrix(rv)
    assert np.allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-10)
    assert np.allclose(rot.rotation_angle(R), np.linalg.norm(rv, axis=1), atol=1e-6)


def test_6d_gives_back_the_matrix_of_its_two_columns():
    R = Rotation.from_rotvec(_random_rotvecs(np.random.default_rng(1), 200)).as_matrix()
    d6 = np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)
    assert np.allclose(rot.rotation_6d_to_matrix(d6), R, atol=1e-9)
    # any two independent columns: Gram-Schmidt gives a rotation
    out = rot.rotation_6d_to_matrix(np.random.default_rng(2).normal(size=(50, 6)))
    assert np.allclose(out @ np.swapaxes(out, -1, -2), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(out), 1)


def test_torch_matches_numpy_and_batches():
    rv = _random_rotvecs(np.random.default_rng(2), 24).reshape(4, 6, 3)
    R_np = rot.axis_angle_to_matrix(rv)
    R_t = rot.axis_angle_to_matrix(torch.tensor(rv, dtype=torch.float32))
    assert isinstance(R_t, torch.Tensor) and R_t.dtype == torch.float32 and R_t.shape == (4, 6, 3, 3)
    assert np.allclose(R_t.numpy(), R_np, atol=1e-5)
    assert np.allclose(rot.rotation_angle(R_np), np.linalg.norm(rv, axis=-1), atol=1e-6)


def test_gradients_finite_at_zero_and_pi():
    for rv in ([0.0, 0.0, 0.0], [np.pi, 0.0, 0.0], [1e-7, 0, 0]):
        x = torch.tensor(rv, dtype=torch.float64, requires_grad=True)
        rot.axis_angle_to_matrix(x).sum().backward()
        assert torch.all(torch.isfinite(x.grad))
    x = torch.tensor([1.0, 0.2, -0.3, 0.1, 1.0, 0.4], dtype=torch.float64, requires_grad=True)
    rot.rotation_6d_to_matrix(x).sum().backward()
    assert torch.all(torch.isfinite(x.grad))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 3\)"):
        rot.rotation_angle(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
        rot.rotation_6d_to_matrix(np.zeros(5))
