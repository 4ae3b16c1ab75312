"""Patch Standardization: the PCA local patch coordinate frame (LPCF) of a patch, ``T_g2l``.

Sign rule (deterministic, equivariant): axes sorted by decreasing eigenvalue; the third axis (the
patch normal) points along the patch's reference normal (outward on a model, toward the camera in a
scene); the first axis points where the third moment of the points' projections is positive; the
second is ``e3 x e1``, so the frame is right-handed. The origin is the patch centroid. In the LPCF a
patch point is ``p_l = R_g2l (p_g - centroid)``, the rows of ``R_g2l`` being ``e1, e2, e3``.
"""
from __future__ import annotations

import numpy as np

from patchvote.geometry.se3 import make_T

__all__ = ["local_frames", "DEGENERATE_RATIO"]

# A patch whose two largest (or two smallest) eigenvalues are this close has an unstable frame.
DEGENERATE_RATIO = 1.05


def local_frames(patches: np.ndarray, normals: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PCA frames of a batch of patches.

    Args:
        patches: (M, n, 3) points of each patch, mm, in frame g.
        normals: (M, 3) reference normal of each patch (need not be unit), frame g.
        weights: (M, n) point weights (0 for padding, so that patches of different sizes share one
            array); None: all points count equally.
    Returns:
        T_g2l: (M, 4, 4) float64, frame g to each patch's LPCF.
        degenerate: (M,) bool, patches whose frame is ill-defined (near-equal eigenvalues, a
            vanishing third moment, or a normal reference orthogonal to the patch normal).
    """
    patches = np.asarray(patches, dtype=np.float64)
    if patches.ndim != 3 or patches.shape[-1] != 3:
        raise ValueError(f"local_frames: expected patches of shape (M, n, 3), got {patches.shape}")
    w = np.ones(patches.shape[:2]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=1, keepdims=True)
    centroid = (w[:, None] @ patches)[:, 0]
    X = patches - centroid[:, None]
    cov = (X * w[..., None]).transpose(0, 2, 1) @ X
    evals, evecs = np.linalg.eigh(cov)  # ascending
    e1, e3 = evecs[:, :, 2], evecs[:, :, 0]
    facing = np.einsum("mi,mi->m", e3, normals)
    e3 = e3 * np.where(facing < 0, -1.0, 1.0)[:, None]
    third = np.einsum("mn,mn->m", w, (X @ e1[:, :, None])[..., 0] ** 3)
    e1 = e1 * np.where(third < 0, -1.0, 1.0)[:, None]
    e2 = np.cross(e3, e1)
    R = np.stack([e1, e2, e3], axis=1)
    T = make_T(R, -np.einsum("mij,mj->mi", R, centroid))
    lam = np.maximum(evals, 1e-12)
    scale = np.sqrt(lam[:, 2])
    degenerate = (
        (lam[:, 2] / lam[:, 1] < DEGENERATE_RATIO)
        | (lam[:, 1] / lam[:, 0] < DEGENERATE_RATIO)
        | (np.abs(third) < 1e-3 * scale**3)
        | (np.abs(facing) < 1e-3 * np.linalg.norm(normals, axis=1))
    )
    return T, degenerate
