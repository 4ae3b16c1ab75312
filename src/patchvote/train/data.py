"""Training patches from the CAD model alone.

Two sources (DataConfig.source):
- 'model', as the paper: FPS centres on the complete mesh, r-ball patches, k nearest patches; frame
  g is the model frame, so the ground truth is ``T_l2o = inv(T_g2l)``.
- 'views': the model rendered from random viewpoints with the sensor noise of ``synth``, its visible
  cloud cut into patches exactly as a test segment is; ground truth from the render pose,
  ``T_l2o = T_c2m @ inv(T_g2l)``. This closes the complete-model / one-visible-side domain gap.
A batch is a spatially coherent group of neighbourhoods (one view, or one region of the model), so
each patch's backbone feature is computed once and shared.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.cluster.vq import kmeans2
from scipy.spatial.transform import Rotation

from patchvote.config import Config
from patchvote.geometry.camera import LM_K, depth_to_cloud
from patchvote.geometry.camera import LM_SIZE as IMAGE_SIZE
from patchvote.geometry.mesh import Mesh, sample_surface
from patchvote.geometry.se3 import invert, make_T
from patchvote.patches import Patches, cut_patches
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.render import Renderer

__all__ = ["Batch", "ViewCloud", "render_views", "view_batch", "model_batches", "LM_K", "IMAGE_SIZE"]


@dataclass(frozen=True)
class Batch:
    """One step's input and ground truth (torch). points (P, n, 3); centres (B,); neighbours (B, k);
    omega (B, k); geometry (B, k, 9); T_l2o (B, 4, 4) ground truth, translation in units of r;
    T_g2l (B, 4, 4) mm; T_m2c (4, 4) mm, the object's pose in frame g."""

    points: torch.Tensor
    centres: torch.Tensor
    neighbours: torch.Tensor
    omega: torch.Tensor
    geometry: torch.Tensor
    T_l2o: torch.Tensor
    T_g2l: torch.Tensor
    T_m2c: torch.Tensor

    def __len__(self) -> int:
        return len(self.centres)


@dataclass(frozen=True)
class ViewCloud:
    """A rendered, noisy view of the model: points (N, 3) mm camera frame; T_m2c (4, 4)."""

    points: np.ndarray
    T_m2c: np.ndarray


def _batch(p: Patches, centres: np.ndarray, T_m2c: np.ndarray, r: float) -> Batch:
    """Neighbourhoods of ``centres`` (indices into p), keeping only the patches they use."""
    used, inverse = np.unique(np.concatenate([centres, p.neighbours[centres].reshape(-1)]), return_inverse=True)
    c_idx, n_idx = inverse[: len(centres)], inverse[len(centres):].reshape(len(centres), -1)
    T_g2l = p.T_g2l[centres]
    T_l2o = invert(T_m2c) @ invert(T_g2l)
    T_l2o[:, :3, 3] /= r
    f = lambda a, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)
    return Batch(f(p.inputs[used]), f(c_idx, torch.int64), f(n_idx, torch.int64), f(p.omega[centres]),
                 f(p.geometry[centres]), f(T_l2o), f(T_g2l, torch.float64), f(T_m2c, torch.float64))


def random_pose(rng: np.random.Generator, distance_mm: tuple[float, float], K: np.ndarray = LM_K,
                size: tuple[int, int] = IMAGE_SIZE, margin: float = 0.15) -> np.ndarray:
    """A uniformly random rotation at a random depth, its origin projecting inside the image's
    central part. Returns: T_m2c (4, 4) mm."""
    R = Rotation.random(random_state=rng).as_matrix()
    z = rng.uniform(*distance_mm)
    u = rng.uniform(margin, 1 - margin) * size[0]
    v = rng.uniform(margin, 1 - margin) * size[1]
    t = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    return make_T(R, t)


def render_views(mesh: Mesh, cfg: Config, count: int, rng: np.random.Generator) -> list[ViewCloud]:
    """Render ``count`` noisy views of ``mesh`` at random poses; views showing too few points for one
    patch are redrawn. Returns: the visible clouds with their poses."""
    renderer = Renderer({0: mesh})
    noise = DepthNoise.preset(cfg.data.noise)
    views: list[ViewCloud] = []
    while len(views) < count:
        T = random_pose(rng, cfg.data.distance_mm)
        rend = renderer.render(LM_K, *IMAGE_SIZE, [(0, T)])
        depth = apply_depth_noise(rend.depth, rend.normals, LM_K, noise, rng)
        points = depth_to_cloud(depth, LM_K, rend.visible == 0)[0]
        if len(points) >= 4 * cfg.patch.points:
            views.append(ViewCloud(points, T))
    return views


def occlude(points: np.ndarray, max_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Remove up to ``max_fraction`` of the points on one side of a random plane (an occluder)."""
    if max_fraction <= 0:
        return points
    direction = rng.normal(size=3)
    s = points @ direction
    cut = np.quantile(s, rng.uniform(0, max_fraction))
    return points[s >= cut]


def view_batch(view: ViewCloud, diameter: float, cfg: Config, rng: np.random.Generator) -> Batch | None:
    """Cut one view into patches as a test segment is cut (after a random occlusion); None if no
    patch survives."""
    points = occlude(view.points, cfg.data.occlusion, rng)
    p = cut_patches(points, diameter, cfg.patch, rng)
    if len(p) == 0:
        return None
    return _batch(p, np.arange(len(p)), view.T_m2c, cfg.patch.radius * diameter)


def model_patches(mesh: Mesh, diameter: float, cfg: Config, rng: np.random.Generator) -> Patches:
    """The paper's training patches: ``cfg.data.model_patches`` FPS centres on a dense surface
    sampling, r-ball patches with outward normals, k nearest patches."""
    points, normals = sample_surface(mesh, max(40 * cfg.data.model_patches, 50_000), rng)
    return cut_patches(points, diameter, cfg.patch, rng, normals=normals, patches=cfg.data.model_patches)


def model_batches(p: Patches, centres: np.ndarray, r: float, batch: int, rng: np.random.Generator) -> list[Batch]:
    """Spatially coherent batches of about ``batch`` neighbourhoods (k-means groups of the listed
    centres of model patches ``p``); r: patch radius, mm."""
    groups = max(1, len(centres) // batch)
    _, label = kmeans2(p.centres[centres], groups, minit="++", seed=rng)
    out = []
    for g in rng.permutation(groups):
        sel = centres[label == g]
        if len(sel):
            out.append(_batch(p, sel, np.eye(4), r))
    return out
