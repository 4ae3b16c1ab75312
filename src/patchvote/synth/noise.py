"""A depth-sensor noise model in the spirit of a structured-light camera (Kinect v1 / LineMOD's sensor),
calibrated on real Kinect-v1 frames (LineMOD, IC-BIN; benchmarks/bench_sensor.py, docs/DECISIONS.md).

Applied to an exact rendered depth image, in this order:

1. Lateral noise: each pixel takes the depth of a neighbour offset by a rounded N(0, ``lateral_px``)
   shift, so depth edges become ragged.
2. Axial noise: N(0, sigma) with sigma growing quadratically with depth and with the angle theta
   between the surface normal and the viewing ray (Nguyen et al. 2012):
   ``sigma(z, theta) = sigma0_mm + sigma2_per_mm * (z - z0_mm)^2 + sigma_angle_mm * theta^2 / (pi/2 - theta)^2``.
   The defaults give 0.41 mm at 0.5 m, 0.76 mm at 1 m and 1.61 mm at 1.5 m facing the camera (fitted to
   the residuals of local planes on real tables at 0.5-1.2 m, quantisation included); theta is capped
   at 80 deg.
3. Quantisation in disparity ``d = fx * baseline / z`` to steps of ``disparity_step_px``, so the depth
   step grows as z^2 (~2.9 mm at 1 m for the defaults, as measured on the real frames).
4. Missing pixels (depth 0): the projector's shadow (surfaces a projector ``shadow_baseline_mm`` to the
   camera's right cannot see behind a nearer surface; the real frames, registered to the RGB camera,
   show shadows as narrow as a 25 mm offset rather than the 75 mm IR baseline), pixels next to depth
   discontinuities larger than ``edge_mm`` (with probability ``edge_drop``), grazing surfaces (dropped
   with a probability rising linearly from 0 at ``grazing_start_deg`` to 1 at ``grazing_max_deg``),
   random single-pixel dropouts (``dropout``; none by default: the real frames have none), and depth
   outside [``min_range_mm``, ``max_range_mm``].

Every stage is off when its parameter is 0 (the range limits: 0 and inf), so ``DepthNoise.preset("none")``
returns the depth unchanged.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy import special

from patchvote.errors import ConfigError
from patchvote.geometry.camera import check_K, pixel_rays

__all__ = ["DepthNoise", "apply_depth_noise", "PRESETS", "preset_parameters"]


# The angular term diverges at 90 degrees; surfaces this oblique are mostly dropped as grazing anyway.
_THETA_CAP_DEG = 80.0


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the structured-light noise model (see the module docstring). Lengths in mm."""

    sigma0_mm: float = 0.4
    sigma2_per_mm: float = 1.0e-6
    z0_mm: float = 400.0
    sigma_angle_mm: float = 0.1
    lateral_px: float = 0.2
    baseline_mm: float = 75.0
    disparity_step_px: float = 0.125
    projector_shadow: bool = True
    shadow_baseline_mm: float = 25.0
    edge_mm: float = 20.0
    edge_drop: float = 0.3
    grazing_start_deg: float = 75.0
    grazing_max_deg: float = 85.0
    dropout: float = 0.0
    min_range_mm: float = 250.0
    max_range_mm: float = 4000.0

    @classmethod
    def preset(cls, name: str) -> "DepthNoise":
        """``"none"`` (exact depth), ``"structured-light"`` (the defaults) or ``"structured-light-noisy"``.
        Raises ConfigError."""
        if name not in PRESETS:
            raise ConfigError(f"noise: unknown preset '{name}'; expected one of {sorted(PRESETS)}")
        return PRESETS[name]

    def sigma(self, z_mm: np.ndarray, theta_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial standard deviation, mm. Args: z_mm (...) depth; theta_rad (...) normal-to-ray angle."""
        theta = np.minimum(theta_rad, np.deg2rad(_THETA_CAP_DEG))
        return (self.sigma0_mm + self.sigma2_per_mm * (np.asarray(z_mm) - self.z0_mm) ** 2
                + self.sigma_angle_mm * theta**2 / (np.pi / 2 - theta) ** 2)


PRESETS = {
    "structured-light": DepthNoise(),
    # A worse sensor of the same kind, for frames the estimator's settings were not chosen on: twice the
    # axial noise, coarser disparity, more lateral jitter, ragged edges and 5 % pixel dropout.
    "structured-light-noisy": DepthNoise(sigma0_mm=0.8, sigma2_per_mm=2.0e-6, lateral_px=0.5, disparity_step_px=0.25,
                                         edge_drop=0.5, dropout=0.05),
    "none": DepthNoise(**{f.name: (np.inf if f.name == "max_range_mm" else type(f.default)(0))
                          for f in fields(DepthNoise)}),
}


def preset_parameters(name: str) -> dict:
    """The parameters of preset ``name`` (a dict of DepthNoise's fields): what the records of frames
    and trainings keep beside the name, since a preset may be re-tuned under its name."""
    return asdict(DepthNoise.preset(name))


def _rounded_normal(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """int32 samples of round(N(0, sigma)), truncated at 4 sigma, from one uniform draw each."""
    u = rng.random(shape, dtype=np.float32)
    out = np.zeros(shape, dtype=np.int32)
    for k in range(1, int(np.ceil(4 * sigma + 0.5)) + 1):
        p = np.float32(0.5 * special.erfc((k - 0.5) / (sigma * np.sqrt(2))))  # P(N(0, sigma) > k - 1/2)
        out += u > 1 - p
        out -= u < p
    return out


def _projector_shadow(z: np.ndarray, fx: float, baseline_mm: float) -> np.ndarray:
    """(H, W) bool: pixels the projector cannot light. The projector sits ``baseline_mm`` to the camera's
    right (+x), so a pixel u is lit at projector column ``u - fx * b / z``; along a row, a pixel is in
    shadow when a pixel to its right maps to the same or a smaller projector column (it is nearer)."""
    h, w = z.shape
    valid = z > 0
    fb = np.float32(fx * baseline_mm)
    p = np.arange(w, dtype=np.float32)[None, :] - np.where(valid, fb / np.where(valid, z, np.float32(1.0)), np.float32(0.0))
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
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    if noise == PRESETS["none"]:
        return z
    n = np.asarray(normals, dtype=np.float32)
    rays = pixel_rays(K, w, h)
    ray_len = np.sqrt(rays[..., 0] ** 2 + rays[..., 1] ** 2 + 1.0)
    dot = n[..., 0] * rays[..., 0] + n[..., 1] * rays[..., 1] + n[..., 2]
    n_len = np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2 + n[..., 2] ** 2)
    theta = np.arccos(np.clip(np.abs(dot) / np.maximum(n_len * ray_len, 1e-12), 0.0, 1.0))

    if noise.lateral_px > 0:
        shift = _rounded_normal((2, h, w), noise.lateral_px, rng)
        vv = np.clip(np.arange(h, dtype=np.int32)[:, None] + shift[0], 0, h - 1)
        uu = np.clip(np.arange(w, dtype=np.int32)[None, :] + shift[1], 0, w - 1)
        idx = vv * w + uu
        z, theta = z.ravel()[idx], theta.ravel()[idx]
    valid = z > 0

    sigma = noise.sigma(z, theta).astype(np.float32)
    if np.any(sigma > 0):
        z = np.where(valid, z + rng.standard_normal((h, w), dtype=np.float32) * sigma, np.float32(0.0))
        valid &= z > 0
    if noise.disparity_step_px > 0 and noise.baseline_mm > 0:
        fb = np.float32(K[0, 0] * noise.baseline_mm)
        step = np.float32(noise.disparity_step_px)
        disparity = np.round(fb / np.where(valid, z, np.float32(1.0)) / step) * step
        z = np.where(valid & (disparity > 0), fb / np.maximum(disparity, np.float32(1e-12)), np.float32(0.0))

    drop = z <= 0
    if noise.projector_shadow and noise.shadow_baseline_mm > 0:
        drop |= _projector_shadow(z, K[0, 0], noise.shadow_baseline_mm)
    if noise.edge_drop > 0:
        drop |= _depth_edges(z, noise.edge_mm) & (rng.random((h, w), dtype=np.float32) < noise.edge_drop)
    if noise.grazing_max_deg > 0:
        start, stop = np.deg2rad(noise.grazing_start_deg), np.deg2rad(noise.grazing_max_deg)
        p = np.clip((theta - start) / max(stop - start, 1e-9), 0.0, 1.0)
        drop |= rng.random((h, w), dtype=np.float32) < p
    if noise.dropout > 0:
        drop |= rng.random((h, w), dtype=np.float32) < noise.dropout
    drop |= (z < noise.min_range_mm) | (z > noise.max_range_mm)
    return np.where(drop, 0.0, z).astype(np.float32)
