"""Pose errors of 6D object pose estimation, as the BOP toolkit defines them (``pose_error.py``).

Symbols as in the papers: an estimated pose (R_e (3, 3), t_e (3,) mm) and a ground-truth pose (R_g, t_g),
both model to camera; ``pts`` (N, 3) mm model points in the model frame; ``d`` the object diameter, mm;
K (3, 3) intrinsics; ``syms`` (S, 4, 4) symmetry transformations T_m2m of the model, identity first
(:meth:`patchvote.bop.io.ModelInfo.symmetry_transforms`, as bop_toolkit's ``get_symmetry_transformations``).

- ADD, ADD-S (``adi``): Hinterstoisser et al., ACCV 2012. ADD(-S) takes ADD-S for the objects that
  models_info.json marks symmetric (discrete or continuous symmetries), ADD otherwise.
- VSD: Hodan et al., ECCVW 2016 / ECCV 2018, "step" cost, BOP19 visibility (missing depth = visible).
- MSSD, MSPD: BOP Challenge 2019.

One deliberate difference from bop_toolkit: the depth images VSD compares are rendered by ray casting
(Open3D, :class:`patchvote.synth.render.Renderer`) through each pixel centre, where bop_toolkit
rasterises with OpenGL. Inside a silhouette both give the depth of the surface hit by that pixel's ray;
along the silhouette a boundary pixel can be covered by one renderer and not by the other.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from patchvote.geometry.se3 import make_T, transform_points
from patchvote.synth.render import Renderer

__all__ = ["add", "adi", "add_or_adi", "same_pose", "same_surface", "mssd", "mspd", "vsd", "vsd_from_distances", "depth_to_distance",
           "visibility_masks", "sphere_projections_overlap", "BOP19_THRESHOLDS"]

BOP19_THRESHOLDS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))  # 0.05, 0.10, ..., 0.50


def _posed(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return transform_points(make_T(R, t), np.asarray(pts, dtype=np.float64))


def add(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD: mean distance between the model points moved by the two poses. Returns mm."""
    return float(np.linalg.norm(_posed(R_e, t_e, pts) - _posed(R_g, t_g, pts), axis=1).mean())


def adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S: mean over the points in the ground-truth pose of the distance to the nearest point in the
    estimated pose (KD-tree). Returns mm."""
    dist, _ = cKDTree(_posed(R_e, t_e, pts)).query(_posed(R_g, t_g, pts), k=1)
    return float(dist.mean())


def add_or_adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray,
               symmetric: bool) -> float:
    """ADD(-S): ADD-S for a symmetric object, ADD otherwise. Returns mm."""
    return (adi if symmetric else add)(R_e, t_e, R_g, t_g, pts)


def same_pose(T_a: np.ndarray, T_b: np.ndarray, pts: np.ndarray, tolerance: float,
              syms: np.ndarray | None = None) -> bool:
    """Whether poses T_a and T_b (4, 4) are one: their ADD, the least over the symmetries ``syms``
    (S, 4, 4; None: none), below ``tolerance`` mm."""
    syms = np.eye(4)[None] if syms is None else np.asarray(syms, dtype=np.float64)
    d = np.linalg.norm(transform_points(T_a @ syms, pts) - transform_points(T_b, pts), axis=-1)
    return float(d.mean(axis=-1).min()) < tolerance


def same_surface(T_a: np.ndarray, T_b: np.ndarray, pts: np.ndarray, tolerance: float) -> bool:
    """Whether the surfaces of poses T_a and T_b (4, 4) coincide: ADD-S below ``tolerance`` mm (one
    instance, whatever its symmetries and near-symmetries)."""
    return adi(T_b[:3, :3], T_b[:3, 3], T_a[:3, :3], T_a[:3, 3], pts) < tolerance


def _symmetric_gt_points(R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """(S, N, 3): the model points in the ground-truth pose composed with each symmetry."""
    return transform_points(make_T(R_g, t_g) @ np.asarray(syms, dtype=np.float64), np.asarray(pts, dtype=np.float64))


def mssd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray,
         syms: np.ndarray) -> float:
    """MSSD: min over the symmetries of the max over the model points of the 3D distance. Returns mm."""
    diff = _posed(R_e, t_e, pts)[None] - _symmetric_gt_points(R_g, t_g, pts, syms)
    return float(np.linalg.norm(diff, axis=-1).max(axis=1).min())


def mspd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray, pts: np.ndarray,
         syms: np.ndarray) -> float:
    """MSPD: min over the symmetries of the max over the model points of the distance between their
    projections. Points must lie in front of the camera. Returns px."""
    K = np.asarray(K, dtype=np.float64)
    p_e = _posed(R_e, t_e, pts) @ K.T
    p_g = _symmetric_gt_points(R_g, t_g, pts, syms) @ K.T
    diff = p_e[None, :, :2] / p_e[None, :, 2:] - p_g[..., :2] / p_g[..., 2:]
    return float(np.linalg.norm(diff, axis=-1).max(axis=1).min())


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (H, W) mm, 0 = none -> distance image (H, W) float64 mm: the distance of each pixel's
    3D point from the camera centre, 0 where the depth is 0."""
    h, w = depth.shape
    x = (np.arange(w) - K[0, 2]) / K[0, 0]
    y = (np.arange(h) - K[1, 2]) / K[1, 1]
    return np.asarray(depth, dtype=np.float64) * np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    # BOP19 mode: visible where the model is at most delta behind the scene, or the scene has no depth.
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)


def visibility_masks(dist_test: np.ndarray, dist_gt: np.ndarray, dist_est: np.ndarray,
                     delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Visible surface masks (H, W) bool of the model in the ground-truth and the estimated pose, from
    distance images mm (bop_toolkit ``visib_mode='bop19'``). The estimate's mask also holds the pixels
    of the ground truth's visible mask that it covers (Hodan et al. 2016, eq. 14)."""
    visib_gt = _visible(dist_test, dist_gt, delta)
    visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    return visib_gt, visib_est


def vsd_from_distances(dist_test: np.ndarray, dist_gt: np.ndarray, dist_est: np.ndarray, delta: float,
                       taus: tuple[float, ...], diameter: float) -> np.ndarray:
    """VSD from distance images (H, W) mm of the scene and of the model rendered alone in the
    ground-truth and the estimated pose. taus: misalignment tolerances as fractions of ``diameter`` mm.
    Returns: (len(taus),) errors in [0, 1]; all 1 when neither pose shows a visible pixel."""
    visib_gt, visib_est = visibility_masks(dist_test, dist_gt, dist_est, delta)
    inter, union = visib_gt & visib_est, visib_gt | visib_est
    n_union = int(union.sum())
    if n_union == 0:
        return np.ones(len(taus))
    n_complement = n_union - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    return np.array([(int((dists >= tau).sum()) + n_complement) / n_union for tau in taus])


def vsd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, depth_test: np.ndarray,
        K: np.ndarray, renderer: Renderer, obj_id: int, diameter: float, delta: float = 15.0,
        taus: tuple[float, ...] = BOP19_THRESHOLDS) -> np.ndarray:
    """VSD (Visible Surface Discrepancy), step cost, tolerances relative to the diameter (BOP19).

    Args: depth_test (H, W) mm scene depth, 0 = missing; renderer holding the model under ``obj_id``;
    diameter mm; delta mm visibility tolerance; taus fractions of the diameter.
    Returns: (len(taus),) errors in [0, 1].
    """
    h, w = depth_test.shape
    dist_test = depth_to_distance(depth_test, K)
    dist_gt, dist_est = (depth_to_distance(renderer.render(K, w, h, [(obj_id, make_T(R, t))]).depth, K)
                         for R, t in ((R_g, t_g), (R_e, t_e)))
    return vsd_from_distances(dist_test, dist_gt, dist_est, delta, taus, diameter)


def sphere_projections_overlap(radius: float, t_e: np.ndarray, t_g: np.ndarray) -> bool:
    """bop_toolkit's test whether the projections of the bounding spheres of the two poses overlap
    (approximated); VSD is 1 where they do not."""
    if t_e[2] == 0 or t_g[2] == 0:
        return False
    return bool(np.linalg.norm(t_e[:2] / t_e[2] - t_g[:2] / t_g[2]) < radius * (1 / t_e[2] + 1 / t_g[2]))
