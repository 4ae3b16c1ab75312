"""Rotations, batched, for numpy arrays and torch tensors alike: the network's two output
representations to matrices, and the angle of a rotation.

Conventions, stated once: rotation matrices act on column vectors (``p' = R @ p``); an axis-angle
(rotation vector) is ``angle * axis`` in radians; the 6D-continuous representation (Zhou et al. 2019)
is the first two *columns* of ``R`` stacked as ``(r11, r21, r31, r12, r22, r32)``.

Every function takes ``(..., k)`` inputs and returns the same batch shape. A numpy input gives a numpy
output (computed in float64); a torch input stays a torch tensor with its dtype, device and gradient.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = ["axis_angle_to_matrix", "rotation_6d_to_matrix", "rotation_angle"]

_EPS = 1e-8


def _numpy_or_torch(*trailing: int):
    """Run a torch implementation on numpy input too, after checking the trailing shape."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(x, *args, **kwargs):
            shape = tuple(x.shape)
            if shape[len(shape) - len(trailing):] != trailing:
                dims = ", ".join(map(str, trailing))
                raise ValueError(f"{fn.__name__}: expected shape (..., {dims}), got {shape}")
            if isinstance(x, torch.Tensor):
                return fn(x, *args, **kwargs)
            return fn(torch.as_tensor(np.asarray(x, dtype=np.float64)), *args, **kwargs).numpy()

        return inner

    return wrap


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z], dim=-1
    ).reshape(v.shape[:-1] + (3, 3))


@_numpy_or_torch(3)
def axis_angle_to_matrix(axis_angle):
    """Rodrigues' formula. Args: axis_angle (..., 3), radians. Returns: (..., 3, 3)."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2.clamp_min(_EPS**2))
    small = theta2 < 1e-8
    # sin(t)/t and (1-cos t)/t^2 with their Taylor series near zero (keeps gradients finite).
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(_EPS**2))
    K = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand(K.shape)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


@_numpy_or_torch(6)
def rotation_6d_to_matrix(d6):
    """Gram-Schmidt on two predicted columns. Args: d6 (..., 6). Returns: (..., 3, 3)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


@_numpy_or_torch(3, 3)
def rotation_angle(matrix):
    """Angle of a relative rotation (e.g. ``R_a.T @ R_b``). Args: (..., 3, 3). Returns: (...) radians."""
    cos = ((matrix[..., 0, 0] + matrix[..., 1, 1] + matrix[..., 2, 2]) - 1) / 2
    return torch.arccos(cos.clamp(-1.0, 1.0))
