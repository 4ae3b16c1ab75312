"""PU module (Patch Unification) and patch neighbourhoods.

*Patch Normalization* fixes a patch to n points by random up/down-sampling; *Patch Standardization*
builds its LPCF (``geometry.lrf``), giving ``T_g2l``. The frame is computed from all the points of the
r-ball (up to ``PCA_POINTS``), not from the n resampled ones: on noisy partial views that makes the
frames of nearby patches agree to a median 8 degrees instead of 43 (docs/DECISIONS.md). The network
input of a patch is its n points in its own LPCF, divided by r, so the network never sees the frame g
(camera or model) it came from.
Each patch's k neighbours are the k nearest other patch centres of the same cloud, with the WNFF
weights ``omega_i = 1 - dist(c_i, c_0) / D``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from patchvote.config import PatchConfig
from patchvote.geometry.lrf import local_frames
from patchvote.geometry.sampling import farthest_point_sampling, voxel_cells

__all__ = ["Patches", "cut_patches", "ball_samples", "occupied_voxels", "PCA_POINTS"]

# At most this many points of a ball enter its PCA frame (a random subset beyond).
PCA_POINTS = 256
# Centres x cloud points in one block of the ball search (float64 distances: 32 MB), at most this many centres.
_BLOCK = 1 << 22
_SLAB_CENTRES = 64


@dataclass(frozen=True)
class Patches:
    """The patches of one cloud and their neighbourhoods (frame g: camera or model), m kept patches.

    inputs (m, n, 3) float32: points in each patch's LPCF / r; T_g2l (m, 4, 4); centres (m, 3) mm:
    patch centroids in g; neighbours (m, k) int64: indices of each patch's k nearest patches (itself
    where fewer than k exist); omega (m, k) float32: WNFF weights of those neighbours; geometry
    (m, k, 9) float32: each neighbour's centroid / r and first and third axes, in the centre's LPCF;
    dropped: centres whose ball held too few points or whose frame was degenerate.
    """

    inputs: np.ndarray
    T_g2l: np.ndarray
    centres: np.ndarray
    neighbours: np.ndarray
    omega: np.ndarray
    geometry: np.ndarray
    dropped: int

    def __len__(self) -> int:
        return len(self.inputs)


def ball_samples(points: np.ndarray, centres: np.ndarray, r: float, limit: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``limit`` points of each r-ball: all of a smaller ball, a uniformly random subset of a
    larger one (the balls share one random order of the cloud, so a ball's first points in that order
    are a random subset of it). Args: points (N, 3) mm; centres (m, 3) mm; r mm.
    Returns: index (m, limit) int64 into points, its first ``min(size, limit)`` entries valid (0
    beyond), in random order; size (m,) int64, the points in each ball."""
    order = rng.permutation(len(points))
    mean = points.mean(axis=0)  # centred, the squared distances keep their precision
    p, c = points[order] - mean, centres - mean
    # |c - p|^2 <= r^2  <=>  |p|^2 - 2 c.p <= r^2 - |c|^2: one matrix product per block of centres.
    P = np.concatenate([p, (p * p).sum(axis=1, keepdims=True)], axis=1)
    C = np.concatenate([-2.0 * c, np.ones((len(c), 1))], axis=1)
    bound = r * r - (c * c).sum(axis=1)
    index, size = np.zeros((len(c), limit), np.int64), np.zeros(len(c), np.int64)
    # A block of centres near one another in x meets only the points of an x-slab of the cloud.
    by_x, centres_by_x = np.argsort(p[:, 0], kind="stable"), np.argsort(c[:, 0], kind="stable")
    x = p[by_x, 0]
    rows = max(1, min(_SLAB_CENTRES, _BLOCK // max(1, len(p))))
    slot = np.arange(limit)
    for s in range(0, len(c), rows):
        block = centres_by_x[s:s + rows]
        lo, hi = np.searchsorted(x, c[block, 0].min() - r, "left"), np.searchsorted(x, c[block, 0].max() + r, "right")
        slab = np.sort(by_x[lo:hi])  # in the cloud's random order
        inside = (C[block] @ P[slab].T) <= bound[block, None]
        flat = np.flatnonzero(inside)  # row-major: each ball's points in the cloud's random order
        n_in = inside.sum(axis=1)
        valid = slot < np.minimum(n_in, limit)[:, None]
        pos = np.where(valid, (np.cumsum(n_in) - n_in)[:, None] + slot, 0)
        index[block] = np.where(valid, order[slab[flat[pos] % len(slab)]] if len(flat) else 0, 0)
        size[block] = n_in
    return index, size


def occupied_voxels(points: np.ndarray, size: float) -> int:
    """How much surface a cloud shows, independent of its density: the number of cubic voxels of
    edge ``size`` mm holding at least one of ``points`` (N, 3) mm."""
    return voxel_cells(points, size)[1]


def cut_patches(points: np.ndarray, diameter: float, cfg: PatchConfig, rng: np.random.Generator,
                normals: np.ndarray | None = None, patches: int | None = None) -> Patches:
    """Sample patch centres by FPS, cut r-balls, normalise, standardise, find neighbourhoods.

    Args:
        points: (N, 3) mm cloud in frame g (an object segment in the camera frame, or a model).
        diameter: object diameter D, mm.
        cfg: patch parameters; ``patches`` overrides cfg.patches (m).
        rng: seeded generator (FPS start, resampling).
        normals: (N, 3) outward normals (model); None for a camera-frame cloud, whose patch normals
            are oriented toward the camera at the origin.
    Returns: Patches (possibly empty).
    """
    m = cfg.patches if patches is None else patches
    r = cfg.radius * diameter
    k, n = cfg.neighbours, cfg.points
    centre_idx = farthest_point_sampling(points, min(m, len(points)), start=int(rng.integers(len(points))))
    index, size = ball_samples(points, points[centre_idx], r, max(n, PCA_POINTS), rng)
    kept = size >= cfg.min_points
    index, count = index[kept], np.minimum(size[kept], index.shape[1])
    # Patch Normalization: a ball's first n points in random order, or all of them and random repeats.
    slot = np.arange(n)
    repeat = (rng.random((len(index), n)) * count[:, None]).astype(np.int64)
    sel = np.take_along_axis(index, np.where(slot < count[:, None], slot, repeat), axis=1)
    pca = index[:, :PCA_POINTS]
    weights = (np.arange(pca.shape[1]) < count[:, None]).astype(np.float64)
    ref = (weights[:, None] @ (normals[pca] if normals is not None else -points[pca]))[:, 0]
    if len(index):
        T, degenerate = local_frames(points[pca], ref, weights)
    else:
        T, degenerate = np.zeros((0, 4, 4)), np.zeros(0, bool)
    ok = ~degenerate
    sel, T = sel[ok], T[ok]
    dropped = m - int(ok.sum())
    R, t = T[:, :3, :3], T[:, :3, 3]
    inputs = (points[sel] @ R.transpose(0, 2, 1) + t[:, None]) / r
    centres = -np.einsum("mji,mj->mi", R, t)  # the LPCF origins (ball centroids) in g
    neighbours, omega, geometry = _neighbourhoods(centres, T, diameter, r, k)
    return Patches(inputs.astype(np.float32), T, centres, neighbours, omega, geometry, dropped)


def _neighbourhoods(centres: np.ndarray, T_g2l: np.ndarray, diameter: float, r: float, k: int):
    m = len(centres)
    if m == 0 or k == 0:
        return np.zeros((m, k), np.int64), np.zeros((m, k), np.float32), np.zeros((m, k, 9), np.float32)
    kk = min(k + 1, m)
    dist, idx = cKDTree(centres).query(centres, k=kk)
    dist, idx = dist.reshape(m, kk)[:, 1:], idx.reshape(m, kk)[:, 1:]
    if kk - 1 < k:  # too few patches: pad with the centre patch itself
        pad = k - (kk - 1)
        idx = np.concatenate([idx, np.repeat(np.arange(m)[:, None], pad, 1)], axis=1)
        dist = np.concatenate([dist, np.zeros((m, pad))], axis=1)
    omega = np.clip(1.0 - dist / diameter, 0.0, 1.0)
    R0 = T_g2l[:, :3, :3]
    pos = np.einsum("mij,mkj->mki", R0, centres[idx]) + T_g2l[:, None, :3, 3]
    axes = T_g2l[idx][:, :, :3, :3]  # rows e1, e2, e3 of each neighbour, in g
    e1 = np.einsum("mij,mkj->mki", R0, axes[:, :, 0])
    e3 = np.einsum("mij,mkj->mki", R0, axes[:, :, 2])
    geometry = np.concatenate([pos / r, e1, e3], axis=-1)
    return idx.astype(np.int64), omega.astype(np.float32), geometry.astype(np.float32)
