"""Rigid transforms as 4x4 float64 matrices. ``T_a2b`` maps points in frame a to frame b:
``p_b = R @ p_a + t``. Batched over leading dimensions."""
from __future__ import annotations

import numpy as np

__all__ = ["make_T", "invert", "compose", "transform_points", "split_T"]


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Args: R (..., 3, 3), t (..., 3) mm. Returns: T (..., 4, 4) float64."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(R.shape[:-2] + (3,))
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def split_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Args: T (..., 4, 4). Returns: R (..., 3, 3), t (..., 3)."""
    return T[..., :3, :3], T[..., :3, 3]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (R^T, -R^T t). Args/Returns: (..., 4, 4)."""
    R, t = split_T(np.asarray(T, dtype=np.float64))
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``compose(A, B, C) = A @ B @ C``: apply C first. Args/Returns: (..., 4, 4)."""
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = out @ T
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Args: T (4, 4) or (..., 4, 4), points (..., N, 3). Returns: (..., N, 3)."""
    R, t = split_T(np.asarray(T, dtype=np.float64))
    return points @ np.swapaxes(R, -1, -2) + t[..., None, :]
