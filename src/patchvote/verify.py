"""Pose verification against the whole depth image: does the model, placed at a pose, look like what the
camera sees there? Batched over hypotheses, numpy only, any pose estimation method's output.

At each pose the model's camera-facing samples are projected into the image, cut into square cells of
``VerifyConfig.cell_px`` pixels, and a z-buffer keeps the model's nearest sample of each cell, depth z
(the model's own hidden side does not count). That sample is compared with the observed depth at its
pixel, or, where that lies behind it or is missing, with the observed depth nearest to z within one
pixel (a silhouette a fraction of a pixel off must not count against a right pose). With the
difference g = observed - z and tol = ``tolerance`` x D, each model cell inside the image is one of:

- *unseen*: no valid depth (finite, > 0) within a pixel;
- *agree*: |g| <= tol, the camera sees the model's surface where the pose puts it;
- *violation*: g > tol, the camera sees a surface behind the model's: the model would hide it (free
  space violated);
- *occluded*: g < -tol, something in front: an occluder, neither for nor against the pose.

With V model cells in the image, U unseen, A agreeing, X violated, O occluded and S = V - U:
``agree = A / S``, ``violation = X / S``, ``occluded = O / S`` (they sum to 1), ``explained =
A / (V - O) x F``: the share of the model surface the camera should see (not occluded) that it sees
where the model says, missing depth counting as not seen, F the share of the model's camera-facing
samples that fall inside the image (a pose mostly beyond the image's border has little to show for it). The score (the settings in ``VerifyConfig``)::

    score = explained * (1 - violation) ** violation_power * min(1, agree / min_agree) [* colour]

A right pose explains its surface and violates nothing; an occluded right pose keeps its score as long
as at least ``min_agree`` of what is seen agrees; a pose in front of the surface violates it; a pose
behind the surface, or in free space, agrees nowhere. The optional colour factor (``colour_tolerance``
> 0, an RGB image and model colours given) is the share of agreeing cells whose observed colour points
within that angle of the model's colour (RGB vectors: the angle ignores brightness, hence shading).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from patchvote.config import validate
from patchvote.errors import ConfigError, PatchvoteError
from patchvote.geometry.camera import check_K
from patchvote.geometry.mesh import Mesh, sample_surface

__all__ = ["FrameContext", "VerifyConfig", "VerifyModel", "Verification", "verify"]


@dataclass(frozen=True)
class VerifyConfig:
    """enabled: the back-end scores its poses with this verification instead of the depth consistency
    (``pipeline.PoseModel.depth_consistency``); cell_px: cell side, pixels; tolerance: depth agreement / D; violation_power: exponent k of
    (1 - violation); min_agree: the share of agreeing seen cells below which the score falls linearly
    (an occluded right pose keeps its score above it); colour_tolerance: degrees between the model's and
    the observed RGB vectors of an agreeing cell (0: no colour factor)."""

    enabled: bool = True
    cell_px: int = 4
    tolerance: float = 0.05
    violation_power: float = 2.0
    min_agree: float = 0.3
    colour_tolerance: float = 15.0

    def __post_init__(self):
        validate(self)
        if not (isinstance(self.cell_px, (int, np.integer)) and self.cell_px >= 1):
            raise ConfigError(f"verify: cell_px must be an integer >= 1, got {self.cell_px!r}")
        if not self.tolerance > 0:
            raise ConfigError(f"verify: tolerance must be > 0 (a fraction of the diameter), got {self.tolerance}")
        if self.violation_power < 0 or not 0 < self.min_agree <= 1:
            raise ConfigError(f"verify: expected violation_power >= 0 and 0 < min_agree <= 1, got "
                              f"{self.violation_power}, {self.min_agree}")
        if not 0 <= self.colour_tolerance < 180:
            raise ConfigError(f"verify: colour_tolerance must lie in [0, 180) degrees, got {self.colour_tolerance}")


class VerifyModel:
    """An object's surface samples prepared for verification, built once per object.

    Args: points (N, 3) mm and normals (N, 3) unit outward, model frame; diameter mm; colors (N, 3) RGB
    in [0, 1] or None. A cell the samples miss is not counted: the terms are shares over the cells that
    hold one, and a hidden camera-facing surface seen through such a hole counts as occluded. 3000
    samples (the estimator's ``model_points``) fill 80 % of the LM-O driller's cells at 0.8 m, all at 1.2 m.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, diameter: float, colors: np.ndarray | None = None):
        points = np.asarray(points, dtype=np.float32)
        normals = np.asarray(normals, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or normals.shape != points.shape:
            raise PatchvoteError(f"VerifyModel: expected points and normals of one shape (N, 3), N > 0, got "
                                 f"{points.shape} and {normals.shape}")
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
            raise PatchvoteError("VerifyModel: points or normals have non-finite entries")
        if not (np.isfinite(diameter) and diameter > 0):
            raise PatchvoteError(f"VerifyModel: diameter must be > 0 mm, got {diameter}")
        if colors is not None:
            colors = np.asarray(colors, dtype=np.float32)
            if colors.shape != points.shape:
                raise PatchvoteError(f"VerifyModel: colors must have the points' shape {points.shape}, got {colors.shape}")
        self.points, self.normals, self.diameter, self.colors = points, normals, float(diameter), colors
        self.n_dot_p = np.einsum("ij,ij->i", normals, points)

    @classmethod
    def from_mesh(cls, mesh: Mesh, diameter: float, samples: int, rng: np.random.Generator) -> "VerifyModel":
        """``samples`` area-uniform surface samples of ``mesh`` (``geometry.mesh.sample_surface``), each
        with the colour of its nearest vertex when the mesh has vertex colours."""
        points, normals = sample_surface(mesh, samples, rng)
        colors = None
        if mesh.vertex_colors is not None:
            colors = mesh.vertex_colors[cKDTree(mesh.vertices).query(points)[1]]
        return cls(points, normals, diameter, colors)


@dataclass(frozen=True)
class Verification:
    """The terms of each of H hypotheses (see the module docstring), each (H,) float64 in [0, 1]:
    score, agree, violation, occluded, explained; colour: the colour agreement, None when not measured;
    cells: (H,) int64, the model's visible cells inside the image (V); agreeing: per hypothesis, the
    image cells where the camera sees its surface (A), (A_h,) int64 flat indices, row x (W // cell_px +
    2) + column, one numbering for every object verified on the frame."""

    score: np.ndarray
    agree: np.ndarray
    violation: np.ndarray
    occluded: np.ndarray
    explained: np.ndarray
    colour: np.ndarray | None
    cells: np.ndarray
    agreeing: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class FrameContext:
    """The whole frame, for scoring hypotheses against it, checked when made and prepared once for every
    verification on it. depth (H, W) mm, 0 or non-finite = missing; K (3, 3); rgb (H, W, 3) uint8 or
    float in [0, 1], or None (only the colour factor uses it). Raises PatchvoteError for inputs of the
    wrong shape."""

    depth: np.ndarray
    K: np.ndarray
    rgb: np.ndarray | None = None

    def __post_init__(self):
        depth = np.asarray(self.depth)
        if depth.ndim != 2:
            raise PatchvoteError(f"frame: depth must be an (H, W) image in mm, got shape {depth.shape}")
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "K", check_K(self.K, depth.shape, where="frame: K"))
        if self.rgb is not None and np.shape(self.rgb) != depth.shape + (3,):
            raise PatchvoteError(f"frame: rgb must be (H, W, 3) like the depth image {depth.shape}, got {np.shape(self.rgb)}")

    @cached_property
    def observed(self) -> tuple[np.ndarray, np.ndarray]:
        """The depth image padded by a missing pixel all round (H + 2, W + 2) float32 with NaN where
        missing; and the least valid depth of each pixel's 3 x 3 neighbourhood (H, W) float32 mm, +inf
        where none."""
        z = np.where(np.isfinite(self.depth) & (self.depth > 0), self.depth, np.nan).astype(np.float32)
        padded = np.pad(z, 1, constant_values=np.nan)
        lo = np.where(np.isnan(padded), np.float32(np.inf), padded)
        lo = np.minimum(np.minimum(lo[:, :-2], lo[:, 1:-1]), lo[:, 2:])  # separable: rows, then columns
        return padded, np.minimum(np.minimum(lo[:-2], lo[1:-1]), lo[2:])

    @cached_property
    def colours(self) -> np.ndarray | None:
        """rgb as (H, W, 3) float32 in [0, 1], or None."""
        if self.rgb is None:
            return None
        rgb = np.asarray(self.rgb)
        return rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)


def _zbuffer(h: np.ndarray, row: np.ndarray, col: np.ndarray, z: np.ndarray, H: int) -> np.ndarray:
    """The nearest of the projected samples in each (hypothesis, cell). Args: h, row, col (M,) int64, the
    samples' hypothesis and cell; z (M,) float32 > 0 mm; H. Returns: the survivors' indices into the M,
    one per occupied (hypothesis, cell)."""
    # Each hypothesis gets its own window of cells, the bounding box of its samples, in one buffer.
    big = np.iinfo(np.int64).max
    r0, c0 = np.full(H, big), np.full(H, big)
    r1, c1 = np.full(H, -1), np.full(H, -1)
    np.minimum.at(r0, h, row), np.minimum.at(c0, h, col), np.maximum.at(r1, h, row), np.maximum.at(c1, h, col)
    width = np.maximum(c1 - c0 + 1, 0)
    offset = np.r_[0, np.cumsum(np.maximum(r1 - r0 + 1, 0) * width)]
    slot = offset[h] + (row - r0[h]) * width[h] + (col - c0[h])
    # The key orders by z (positive float32 bits order as the numbers do), then by position: a unique minimum.
    key = (z.view(np.int32).astype(np.int64) << 32) | np.arange(len(z), dtype=np.int64)
    best = np.full(offset[-1], big)
    np.minimum.at(best, slot, key)
    return best[best != big] & 0xFFFFFFFF


def verify(model: VerifyModel, T_m2c: np.ndarray, frame: FrameContext, config: VerifyConfig = VerifyConfig()) -> Verification:
    """Verify H pose hypotheses of one object against the whole frame (the module docstring says how).

    Args: model; T_m2c (H, 4, 4) mm; frame; config. Returns: Verification, each term (H,). Raises
    PatchvoteError for poses of the wrong shape.
    """
    T = np.asarray(T_m2c, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise PatchvoteError(f"verify: T_m2c must be (H, 4, 4) poses, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise PatchvoteError("verify: T_m2c has non-finite entries")
    H, depth, K, rgb = len(T), frame.depth, frame.K, frame.colours
    padded, lo_px = frame.observed
    R, t = T[:, :3, :3].astype(np.float32), T[:, :3, 3].astype(np.float32)

    # Camera-facing samples, n_c . p_c = n . p + n . (R^T t) < 0, and their camera coordinates, all
    # hypotheses in one matrix product each: (H, N).
    facing = model.n_dot_p + np.einsum("hji,hj->hi", R, t) @ model.normals.T < 0
    x, y, z = (R.transpose(1, 0, 2).reshape(3 * H, 3) @ model.points.T).reshape(3, H, len(model.points)) + t.T[..., None]
    fx, fy, cx, cy = (np.float32(k) for k in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * x / z + cx
        v = fy * y / z + cy
    img_h, img_w = depth.shape
    front = facing & (z > 1e-3)
    keep = np.flatnonzero(front & (u > -0.5) & (u < img_w - 0.5) & (v > -0.5) & (v < img_h - 0.5))
    in_view = np.bincount(keep // len(model.points), minlength=H) / np.maximum(front.sum(axis=1), 1)
    h, n = np.divmod(keep, len(model.points))
    z, u, v = z.ravel()[keep], u.ravel()[keep], v.ravel()[keep]
    scale = np.float32(1 / config.cell_px)
    row, col = ((v + 0.5) * scale).astype(np.int64), ((u + 0.5) * scale).astype(np.int64)  # > 0: truncation floors
    seen = _zbuffer(h, row, col, z, H)
    h, n, z = h[seen], n[seen], z[seen]
    pu, pv = np.round(u[seen]).astype(np.int64), np.round(v[seen]).astype(np.int64)

    # Each survivor against the observed depth at its pixel; where that lies behind it or is missing, against
    # the nearest to its own within one pixel (a silhouette a fraction of a pixel off must not violate).
    tol = np.float32(config.tolerance * model.diameter)
    gap = padded[pv + 1, pu + 1] - z
    lo = lo_px[pv, pu]
    look = np.flatnonzero(~(gap <= tol) & (lo <= z + tol))  # otherwise all 9 are behind, or none is valid
    d = np.stack([padded[pv[look] + 1 + dv, pu[look] + 1 + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 1) - z[look, None]
    gap[look] = np.take_along_axis(d, np.argmin(np.where(np.isnan(d), np.inf, np.abs(d)), axis=1)[:, None], 1)[:, 0]
    gap = np.where(np.isnan(gap), lo - z, gap)  # a missing pixel whose neighbours all lie behind
    has = np.isfinite(lo)
    agree = has & (np.abs(gap) <= tol)
    violated = has & (gap > tol)
    occluded = has & (gap < -tol)

    count = lambda m: np.bincount(h[m], minlength=H).astype(np.float64)  # noqa: E731
    share = lambda a, b: np.divide(a, b, out=np.zeros(H), where=b > 0)  # noqa: E731
    V, S, A, X, O = count(slice(None)), count(has), count(agree), count(violated), count(occluded)
    terms = dict(agree=share(A, S), violation=share(X, S), occluded=share(O, S), explained=share(A, V - O) * in_view)
    score = (terms["explained"] * (1 - terms["violation"]) ** config.violation_power
             * np.minimum(1.0, terms["agree"] / config.min_agree))
    colour = None
    if config.colour_tolerance > 0 and rgb is not None and model.colors is not None:
        observed = rgb[pv[agree], pu[agree]]
        expected = model.colors[n[agree]]
        cos = np.einsum("ij,ij->i", observed, expected) / np.maximum(
            np.linalg.norm(observed, axis=1) * np.linalg.norm(expected, axis=1), 1e-6)
        close = np.zeros(len(agree), bool)
        close[agree] = cos >= np.cos(np.radians(config.colour_tolerance))
        colour = share(count(close), A)
        score = score * colour
    # The survivors come in the order of their hypotheses (the z-buffer's slots are).
    flat = (row[seen] * (img_w // config.cell_px + 2) + col[seen])[agree]
    agreeing = tuple(np.split(flat, np.searchsorted(h[agree], np.arange(1, H))))
    return Verification(score, terms["agree"], terms["violation"], terms["occluded"], terms["explained"], colour,
                        V.astype(np.int64), agreeing)
