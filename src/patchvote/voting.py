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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from patchvote.geometry.se3 import invert, make_T

__all__ = ["votes", "ClusterConfig", "Cluster", "cluster_votes", "chordal_mean"]


def votes(T_g2l: np.ndarray, T_l2o: np.ndarray) -> np.ndarray:
    """Args: T_g2l (m, 4, 4) mm; T_l2o (m, 4, 4) mm (translation already scaled by r).
    Returns: P (m, 4, 4), the pose votes T_m2c."""
    return invert(T_l2o @ T_g2l)


@dataclass(frozen=True)
class ClusterConfig:
    """K: K-means seeds; iterations: Lloyd steps; tau_t: translation unit / D; tau_R: rotation unit,
    degrees; delta: merge distance (pose units); min_votes: smallest cluster kept; shift_steps:
    mean-shift steps refining each centre."""

    K: int = 24
    iterations: int = 6
    tau_t: float = 0.1
    tau_R: float = 15.0
    delta: float = 1.0
    min_votes: int = 2
    shift_steps: int = 3


@dataclass(frozen=True)
class Cluster:
    """T_m2c (4, 4) the cluster centre; support: votes within unit distance; members: their indices."""

    T_m2c: np.ndarray
    support: int
    members: np.ndarray


def chordal_mean(R: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of R (n, 3, 3). Returns: (3, 3)."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _embed(P: np.ndarray, diameter: float, cfg: ClusterConfig) -> np.ndarray:
    chord = 2 * np.sqrt(2) * np.sin(np.radians(cfg.tau_R) / 2)
    return np.concatenate([P[:, :3, 3] / (cfg.tau_t * diameter), P[:, :3, :3].reshape(-1, 9) / chord], axis=1)


def _centre(P: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return make_T(chordal_mean(P[idx, :3, :3]), P[idx, :3, 3].mean(axis=0))


def cluster_votes(P: np.ndarray, diameter: float, cfg: ClusterConfig, rng: np.random.Generator) -> list[Cluster]:
    """Aggregate pose votes into instance hypotheses.

    Args: P (m, 4, 4) votes T_m2c, mm; diameter D mm; cfg; rng seeded (K-means seeds).
    Returns: clusters sorted by decreasing support (several instances give several clusters).
    """
    m = len(P)
    if m == 0:
        return []
    x = _embed(P, diameter, cfg)
    seeds = rng.choice(m, size=min(cfg.K, m), replace=False)
    centres = x[seeds]
    for _ in range(cfg.iterations):  # Lloyd
        label = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        centres = np.stack([x[label == j].mean(0) if np.any(label == j) else centres[j] for j in range(len(centres))])
    poses = []
    for c in centres:  # mean-shift refinement on the votes within unit distance
        T = None
        for _ in range(cfg.shift_steps):
            near = np.nonzero(((x - c) ** 2).sum(-1) <= 1.0)[0]
            if len(near) == 0:
                break
            T = _centre(P, near)
            c = _embed(T[None], diameter, cfg)[0]
        if T is not None:
            poses.append((T, c))
    clusters: list[Cluster] = []
    for T, c in poses:
        members = np.nonzero(((x - c) ** 2).sum(-1) <= 1.0)[0]
        clusters.append(Cluster(T, len(members), members))
    clusters.sort(key=lambda cl: -cl.support)
    kept: list[Cluster] = []
    kept_x: list[np.ndarray] = []
    for cl in clusters:  # merge: a centre within delta of a better one is the same cluster
        cx = _embed(cl.T_m2c[None], diameter, cfg)[0]
        if cl.support < cfg.min_votes or any(((cx - k) ** 2).sum() < cfg.delta**2 for k in kept_x):
            continue
        kept.append(cl)
        kept_x.append(cx)
    return kept
