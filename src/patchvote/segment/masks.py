"""From a mask to an object cloud: the depth pixels under an object's mask, back-projected.

Erosion rule (applied before back-projection, on by default): a mask pixel is dropped when any pixel
within ``erode_px`` (Chebyshev distance, i.e. a (2e+1) x (2e+1) square) lies outside the mask or on a
depth discontinuity. A depth discontinuity is a pixel whose depth differs by more than
``depth_jump_mm`` from one of its 4 neighbours, both depths valid. This removes the pixels where a
mask and the depth image disagree most: mixed/ragged depth at silhouettes, background seen through a
slightly too large mask, and occluder edges. When the eroded mask keeps fewer than ``min_points``
valid depth pixels (small or thin objects), the uneroded mask is used.
"""
from __future__ import annotations

import cv2
import numpy as np

from patchvote.errors import ConfigError, EstimationError
from patchvote.geometry.camera import depth_to_cloud

__all__ = ["ERODE_PX", "DEPTH_JUMP_MM", "SCALE_LIMITS", "depth_discontinuities", "erode_mask", "object_cloud", "UNITS_HINT", "scale_mismatch",
           "check_scale", "target_cloud"]

ERODE_PX = 2
DEPTH_JUMP_MM = 20.0
SCALE_LIMITS = (1 / 30, 4.0)  # the extent a segment of one instance may have, in object diameters


def depth_discontinuities(depth: np.ndarray, depth_jump_mm: float = DEPTH_JUMP_MM) -> np.ndarray:
    """Args: depth (H, W) mm (0 or non-finite = missing). Returns: (H, W) bool, True on both sides of
    every jump larger than ``depth_jump_mm`` between 4-neighbours with valid depth."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0)
    out = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        jump = valid[tuple(a)] & valid[tuple(b)] & (np.abs(d[tuple(a)] - d[tuple(b)]) > depth_jump_mm)
        out[tuple(a)] |= jump
        out[tuple(b)] |= jump
    return out


def erode_mask(mask: np.ndarray, depth: np.ndarray, erode_px: int = ERODE_PX,
               depth_jump_mm: float = DEPTH_JUMP_MM) -> np.ndarray:
    """The module's erosion rule. Args: mask (H, W) bool; depth (H, W) mm; erode_px >= 0 (0: no
    erosion); depth_jump_mm > 0. Returns: (H, W) bool, a subset of ``mask``."""
    mask = np.asarray(mask, dtype=bool)
    if erode_px <= 0:
        return mask
    bad = (~mask | depth_discontinuities(depth, depth_jump_mm)).astype(np.uint8)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), dtype=np.uint8)
    # Beyond the image border nothing is "bad": an object cut by the border keeps its border pixels.
    bad = cv2.dilate(bad, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return mask & (bad == 0)


def object_cloud(depth: np.ndarray, K: np.ndarray, mask: np.ndarray, min_points: int = 1,
                 erode_px: int = ERODE_PX, depth_jump_mm: float = DEPTH_JUMP_MM) -> np.ndarray:
    """The object's points. Args: depth (H, W) mm; K (3, 3); mask (H, W) bool; min_points: fewer
    valid pixels raise; erode_px, depth_jump_mm: the erosion rule of this module (erode_px=0: off).
    Returns: (N, 3) mm, camera frame. Raises EstimationError with the reason."""
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != depth.shape:
        raise EstimationError(f"mask of shape {mask.shape} does not match the depth image {depth.shape}")
    if not mask.any():
        raise EstimationError("empty mask")
    if erode_px > 0:
        points = depth_to_cloud(depth, K, erode_mask(mask, depth, erode_px, depth_jump_mm))[0]
        if len(points) >= min_points:
            return points
    points = depth_to_cloud(depth, K, mask)[0]
    if len(points) < min_points:
        raise EstimationError(f"only {len(points)} valid depth pixels under the mask ({int(mask.sum())} px), "
                              f"at least {min_points} needed")
    return points


UNITS_HINT = "Is depth_scale right (depth PNG value x depth_scale = mm) and is the CAD model in mm?"


def scale_mismatch(cloud: np.ndarray, diameter: float, instances: int = 1) -> str | None:
    """Why no object of ``diameter`` mm can have this cloud's size, or None when one can: its robust
    extent (the diagonal of the box holding the middle 90 % of the points on each axis) below
    ``SCALE_LIMITS[0]`` x D, or above ``SCALE_LIMITS[1]`` x D x ``instances``."""
    lo, hi = np.percentile(np.asarray(cloud, dtype=np.float64), [5, 95], axis=0)
    extent = float(np.linalg.norm(hi - lo))
    small, large = SCALE_LIMITS[0] * diameter, SCALE_LIMITS[1] * diameter * max(1, instances)
    if small <= extent <= large:
        return None
    ratio, where = (extent / diameter, "far") if extent > large else (diameter / max(extent, 1e-9), "near")
    return (f"the object's depth points span {extent:.3g} mm but its CAD model's diameter is {diameter:.3g} mm: "
            f"the object would be about {ratio:.0f}x too {where} for its model")


def check_scale(cloud: np.ndarray, diameter: float, instances: int = 1) -> None:
    """Refuse a cloud no object of ``diameter`` mm can have (``scale_mismatch``): a depth in other
    units than the CAD model's (mm). Raises ConfigError saying by how much."""
    why = scale_mismatch(cloud, diameter, instances)
    if why:
        raise ConfigError(f"{why}. {UNITS_HINT}")


def target_cloud(depth: np.ndarray, K: np.ndarray, mask: np.ndarray, diameter: float | None, min_points: int = 1,
                 instances: int = 1) -> np.ndarray:
    """The cloud under one target's mask, as every estimator cuts it (``object_cloud``), checked against
    the object's size (``check_scale``; ``diameter`` None: not checked). Returns: (N, 3) mm. Raises
    EstimationError (too few points: the target gets no pose) or ConfigError (a size no depth in mm gives)."""
    cloud = object_cloud(depth, K, mask, min_points)
    if diameter is not None:
        check_scale(cloud, diameter, instances)
    return cloud
