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


def test_axis_angle_matches_scipy_and_round_trips():
    rv = _random_rotvecs(np.random.default_rng(0), 200)
    R = rot.axis_angle_to_matrix(rv)
    assert np.allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-10)
    back = rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(R))
    assert np.allclose(back, R, atol=1e-7)
    angles = np.linalg.norm(rot.matrix_to_axis_angle(R), axis=1)
    assert np.allclose(angles, np.linalg.norm(rv, axis=1), atol=1e-6)


def test_quaternion_and_6d_round_trip():
    R = rot.axis_angle_to_matrix(_random_rotvecs(np.random.default_rng(1), 200))
    q = rot.matrix_to_quaternion(R)
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.allclose(rot.quaternion_to_matrix(q), R, atol=1e-9)
    assert np.allclose(rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(R)), R, atol=1e-9)
    scipy_q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    scipy_q *= np.where(scipy_q[:, :1] < 0, -1, 1)
    assert np.allclose(q, scipy_q, atol=1e-7)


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
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    rot.matrix_to_axis_angle(R).sum().backward()
    assert torch.all(torch.isfinite(R.grad))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 3\)"):
        rot.matrix_to_quaternion(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
        rot.rotation_6d_to_matrix(np.zeros(5))
