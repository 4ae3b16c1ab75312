"""Masks from the scene itself, for any object: the dominant support plane (a table, a bin's floor) and
the connected groups of points standing on it.

1. The valid depth pixels are back-projected (mm, camera frame); RANSAC (``ransac_plane``, seeded numpy) fits
   the dominant plane to a subsample of them, inlier distance ``plane_distance`` · d. It counts as a
   support when it holds at least ``min_plane_fraction`` of the points; otherwise the frame has no plane
   (:class:`NoPlaneError`, which the runner reports as a skip). Its normal is turned toward the camera.
2. Foreground: the pixels whose point lies between ``min_height`` · d and ``max_height`` · d above the
   plane (below it: the floor under a table; far above: walls, shelves).
3. Components: Euclidean clustering in 3D: points closer than ``cluster_tolerance`` · d are connected
   (on a voxel grid of half that size, scipy's KD-tree and connected components), so objects touching
   in the image but at different depths separate where a depth gap wider than the tolerance parts them.
   The tolerance is at least 3 pixels' footprint (3 z / f), as the sensor's points lie that far apart
   at a distance.
   Components of fewer than ``min_pixels`` pixels, wider than ``max_extent`` · d, or lower than
   ``min_top`` · d (their 95th-percentile height: the support's own warps, a real sensor's depth
   distortion at the image border) are dropped.
   Before, large upright planes among the foreground points (a bin's walls, a box's sides: a plane at
   least 60 deg to the support whose connected inliers span more than ``wall_extent`` · d, wider than
   any flat face of the part) are
   found by RANSAC in turn and left out, so that a bin's walls neither join its contents into one
   component nor become targets.

d is a length scale: the diameter of the (smallest) object looked for, mm. Heights and tolerances in
units of d adapt the rule to small and large parts alike.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from patchvote.errors import ConfigError, EstimationError
from patchvote.geometry.camera import check_K, pixel_rays
from patchvote.geometry.sampling import voxel_cells

__all__ = ["PlaneParams", "PlaneSegmentation", "NoPlaneError", "segment_plane", "expected_instances"]


_WALL_MIN_DEG = 60.0  # a wall stands on the support: its normal at least this far from the support's


class NoPlaneError(EstimationError):
    """The frame has no usable support plane (or nothing stands on it); the message says why."""


@dataclass(frozen=True)
class PlaneParams:
    """The plane source's parameters; lengths in units of d (the object's diameter) unless named _px.

    plane_distance: RANSAC inlier distance; min_height / max_height: the foreground's height band above
    the plane; cluster_tolerance: Euclidean clustering distance; min_pixels: smallest component kept, px;
    max_extent: widest component kept (its largest bounding-box side); min_top: lowest top kept (a
    component whose 95th-percentile height is below is a bump of the support); min_plane_fraction: share of the
    valid points the plane must hold; wall_extent: a plane in the foreground whose connected inliers are
    wider is a wall (a bin's, a box's side) and left out; max_walls: planes of the foreground examined
    for that (0: none); iterations: RANSAC iterations; sample: points given to RANSAC (a quarter of
    them and a third of the iterations for each wall)."""

    plane_distance: float = 0.04
    min_height: float = 0.06
    max_height: float = 2.5
    cluster_tolerance: float = 0.06
    min_pixels: int = 150
    max_extent: float = 4.0
    min_top: float = 0.2
    min_plane_fraction: float = 0.1
    wall_extent: float = 1.5
    max_walls: int = 6
    iterations: int = 1000
    sample: int = 20000

    def check(self) -> "PlaneParams":
        """Raise ConfigError for values out of range. Returns self."""
        for f in ("plane_distance", "min_height", "cluster_tolerance", "max_extent"):
            if not getattr(self, f) > 0:
                raise ConfigError(f"plane masks: {f} must be > 0 (units of the diameter), got {getattr(self, f)}")
        if not self.max_height > self.min_height:
            raise ConfigError(f"plane masks: max_height ({self.max_height}) must exceed min_height ({self.min_height})")
        if not 0 < self.min_plane_fraction < 1:
            raise ConfigError(f"plane masks: min_plane_fraction must lie in (0, 1), got {self.min_plane_fraction}")
        if not self.wall_extent > 1 or int(self.max_walls) < 0:
            raise ConfigError(f"plane masks: wall_extent must be > 1 (a part's own faces are narrower than d), got "
                              f"{self.wall_extent}; max_walls >= 0, got {self.max_walls}")
        for f in ("min_pixels", "iterations", "sample"):
            if int(getattr(self, f)) < 1:
                raise ConfigError(f"plane masks: {f} must be >= 1, got {getattr(self, f)}")
        return self

    def spec(self) -> str:
        """The ``--masks`` value that reproduces these parameters: 'plane' or 'plane:name=value,...'."""
        changed = [f"{f.name}={getattr(self, f.name)}" for f in fields(self) if getattr(self, f.name) != f.default]
        return "plane" + (":" + ",".join(changed) if changed else "")

    @classmethod
    def parse(cls, spec: str) -> "PlaneParams":
        """Parse 'plane' or 'plane:name=value,...' (names of the fields; 'none' for 'plane'). Raises ConfigError."""
        head, _, rest = spec.partition(":")
        if head not in ("plane", "none"):
            raise ConfigError(f"--masks: expected 'plane' or 'plane:name=value,...', got '{spec}'")
        kw: dict = {}
        names = {f.name: f.type for f in fields(cls)}
        for item in filter(None, (x.strip() for x in rest.split(","))):
            name, eq, value = item.partition("=")
            if name not in names or not eq:
                raise ConfigError(f"--masks {spec}: expected name=value with a name among {sorted(names)}, got '{item}'")
            try:
                kw[name] = int(value) if names[name] in (int, "int") else float(value)
            except ValueError:
                raise ConfigError(f"--masks {spec}: {name} must be a number, got '{value}'") from None
        return replace(cls(), **kw).check()


@dataclass(frozen=True)
class PlaneSegmentation:
    """What :func:`segment_plane` found. plane (4,): unit normal n (toward the camera) and offset c, the
    plane being n · p + c = 0 (p mm, camera frame; c > 0 is the camera's height above it); height (H, W)
    float32 mm above the plane, NaN where the depth is missing; support (H, W) bool: the plane's inliers;
    foreground (H, W) bool: the pixels in the height band, walls excluded; components: (H, W) bool masks,
    largest first; plane_fraction: the share of the valid points on the plane; walls (H, W) bool: the
    pixels of large planes standing on it (a bin's walls), left out of the foreground."""

    plane: np.ndarray
    height: np.ndarray
    support: np.ndarray
    foreground: np.ndarray
    components: list[np.ndarray]
    plane_fraction: float
    walls: np.ndarray


def segment_plane(depth: np.ndarray, K: np.ndarray, diameter: float, params: PlaneParams = PlaneParams(),
                  seed: int = 0) -> PlaneSegmentation:
    """Fit the support plane and split what stands on it into components (see the module docstring).

    Args: depth (H, W) mm, 0 or non-finite = missing; K (3, 3); diameter: d, mm (> 0); params; seed: of the
    RANSAC subsample and Open3D's generator (the result is deterministic for a given seed).
    Returns: PlaneSegmentation. Raises: NoPlaneError (no dominant plane, too few points, nothing on it),
    ConfigError for bad arguments.
    """
    params.check()
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ConfigError(f"depth: expected an (H, W) image, got shape {depth.shape}")
    if not diameter > 0:
        raise ConfigError(f"plane masks: the diameter must be > 0 mm, got {diameter}")
    K = check_K(K, depth.shape)
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    n_valid = int(valid.sum())
    if n_valid < 3 * params.min_pixels:
        raise NoPlaneError(f"no support plane: only {n_valid} valid depth pixels")
    points = pixel_rays(K, w, h) * np.where(valid, depth, 0)[..., None]  # (H, W, 3) mm
    pts = points[valid].astype(np.float64)
    rng = np.random.default_rng(seed)
    sub = pts[rng.choice(len(pts), params.sample, replace=False)] if len(pts) > params.sample else pts
    tol = params.plane_distance * diameter
    model, inliers = ransac_plane(sub, tol, params.iterations, rng)
    fraction = inliers / len(sub)
    if fraction < params.min_plane_fraction:
        raise NoPlaneError(f"no support plane: the dominant plane holds {100 * fraction:.0f} % of the valid points, "
                           f"at least {100 * params.min_plane_fraction:.0f} % needed (plane_distance "
                           f"{params.plane_distance} d = {tol:.1f} mm)")
    plane = np.asarray(model, dtype=np.float64)
    plane /= np.linalg.norm(plane[:3])
    if plane[3] < 0:  # the camera (origin) on the positive side
        plane = -plane
    # Refit on all the inliers (least squares), for a plane less tied to the RANSAC sample.
    d_all = pts @ plane[:3] + plane[3]
    on = np.abs(d_all) < tol
    if on.sum() >= 3:
        c = pts[on].mean(0)
        n = np.linalg.svd(pts[on] - c, full_matrices=False)[2][2]
        n = n * np.sign(n @ plane[:3])
        plane = np.r_[n, -n @ c]
    height = np.full((h, w), np.nan, np.float32)
    height[valid] = pts @ plane[:3] + plane[3]
    support = valid & (np.abs(np.nan_to_num(height, nan=np.inf)) < tol)
    hv = np.nan_to_num(height, nan=-np.inf)
    foreground = valid & (hv > params.min_height * diameter) & (hv <= params.max_height * diameter)
    fpx = float(np.sqrt(K[0, 0] * K[1, 1]))
    walls = _walls(points, foreground, plane, diameter, params, fpx, seed) if params.max_walls > 0 else np.zeros_like(foreground)
    foreground &= ~walls
    components = _components(points, foreground, diameter, params, plane, fpx)
    return PlaneSegmentation(plane, height, support, foreground, components, float(fraction), walls)


def ransac_plane(points: np.ndarray, tolerance: float, iterations: int, rng: np.random.Generator,
                 chunk: int = 64) -> tuple[np.ndarray, int]:
    """RANSAC: of ``iterations`` planes through 3 random points of ``points`` (N, 3) mm, the one with most
    points within ``tolerance`` mm (the first such, in draw order). Returns: (4,) unit normal n and
    offset c (n · p + c = 0), and its inlier count. The same ``rng`` state gives the same plane, on any
    number of threads."""
    a, b, c = (points[i] for i in rng.integers(0, len(points), (3, iterations)))
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-9
    n = n[keep] / norm[keep, None]
    off = -np.einsum("ij,ij->i", n, a[keep])
    best, count = np.array([0.0, 0.0, 1.0, 0.0]), -1
    for s in range(0, len(n), chunk):
        inside = (np.abs(points @ n[s: s + chunk].T + off[s: s + chunk]) < tolerance).sum(axis=0)
        k = int(np.argmax(inside))
        if inside[k] > count:
            best, count = np.r_[n[s + k], off[s + k]], int(inside[k])
    return best, max(count, 0)


def _clusters(p: np.ndarray, tol: float, fpx: float) -> np.ndarray:
    """Euclidean clustering of points p (N, 3) mm: labels (N,) of the connected components of the
    graph linking points closer than ``tol`` (at least 3 pixels' footprint, 3 z / fpx), computed on a
    voxel grid of half the tolerance."""
    inverse, cells = voxel_cells(p, tol / 2)
    counts = np.bincount(inverse)
    centres = np.zeros((cells, 3))
    np.add.at(centres, inverse, p)
    centres /= counts[:, None]
    # At a distance the sensor's points lie farther apart than a small part's tolerance (a pixel spans
    # z / f, the depth steps grow as z^2): the tolerance is at least 3 pixels' footprint.
    reach = np.maximum(tol, 3.0 * centres[:, 2] / fpx)
    pairs = cKDTree(centres).query_pairs(float(reach.max()), output_type="ndarray")
    gap = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
    pairs = pairs[gap < np.minimum(reach[pairs[:, 0]], reach[pairs[:, 1]])]
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(cells, cells))
    return connected_components(graph, directed=False)[1][inverse]


def _plane_frame(n: np.ndarray) -> np.ndarray:
    """(3, 3) rows: two unit axes in the plane of normal n, then n."""
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(n, a), n])


def _walls(points: np.ndarray, foreground: np.ndarray, support: np.ndarray, diameter: float, params: PlaneParams,
           fpx: float, seed: int) -> np.ndarray:
    """(H, W) bool: the foreground pixels on large planes (a bin's walls, a box's sides, a room's wall):
    the foreground's dominant planes in turn (RANSAC, plane_distance; ``max_walls`` of them, each
    examined plane's inliers set aside before the next), those standing on the support (at least
    60 deg to it) whose largest connected piece of inliers is wider than ``wall_extent`` · d. A part's
    own flat faces are narrower than d; the planes tangent to parts lying side by side are not upright.
    support: (4,) the support plane."""
    walls = np.zeros(foreground.shape, bool)
    pool = foreground.copy()
    tol = params.plane_distance * diameter
    rng = np.random.default_rng(seed)
    for k in range(params.max_walls):
        v, u = np.nonzero(pool)
        if len(v) < params.min_pixels:
            break
        p = points[v, u].astype(np.float64)
        # Walls are big: a smaller sample and fewer iterations find them.
        sub = rng.choice(len(p), min(len(p), params.sample // 4), replace=False)
        model, _ = ransac_plane(p[sub], tol, max(params.iterations // 3, 1), rng)
        n = np.asarray(model[:3]) / np.linalg.norm(model[:3])
        on = np.abs(p @ n + model[3] / np.linalg.norm(model[:3])) < tol
        if on.sum() < params.min_pixels:
            break
        labels = _clusters(p[on], params.cluster_tolerance * diameter, fpx)
        biggest = labels == np.argmax(np.bincount(labels))
        q = p[on][biggest] @ _plane_frame(n)[:2].T
        idx = np.flatnonzero(on)
        pool[v[idx], u[idx]] = False
        upright = abs(n @ support[:3]) < np.cos(np.deg2rad(_WALL_MIN_DEG))
        if upright and (q.max(0) - q.min(0)).max() >= params.wall_extent * diameter and biggest.sum() >= params.min_pixels:
            walls[v[idx[biggest]], u[idx[biggest]]] = True
    return walls


def _components(points: np.ndarray, foreground: np.ndarray, diameter: float, params: PlaneParams,
                plane: np.ndarray, fpx: float) -> list[np.ndarray]:
    """Euclidean clusters of the foreground points as (H, W) bool masks, largest first. fpx: the
    focal length, px."""
    v, u = np.nonzero(foreground)
    if len(v) == 0:
        return []
    p = points[v, u].astype(np.float64)
    pix_label = _clusters(p, params.cluster_tolerance * diameter, fpx)
    sizes = np.bincount(pix_label)
    frame = _plane_frame(plane[:3])  # the components' extent along the table and up
    out = []
    for lab in np.argsort(-sizes, kind="stable"):
        if sizes[lab] < params.min_pixels:
            break
        sel = pix_label == lab
        q = p[sel] @ frame.T
        if (q.max(0) - q.min(0)).max() > params.max_extent * diameter:
            continue
        if np.percentile(q[:, 2] + plane[3], 95) < params.min_top * diameter:
            continue  # a low bump: the support's own unevenness or a sheet on it, not a part
        mask = np.zeros(foreground.shape, bool)
        mask[v[sel], u[sel]] = True
        out.append(mask)
    return out


def expected_instances(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, diameter: float,
                       cap: int | None = None) -> float:
    """How many instances a component's area holds: its pixels over those of one instance, taken as
    0.4 · d² seen at the component's median depth (a part's visible area is roughly 0.4-0.6 d²).
    Args: mask (H, W) bool; depth (H, W) mm; K (3, 3); diameter mm; cap: None for the ratio itself
    (float), else the rounded count within [1, cap] (int)."""
    z = depth[mask & (depth > 0)]
    if len(z) == 0:
        return 0.0 if cap is None else 1
    one = 0.4 * diameter**2 * K[0, 0] * K[1, 1] / float(np.median(z)) ** 2
    ratio = len(z) / one
    return ratio if cap is None else int(np.clip(round(ratio), 1, max(cap, 1)))
