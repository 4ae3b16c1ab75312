"""Near-symmetries of a model: rotations about its centroid that move it far (ADD) but map its surface
almost onto itself (ADD-S). A flat part upside down or a turned shaft fits a partial view nearly as
well as the truth; the estimator tries them as alternative hypotheses."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

__all__ = ["near_symmetries"]


def _candidates(axes: np.ndarray, directions: int = 300, steps: int = 12) -> np.ndarray:
    """Half turns about ``directions`` axes spread over a hemisphere, and turns by multiples of
    360 / ``steps`` degrees about each of ``axes`` (3, 3). Returns: rotations (C, 3, 3)."""
    i = np.arange(directions) + 0.5
    polar, azimuth = np.arccos(1 - i / directions), np.pi * (1 + 5**0.5) * i
    hemisphere = np.c_[np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    turns = [k * 2 * np.pi / steps * a for a in axes for k in range(1, steps)]
    return Rotation.from_rotvec(np.r_[np.pi * hemisphere, turns]).as_matrix()


def near_symmetries(surface: np.ndarray, diameter: float, tolerance: float, count: int,
                    symmetries: np.ndarray | None = None, samples: int = 500) -> np.ndarray:
    """Up to ``count`` transforms S (model frame) such that ``samples`` of the dense surface points
    ``surface`` (N, 3) mm moved by S lie within ``tolerance`` x diameter of the surface on average
    (ADD-S) while their ADD is at least 0.1 x diameter; the best first, each at least 0.1 x diameter
    (ADD) from those before and from the model's declared ``symmetries`` (S, 4, 4; they are the same
    pose). Rotations are half turns about 300 axes and twelfth turns about the principal axes, all
    through the centroid. Returns: (K, 4, 4), K <= count."""
    if count <= 0:
        return np.zeros((0, 4, 4))
    centre = surface.mean(axis=0)
    _, _, axes = np.linalg.svd(surface - centre, full_matrices=False)
    points = surface[:: max(1, len(surface) // samples)]
    q = points - centre
    R = _candidates(axes)
    moved = np.einsum("cij,nj->cni", R, q)  # (C, n, 3)
    adds = cKDTree(surface - centre).query(moved.reshape(-1, 3))[0].reshape(len(R), -1).mean(1) / diameter
    far = 0.1 * diameter
    taken = [] if symmetries is None else [points @ S[:3, :3].T + S[:3, 3] - centre for S in symmetries]
    out = []
    for c in np.argsort(adds):
        if adds[c] > tolerance or len(out) >= count:
            break
        if all(np.linalg.norm(moved[c] - t, axis=1).mean() >= far for t in [q, *taken]):
            taken.append(moved[c])
            S = np.eye(4)
            S[:3, :3], S[:3, 3] = R[c], centre - R[c] @ centre
            out.append(S)
    return np.array(out).reshape(-1, 4, 4)
