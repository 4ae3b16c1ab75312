"""Votes and their aggregation (paper §3.3, "Votes Aggregating and Refinement").

Each centre patch i casts the pose vote ``P_i = inv(T_l2o^i @ T_g2l^i)``: the frame change g -> l
of Patch Standardization followed by the predicted l -> o, inverted to object -> camera (T_m2c).

Aggregation is K-means in pose space, as the paper, with one distance for rotation and translation:
a pose is embedded as ``(t / (tau_t D), vec(R) / chord(tau_R))``, so that a unit distance is a
translation of ``tau_t D`` or a rotation of ``tau_R`` (chordal distance ``2 sqrt(2) sin(angle / 2)``).
After Lloyd's iterations each centre is moved to the mean of the votes within unit distance (a few
mean-shift steps, so that the many outlying votes do not drag it); centres closer than delta are
merged; clusters with fewer than ``min_votes`` supporting votes are dropped. A centre's rotation is
the chordal mean (the nearest rotation to the mean matrix), never a component-wise average.
Votes may carry weights (a patch's M hypotheses share its unit weight by confidence): every mean is
then weighted, a cluster's support is the sum of its votes' weights, and the K seeds are drawn in
proportion to the weights (``weighted_seeds``; the paper draws them uniformly), so that in a whole scene
the few votes of an object's patches get seeds of their own rather than the clutter's many.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from patchvote.config import validate
from patchvote.errors import ConfigError
from patchvote.geometry.se3 import invert

__all__ = ["votes", "ClusterConfig", "Cluster", "cluster_votes", "chordal_mean"]


def votes(T_g2l: np.ndarray, T_l2o: np.ndarray) -> np.ndarray:
    """Args: T_g2l (m, 4, 4) mm; T_l2o (m, 4, 4) mm (translation already scaled by r).
    Returns: P (m, 4, 4), the pose votes T_m2c."""
    return invert(T_l2o @ T_g2l)


@dataclass(frozen=True)
class ClusterConfig:
    """K: K-means seeds; iterations: Lloyd steps; tau_t: translation unit / D; tau_R: rotation unit,
    degrees; delta: merge distance (pose units); min_votes: smallest support (summed vote weight) of
    a cluster kept; shift_steps: mean-shift steps refining each centre; weighted_seeds: the K-means
    seeds drawn in proportion to the votes' weights (off: uniformly, as the paper)."""

    K: int = 24
    iterations: int = 6
    tau_t: float = 0.1
    tau_R: float = 15.0
    delta: float = 1.0
    min_votes: float = 1.0
    shift_steps: int = 3
    weighted_seeds: bool = True

    def __post_init__(self):
        validate(self)
        if self.K < 1 or self.shift_steps < 1 or self.iterations < 0:
            raise ConfigError(f"cluster: expected K >= 1, shift_steps >= 1, iterations >= 0, got {self}")


@dataclass(frozen=True)
class Cluster:
    """T_m2c (4, 4) the cluster centre; support: the summed weight of the votes within unit distance
    (their number when unweighted); members: their indices."""

    T_m2c: np.ndarray
    support: float
    members: np.ndarray


def chordal_mean(R: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The rotation nearest (Frobenius) to the weighted mean of R (n, 3, 3); batched: weights (K, n)
    gives (K, 3, 3). Returns: (3, 3) or (K, 3, 3)."""
    M = R.mean(axis=0) if weights is None else np.einsum("kn,nij->kij", weights / weights.sum(1, keepdims=True), R)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U * np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)[..., None, :]
    return U @ Vt


def _embed(P: np.ndarray, diameter: float, cfg: ClusterConfig) -> np.ndarray:
    chord = 2 * np.sqrt(2) * np.sin(np.radians(cfg.tau_R) / 2)
    return np.concatenate([P[:, :3, 3] / (cfg.tau_t * diameter), P[:, :3, :3].reshape(-1, 9) / chord], axis=1)


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None]


def cluster_votes(P: np.ndarray, diameter: float, cfg: ClusterConfig, rng: np.random.Generator,
                  weights: np.ndarray | None = None, K: int | None = None) -> list[Cluster]:
    """Aggregate pose votes into instance hypotheses.

    Args: P (m, 4, 4) votes T_m2c, mm; diameter D mm; cfg; rng seeded (K-means seeds); weights (m,)
    non-negative (None: all 1); K: K-means seeds (None: cfg.K; more for a segment of many instances).
    Returns: clusters sorted by decreasing support (several instances give several clusters).
    """
    m = len(P)
    if m == 0:
        return []
    w = np.ones(m) if weights is None else np.asarray(weights, dtype=np.float64)
    x = _embed(P, diameter, cfg)
    seeds = np.nonzero(w > 0)[0]
    p = w[seeds] / w[seeds].sum() if cfg.weighted_seeds else None
    centres = x[rng.choice(seeds, size=min(K or cfg.K, len(seeds)), replace=False, p=p)]
    for _ in range(cfg.iterations):  # Lloyd
        label = _sq_dist(x, centres).argmin(1)
        onehot = np.eye(len(centres))[label] * w[:, None]  # (m, K)
        count = onehot.sum(0)
        centres = np.where(count[:, None] > 0, onehot.T @ x / np.maximum(count, 1e-12)[:, None], centres)
    for _ in range(cfg.shift_steps):  # mean shift: the proper pose mean of the votes within unit distance
        near = (_sq_dist(centres, x) <= 1.0) * w[None]  # (K, m)
        alive = near.sum(1) > 0
        if not alive.any():
            return []
        centres, near = centres[alive], near[alive]
        T = np.zeros((len(near), 4, 4))
        T[:, :3, :3] = chordal_mean(P[:, :3, :3], near)
        T[:, :3, 3] = near @ P[:, :3, 3] / near.sum(1, keepdims=True)
        T[:, 3, 3] = 1.0
        centres = _embed(T, diameter, cfg)
    members = _sq_dist(centres, x) <= 1.0
    support = members @ w
    kept: list[int] = []
    for j in np.argsort(-support, kind="stable"):  # merge: a centre within delta of a better one is the same cluster
        if support[j] < cfg.min_votes or any(((centres[j] - centres[k]) ** 2).sum() < cfg.delta**2 for k in kept):
            continue
        kept.append(j)
    return [Cluster(T[j], float(support[j]), np.nonzero(members[j])[0]) for j in kept]
