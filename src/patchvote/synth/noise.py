"""A depth-sensor noise model in the spirit of a structured-light camera (Kinect v1 / LineMOD's sensor).

Applied to an exact rendered depth image, in this order:

1. Lateral noise: each pixel takes the depth of a neighbour offset by a rounded N(0, ``lateral_px``)
   shift, so depth edges become ragged.
2. Axial noise: N(0, sigma) with sigma growing quadratically with depth and with the angle theta
   between the surface normal and the viewing ray (Nguyen et al. 2012):
   ``sigma(z, theta) = sigma0_mm + sigma2_per_mm * (z - z0_mm)^2 + sigma_angle_mm * theta^2 / (pi/2 - theta)^2``.
   The defaults give ~1 mm at 0.5 m and ~4 mm at 1.5 m facing the camera; theta is capped at 80 deg.
3. Quantisation in disparity ``d = fx * baseline / z`` to steps of ``disparity_step_px``, so the depth
   step grows as z^2 (~2.9 mm at 1 m for the defaults).
4. Missing pixels (depth 0): the projector's shadow (surfaces the projector, ``baseline_mm`` to the
   camera's right, cannot see behind a nearer surface), pixels next to depth discontinuities larger
   than ``edge_mm`` (with probability ``edge_drop``), grazing surfaces (dropped with a probability
   rising linearly from 0 at ``grazing_start_deg`` to 1 at ``grazing_max_deg``), random single-pixel
   dropouts (``dropout``), and depth outside [``min_range_mm``, ``max_range_mm``].

Every stage is off when its parameter is 0 (the range limits: 0 and inf), so ``DepthNoise.preset("none")``
returns the depth unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from patchvote.errors import ConfigError
from patchvote.geometry.camera import check_K

__all__ = ["DepthNoise", "apply_depth_noise", "PRESETS"]


# The angular term diverges at 90 degrees; surfaces this oblique are mostly dropped as grazing anyway.
_THETA_CAP_DEG = 80.0


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the structured-light noise model (see the module docstring). Lengths in mm."""

    sigma0_mm: float = 0.9
    sigma2_per_mm: float = 2.5e-6
    z0_mm: float = 400.0
    sigma_angle_mm: float = 0.1
    lateral_px: float = 0.4
    baseline_mm: float = 75.0
    disparity_step_px: float = 0.125
    projector_shadow: bool = True
    edge_mm: float = 20.0
    edge_drop: float = 0.5
    grazing_start_deg: float = 75.0
    grazing_max_deg: float = 85.0
    dropout: float = 0.002
    min_range_mm: float = 250.0
    max_range_mm: float = 4000.0

    @classmethod
    def preset(cls, name: str) -> "DepthNoise":
        """``"none"`` (exact depth) or ``"structured-light"`` (the defaults). Raises ConfigError."""
        if name not in PRESETS:
            raise ConfigError(f"noise: unknown preset '{name}'; expected one of {sorted(PRESETS)}")
        return PRESETS[name]

    def sigma(self, z_mm: np.ndarray, theta_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial standard deviation, mm. Args: z_mm (...) depth; theta_rad (...) normal-to-ray angle."""
        theta = np.minimum(np.asarray(theta_rad, dtype=np.float64), np.deg2rad(_THETA_CAP_DEG))
        return (self.sigma0_mm + self.sigma2_per_mm * (np.asarray(z_mm, dtype=np.float64) - self.z0_mm) ** 2
                + self.sigma_angle_mm * theta**2 / (np.pi / 2 - theta) ** 2)


PRESETS = {
    "structured-light": DepthNoise(),
    "none": DepthNoise(**{f.name: (np.inf if f.name == "max_range_mm" else type(f.default)(0))
                          for f in fields(DepthNoise)}),
}


def _ray_directions(K: np.ndarray, h: int, w: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _projector_shadow(z: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """(H, W) bool: pixels the projector cannot light. The projector sits ``baseline_mm`` to the camera's
    right (+x), so a pixel u is lit at projector column ``u - fx * b / z``; along a row, a pixel is in
    shadow when a pixel to its right maps to the same or a smaller projector column (it is nearer)."""
    h, w = z.shape
    valid = z > 0
    p = np.arange(w, dtype=np.float64)[None, :] - np.where(valid, fx * baseline_mm / np.where(valid, z, 1.0), 0.0)
    # Minimum projector column over the pixels strictly to the right of each pixel.
    right_min = np.minimum.accumulate(p[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([right_min[:, 1:], np.full((h, 1), np.inf)], axis=1)
    return valid & (right_min <= p - 0.5)


def _depth_edges(z: np.ndarray, edge_mm: float) -> np.ndarray:
    """(H, W) bool: pixels with a 4-neighbour differing by more than ``edge_mm`` (a missing neighbour
    counts as a discontinuity)."""
    edge = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        d = np.abs(np.diff(z, axis=axis)) > edge_mm
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        edge[tuple(lo)] |= d
        edge[tuple(hi)] |= d
    return edge & (z > 0)


def apply_depth_noise(depth: np.ndarray, normals: np.ndarray, K: np.ndarray, noise: DepthNoise,
                      rng: np.random.Generator) -> np.ndarray:
    """Simulate the sensor on an exact depth image.

    Args:
        depth: (H, W) float mm, 0 = no surface.
        normals: (H, W, 3) surface normals, camera frame (any sign; only the angle to the ray is used).
        K: (3, 3) intrinsics.
        noise: the model's parameters.
        rng: seeded generator (the only source of randomness).
    Returns: (H, W) float32 mm, 0 = missing.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ConfigError(f"depth: expected an (H, W) image, got shape {depth.shape}")
    h, w = depth.shape
    if np.shape(normals) != (h, w, 3):
        raise ConfigError(f"normals: expected shape {(h, w, 3)}, got {np.shape(normals)}")
    K = check_K(K)
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    if noise == PRESETS["none"]:
        return z.astype(np.float32)
    n = np.asarray(normals, dtype=np.float64)

    if noise.lateral_px > 0:
        dv, du = np.rint(rng.normal(0.0, noise.lateral_px, size=(2, h, w))).astype(np.int64)
        vv = np.clip(np.arange(h)[:, None] + dv, 0, h - 1)
        uu = np.clip(np.arange(w)[None, :] + du, 0, w - 1)
        z, n = z[vv, uu], n[vv, uu]
    valid = z > 0

    rays = _ray_directions(K, h, w)
    cos = np.abs((n * rays).sum(-1)) / np.maximum(np.linalg.norm(n, axis=-1), 1e-12)
    theta = np.arccos(np.clip(cos, 0.0, 1.0))
    sigma = noise.sigma(z, theta)
    if np.any(sigma > 0):
        z = np.where(valid, z + rng.normal(0.0, 1.0, size=(h, w)) * sigma, 0.0)
        valid &= z > 0
    if noise.disparity_step_px > 0 and noise.baseline_mm > 0:
        fb = K[0, 0] * noise.baseline_mm
        disparity = np.round(fb / np.where(valid, z, 1.0) / noise.disparity_step_px) * noise.disparity_step_px
        z = np.where(valid & (disparity > 0), fb / np.maximum(disparity, 1e-12), 0.0)

    drop = z <= 0
    if noise.projector_shadow and noise.baseline_mm > 0:
        drop |= _projector_shadow(z, K[0, 0], noise.baseline_mm)
    if noise.edge_drop > 0:
        drop |= _depth_edges(z, noise.edge_mm) & (rng.random((h, w)) < noise.edge_drop)
    if noise.grazing_max_deg > 0:
        start, stop = np.deg2rad(noise.grazing_start_deg), np.deg2rad(noise.grazing_max_deg)
        p = np.clip((theta - start) / max(stop - start, 1e-9), 0.0, 1.0)
        drop |= rng.random((h, w)) < p
    if noise.dropout > 0:
        drop |= rng.random((h, w)) < noise.dropout
    drop |= (z < noise.min_range_mm) | (z > noise.max_range_mm)
    return np.where(drop, 0.0, z).astype(np.float32)
