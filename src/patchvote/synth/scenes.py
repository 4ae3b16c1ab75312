"""Synthetic BOP datasets: objects resting on a table in cluttered layouts, seen by a LineMOD-like
RGB-D camera, written as a complete BOP dataset.

World frame: the table top is the plane z = 0, z up. A scene is one static layout (GT objects and
distractors, each resting on the table in one of its stable poses, non-penetrating: their footprint
discs do not overlap) seen from ``images`` cameras at distances ``distance_mm`` and elevations
``elevation_deg`` above the table, looking at the layout. With ``layout="lmo-gt"`` each image takes
the real poses of one frame of a BOP ``scene_gt.json`` (e.g. LM-O test scene 2) and the table is the
supporting plane of those objects.

Randomness: scene k's layout comes from ``default_rng([seed, k])``, image j of it from
``default_rng([seed, k, 1 + j])``, so scene k is the same whatever the number of scenes. The dataset
is written into a hidden folder beside ``out_dir`` (scene by scene, each scene renamed into place when
complete, so a killed run resumes where it stopped) and renamed to ``out_dir`` at the end.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from tqdm import tqdm

from patchvote.bop import io
from patchvote.errors import ConfigError
from patchvote.geometry.camera import LM_K, LM_SIZE, check_K, pixel_rays
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import compose, invert, make_T, transform_points
from patchvote.synth import appearance
from patchvote.synth.noise import DepthNoise, apply_depth_noise, preset_parameters
from patchvote.synth.objects import compute_model_info
from patchvote.synth.render import Renderer

__all__ = ["SynthConfig", "generate_dataset", "distractor_shapes", "render_views", "ExactView", "LM_CAMERA", "Placement", "RestingBody",
           "random_layout", "look_at", "visib_mask", "gt_info"]

# LineMOD's Kinect: fx, fy, cx, cy, 640 x 480.
LM_CAMERA = io.Camera(LM_K, *LM_SIZE)
SHADOW_MAP_PX = 512  # the lamp's depth map (lighting "shadows"): about 1.5 mm per pixel on the table
VISIB_DELTA_MM = 15.0  # bop_toolkit's tolerance for the visible-mask test
TARGET_MIN_VISIB = 0.1  # BOP19 targets: instances at least this visible
_N_DISTRACTOR_SHAPES = 24
_SCENE_TARGETS = ".targets.json"  # a finished scene's targets, kept until the dataset is complete


@dataclass(frozen=True)
class SynthConfig:
    """What ``generate_dataset`` makes.

    scenes, images: number of scenes and images per scene (>= 1). objects: obj ids to place (None:
    every model in the folder). instances: copies of each object per scene (> 1: bin-picking style).
    distractors: random boxes/cylinders per scene (not GT). noise: a DepthNoise preset name.
    layout: "random" or "lmo-gt" (then layout_file is a BOP scene_gt.json). camera: a BOP camera.json
    (None: LineMOD's). distance_mm / elevation_deg: camera ranges (random layout). depth_scale: mm per
    depth-PNG unit (0.1: sub-mm precision, up to 6553 mm). table_mm: half-extent range of the table.
    randomise_appearance: besides the light direction, ambient level, camera gain and textures every
    image draws, give each instance its own colour cast (per-channel gain 0.6-1.4), the light its own
    colour (0.7-1.3 per channel) and the ambient level a wider range (0.15-0.7 instead of 0.3-0.5).
    clutter: "plain" (a wooden table, soft backgrounds, one-coloured boxes and cylinders) or "desk"
    (papers and mats on the table, a room's dense clutter behind it, and distractors of eight kinds,
    20-150 mm, seven in ten patterned: see ``appearance.dead_leaves``). lighting: "lambert" (a distant
    light, no shadows) or "shadows" (a lamp 1-2.5 m above the table: cast soft shadows, see
    ``_Generator.lamp``, and specular highlights of random strength per instance). packing: None drops
    a random layout's objects and distractors together, with room between them; a number drops the
    objects first, closer together the smaller it is (see ``_place``), then the distractors around
    them, as LM-O's objects crowd its board. upright: the share of a random layout's objects standing
    as their model frame has them, z up (LineMOD's objects stand so), instead of in a stable pose.
    """

    scenes: int = 1
    images: int = 4
    objects: tuple[int, ...] | None = None
    instances: int = 1
    distractors: int = 3
    noise: str = "structured-light"
    layout: str = "random"
    layout_file: str | None = None
    camera: str | None = None
    seed: int = 0
    distance_mm: tuple[float, float] = (400.0, 1500.0)
    elevation_deg: tuple[float, float] = (30.0, 85.0)
    depth_scale: float = 0.1
    table_mm: tuple[float, float] = (450.0, 800.0)
    randomise_appearance: bool = False
    clutter: str = "plain"
    lighting: str = "lambert"
    packing: float | None = None
    upright: float = 0.0
    overwrite: bool = False

    def check(self) -> None:
        """Raise ConfigError for values out of range."""
        for name in ("scenes", "images", "instances"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ConfigError(f"synth: --{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.distractors < 0:
            raise ConfigError(f"synth: --distractors must be >= 0, got {self.distractors}")
        if self.clutter not in ("plain", "desk"):
            raise ConfigError(f"synth: --clutter must be 'plain' or 'desk', got '{self.clutter}'")
        if self.lighting not in ("lambert", "shadows"):
            raise ConfigError(f"synth: --lighting must be 'lambert' or 'shadows', got '{self.lighting}'")
        if not 0.0 <= self.upright <= 1.0:
            raise ConfigError(f"synth: --upright must lie in [0, 1], got {self.upright}")
        if self.packing is not None and not self.packing > 0:
            raise ConfigError(f"synth: --packing must be > 0, got {self.packing}")
        if self.layout not in ("random", "lmo-gt"):
            raise ConfigError(f"synth: --layout must be 'random' or 'lmo-gt', got '{self.layout}'")
        if self.layout == "lmo-gt" and not self.layout_file:
            raise ConfigError("synth: --layout lmo-gt needs the scene_gt.json file to take the poses from")
        if not (0 < self.distance_mm[0] <= self.distance_mm[1]):
            raise ConfigError(f"synth: camera distance range must be 0 < min <= max, got {self.distance_mm}")
        if not (0 < self.elevation_deg[0] <= self.elevation_deg[1] <= 90):
            raise ConfigError(f"synth: elevation range must lie in (0, 90] degrees, got {self.elevation_deg}")
        if self.depth_scale <= 0:
            raise ConfigError(f"synth: depth_scale must be > 0, got {self.depth_scale}")
        DepthNoise.preset(self.noise)


@dataclass(frozen=True)
class Placement:
    """One body in a layout: mesh key (obj_id, or ("distractor", i)), T_m2w (4, 4) mm, and whether it
    is a ground-truth instance."""

    key: object
    T_m2w: np.ndarray
    gt: bool


# ------------------------------------------------------------------------------------------ layout
class RestingBody:
    """A mesh's resting poses on the table. ``poses``: list of (4, 4) T_m2w resting on z = 0 with the
    footprint centred on the origin (trimesh's stable poses); ``prob``: (P,) their probabilities;
    ``radii``: each pose's footprint radius, mm (farthest point from the vertical axis); ``upright``:
    (T_m2w, radius) of the mesh standing as its model frame has it, z up (LineMOD's models stand so)."""

    def __init__(self, mesh: Mesh):
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        poses, prob = trimesh.poses.compute_stable_poses(tm, n_samples=1, threshold=0.0)
        if len(poses) == 0:  # open or degenerate meshes: rest on the lowest vertex, as given
            poses, prob = np.eye(4)[None], np.ones(1)
        hull = mesh.vertices[ConvexHull(mesh.vertices).vertices]
        self.poses, self.radii = [], []
        for T in poses:
            T, r = self._on_table(T, hull)
            self.poses.append(T)
            self.radii.append(r)
        self.upright = self._on_table(np.eye(4), hull)
        self.prob = np.asarray(prob, dtype=np.float64) / np.sum(prob)

    @staticmethod
    def _on_table(T: np.ndarray, hull: np.ndarray) -> tuple[np.ndarray, float]:
        """T (4, 4) moved to rest on z = 0 with its footprint centred on the origin, and the footprint's radius."""
        p = transform_points(T, hull)
        centre = (p.min(0) + p.max(0)) / 2
        T = make_T(np.eye(3), [-centre[0], -centre[1], -p[:, 2].min()]) @ T
        return T, float(np.linalg.norm(transform_points(T, hull)[:, :2], axis=1).max())


def _place(bodies: list[tuple[object, RestingBody, bool]], rng: np.random.Generator,
           taken: list[tuple[np.ndarray, float]] | None = None,
           packing: float = 1.3, upright: float = 0.0) -> tuple[list[Placement], list[tuple[np.ndarray, float]]]:
    """Drop bodies on the table at random positions and yaws, their footprint discs apart by >= 2 mm.
    ``taken``: discs (centre (2,), radius) already occupied. ``packing``: the half-width of the square
    they are dropped in, over the radius of a disc as large as all footprints together; it grows when
    the square gets crowded. ``upright``: the share of GT bodies standing as their model frame has
    them (the others, and the distractors, in their stable poses). Returns the placements and the
    discs taken, ``taken``'s first."""
    taken = list(taken or [])
    out = []
    total = sum(np.pi * max(b.radii) ** 2 for _, b, _ in bodies) + sum(np.pi * r**2 for _, r in taken)
    spread = np.sqrt(total / np.pi) * packing + 20.0
    for key, body, gt in bodies:
        if gt and upright > 0 and rng.random() < upright:
            pose, r = body.upright
        else:
            k = rng.choice(len(body.poses), p=body.prob)
            pose, r = body.poses[k], body.radii[k]
        for attempt in range(400):
            area = spread * (1 + attempt / 100)
            c = rng.uniform(-area, area, 2)
            if all(np.linalg.norm(c - c2) >= r + r2 + 2.0 for c2, r2 in taken):
                break
        else:
            raise ConfigError(f"synth: found no free place on the table for {key} among {len(taken)} bodies")
        yaw = rng.uniform(0, 2 * np.pi)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        out.append(Placement(key, make_T(Rz, [c[0], c[1], 0.0]) @ pose, gt))
        taken.append((c, r))
    return out, taken


def random_layout(objects: dict[int, "RestingBody"], obj_ids: list[int], instances: int,
                  distractors: dict[object, "RestingBody"], n_distractors: int, rng: np.random.Generator,
                  packing: float | None = None, upright: float = 0.0) -> list[Placement]:
    """A cluttered table: each of ``obj_ids`` ``instances`` times, plus ``n_distractors`` shapes drawn
    from ``distractors``. packing None: all in random order, so that distractors stand among the
    objects; else the objects first, packed (``_place``'s packing), then the distractors around them.
    upright: see ``_place``."""
    bodies = [(o, objects[o], True) for o in obj_ids for _ in range(instances)]
    keys = list(distractors)
    extra = [(keys[i], distractors[keys[i]], False) for i in rng.integers(0, len(keys), n_distractors)]
    if packing is not None:
        placed, taken = _place([bodies[i] for i in rng.permutation(len(bodies))], rng, packing=packing, upright=upright)
        return placed + _place(extra, rng, taken)[0]
    bodies += extra
    order = rng.permutation(len(bodies))
    placed, _ = _place([bodies[i] for i in order], rng, upright=upright)
    gt = [p for p in placed if p.gt]
    # GT instances first, in placement order (gt ids), then the distractors.
    return gt + [p for p in placed if not p.gt]


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_w2c (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``
    with world z up, rolled by ``roll`` radians about its axis. Args: eye, target (3,) mm."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight down
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return make_T(R, -R @ np.asarray(eye, float))


def _random_camera(placements: list[Placement], cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    centres = np.array([p.T_m2w[:3, 3] for p in placements if p.gt] or [[0.0, 0.0, 0.0]])
    target = centres.mean(0) + np.r_[rng.normal(0, 40, 2), 20.0]
    d = rng.uniform(*cfg.distance_mm)
    e = np.deg2rad(rng.uniform(*cfg.elevation_deg))
    a = rng.uniform(0, 2 * np.pi)
    eye = target + d * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at(eye, target, rng.normal(0, np.deg2rad(5)))


def _table_frame(gts: list[io.GtPose], meshes: dict[int, Mesh]) -> np.ndarray:
    """T_w2c of the table under real GT poses: a plane fitted to the objects' lowest points (iterated
    from the mean model z-axis when the objects agree on it, as LineMOD's models do, else from the
    direction to the camera), lowered to the lowest point so that nothing penetrates it."""
    pts = [transform_points(g.T_m2c, meshes[g.obj_id].vertices) for g in gts]
    centroid = np.vstack(pts).mean(0)
    toward_camera = -centroid / np.linalg.norm(centroid)
    z_axes = np.array([g.R[:, 2] for g in gts])
    up = z_axes.mean(0)
    if np.linalg.norm(up) < 1e-6 or np.min(z_axes @ (up / np.linalg.norm(up))) < 0.9:
        up = toward_camera
    up = up / np.linalg.norm(up) * np.sign(up @ toward_camera or 1.0)
    for _ in range(4 if len(gts) >= 3 else 0):
        low = np.array([p[np.argmin(p @ up)] for p in pts])
        normal = np.linalg.svd(low - low.mean(0))[2][2]
        up = normal * np.sign(normal @ up)
    height = min(float((p @ up).min()) for p in pts) - 0.5  # 0.5 mm below: no z-fighting
    origin = centroid - (centroid @ up - height) * up
    x_w = np.cross([0.0, 1.0, 0.0], up)
    x_w /= np.linalg.norm(x_w)
    R_w2c = np.stack([x_w, np.cross(up, x_w), up], axis=1)  # columns: world axes in the camera frame
    return make_T(R_w2c, origin)


def _desk_shape(kind: int, rng: np.random.Generator) -> trimesh.Trimesh:
    """One of eight kinds of desk clutter, 20-150 mm long: box, cylinder, sphere, cone, capsule,
    torus, flat book or plate, and a blob (the convex hull of random points)."""
    size = rng.uniform(20, 150)
    thin = size * rng.uniform(0.1, 0.5)
    if kind == 0:
        return trimesh.creation.box(size * rng.uniform([1.0, 0.3, 0.3], 1.0))
    if kind == 1:
        return trimesh.creation.cylinder(radius=min(thin, size / 2), height=size, sections=32)
    if kind == 2:
        return trimesh.creation.icosphere(2, radius=size / 2)
    if kind == 3:
        return trimesh.creation.cone(radius=min(thin, size / 2), height=size, sections=32)
    if kind == 4:
        r = thin / 2
        return trimesh.creation.capsule(height=size - 2 * r, radius=r, count=[16, 16])
    if kind == 5:
        r = thin / 4
        return trimesh.creation.torus(size / 2 - r, r, major_sections=32, minor_sections=12)
    if kind == 6:
        return trimesh.creation.box([size, size * rng.uniform(0.5, 1.0), size * rng.uniform(0.03, 0.15)])
    points = rng.normal(0, 1, (30, 3)) * rng.uniform(0.4, 1.0, 3)
    return trimesh.convex.convex_hull(points * (size / np.ptp(points, axis=0).max()))


def distractor_shapes(rng: np.random.Generator, desk: bool = False) -> dict[object, Mesh]:
    """Distractors (mm) with one random colour each: boxes and cylinders, or with ``desk`` twice as
    many shapes of the eight kinds of ``_desk_shape``."""
    out = {}
    for i in range(_N_DISTRACTOR_SHAPES * (2 if desk else 1)):
        if desk:
            tm = _desk_shape(i % 8, rng)
        elif i % 2 == 0:
            tm = trimesh.creation.box(rng.uniform([20, 20, 20], [140, 120, 180]))
        else:
            tm = trimesh.creation.cylinder(radius=rng.uniform(12, 50), height=rng.uniform(30, 200), sections=40)
        out[("distractor", i)] = Mesh(np.array(tm.vertices), np.array(tm.faces, dtype=np.int64),
                                      np.array(tm.vertex_normals), np.tile(rng.uniform(0.05, 0.95, 3), (len(tm.vertices), 1)))
    return out


# -------------------------------------------------------------------------------------- GT records
def visib_mask(depth_test: np.ndarray, depth_gt: np.ndarray, K: np.ndarray, delta: float = VISIB_DELTA_MM) -> np.ndarray:
    """bop_toolkit's visible mask (``visib_mode='bop19'``): where the object's own rendering ``depth_gt``
    exists and is not more than ``delta`` mm (as distance along the ray) behind the measured depth, or
    the measurement is missing. Args: depth_test, depth_gt (H, W) mm, 0 = none; K (3, 3).
    Returns: (H, W) bool."""
    out = np.zeros(depth_gt.shape, dtype=bool)
    rows, cols = np.flatnonzero((depth_gt > 0).any(1)), np.flatnonzero((depth_gt > 0).any(0))
    if len(rows) == 0:
        return out
    win = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]  # the silhouette's box only
    rays = pixel_rays(K, depth_test.shape[1], depth_test.shape[0])[win]
    norms = np.sqrt(rays[..., 0] ** 2 + rays[..., 1] ** 2 + 1.0)
    d_test, d_gt = depth_test[win] * norms, depth_gt[win] * norms
    out[win] = (d_gt > 0) & ((d_gt - d_test <= delta) | (d_test == 0))
    return out


def _bbox(mask: np.ndarray, du: int = 0, dv: int = 0) -> tuple[int, int, int, int]:
    """bop_toolkit's calc_2d_bbox: (x, y, w, h) with w = x_max - x_min; (-1, -1, -1, -1) when empty."""
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return (-1, -1, -1, -1)
    return (int(u.min() - du), int(v.min() - dv), int(u.max() - u.min()), int(v.max() - v.min()))


def gt_info(mask: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray, full: np.ndarray | None = None,
            offset: tuple[int, int] = (0, 0)) -> io.GtInfo:
    """scene_gt_info entry, as bop_toolkit's calc_gt_info computes it. Args: mask (H, W) silhouette in
    the image; mask_visib (H, W); depth (H, W) measured mm; full: the silhouette on a larger canvas
    (counting the part outside the image) whose image origin is at ``offset`` (u, v), or None when the
    silhouette lies inside the image."""
    full_mask, (du, dv) = (mask, (0, 0)) if full is None else (full, offset)
    px_all = int(full_mask.sum())
    px_visib = int(mask_visib.sum())
    return io.GtInfo(_bbox(full_mask, du, dv), _bbox(mask_visib), px_all, int((depth[mask] > 0).sum()), px_visib,
                     px_visib / px_all if px_all else 0.0)


# ---------------------------------------------------------------------------------------- generator
class _Generator:
    def __init__(self, models_dir: Path, cfg: SynthConfig):
        self.cfg = cfg
        self.models_dir = models_dir
        if not models_dir.is_dir():
            raise ConfigError(f"synth: models folder {models_dir} not found")
        available = sorted(int(p.stem.split("_")[1]) for p in models_dir.glob("obj_*.ply") if p.stem.split("_")[1].isdigit())
        if not available:
            raise ConfigError(f"synth: no BOP models (obj_XXXXXX.ply) in {models_dir}")
        self.obj_ids = list(cfg.objects) if cfg.objects else available
        unknown = sorted(set(self.obj_ids) - set(available))
        if unknown:
            raise ConfigError(f"synth: unknown object id(s) {unknown} in --objects; {models_dir} has {available}")
        self.camera = io.load_camera(cfg.camera) if cfg.camera else LM_CAMERA
        check_K(self.camera.K, (self.camera.height, self.camera.width), where=str(cfg.camera or "LineMOD camera"))
        info_path = models_dir / "models_info.json"
        known = io.load_models_info(info_path) if info_path.exists() else {}
        self.meshes = {o: io.load_model(models_dir / f"obj_{o:06d}.ply", known.get(o)) for o in self.obj_ids}
        self.infos = {o: known.get(o) or compute_model_info(m) for o, m in self.meshes.items()}
        for o in set(self.obj_ids) - set(known):  # sizes from the meshes themselves
            io.check_model_diameter(self.infos[o].diameter, models_dir / f"obj_{o:06d}.ply", "diameter")
        self.bodies = {o: RestingBody(m) for o, m in self.meshes.items()} if cfg.layout == "random" else {}
        shapes = distractor_shapes(np.random.default_rng([cfg.seed, 2**32 - 1]), cfg.clutter == "desk")
        self.distractor_bodies = {k: RestingBody(m) for k, m in shapes.items()}
        self.shapes = {**self.meshes, **shapes}  # every mesh a placement can be, by key
        self.renderer = Renderer(self.shapes)
        self.radius = {k: float(np.linalg.norm(m.vertices, axis=1).max()) for k, m in self.shapes.items()}
        self.noise = DepthNoise.preset(cfg.noise)
        self.layout_gt = None
        if cfg.layout == "lmo-gt":
            gts = io.load_scene_gt(cfg.layout_file)
            self.layout_gt = {im: [g for g in lst if g.obj_id in self.meshes] for im, lst in sorted(gts.items())}
            self.layout_gt = {im: lst for im, lst in self.layout_gt.items() if lst}
            if not self.layout_gt:
                raise ConfigError(f"synth: {cfg.layout_file} has no pose of the objects {self.obj_ids}")

    # ---------------------------------------------------------------------------------- one image
    def _views(self, scene_id: int):
        """Yield (im_id, T_w2c, placements, rng) for each image of a scene."""
        cfg = self.cfg
        layout_rng = np.random.default_rng([cfg.seed, scene_id])
        placements = None
        if self.layout_gt is None:
            placements = random_layout(self.bodies, self.obj_ids, cfg.instances, self.distractor_bodies,
                                       cfg.distractors, layout_rng, cfg.packing, cfg.upright)
        frames = sorted(self.layout_gt) if self.layout_gt is not None else None
        for im_id in range(cfg.images):
            rng = np.random.default_rng([cfg.seed, scene_id, 1 + im_id])
            if frames is None:
                yield im_id, _random_camera(placements, cfg, rng), placements, rng
                continue
            gts = self.layout_gt[frames[rng.integers(len(frames))]]
            T_w2c = _table_frame(gts, self.meshes)
            T_c2w = invert(T_w2c)
            objs = [Placement(g.obj_id, compose(T_c2w, g.T_m2c), True) for g in gts]
            keys = list(self.distractor_bodies)
            extra = [(keys[i], self.distractor_bodies[keys[i]], False) for i in rng.integers(0, len(keys), cfg.distractors)]
            yield im_id, T_w2c, objs + _place(extra, rng, [self.footprint(p) for p in objs])[0], rng

    def footprint(self, p: Placement) -> tuple[np.ndarray, float]:
        """The disc (centre (2,), radius) mm that a placement covers on the table."""
        pts = transform_points(p.T_m2w, self.shapes[p.key].vertices)
        c = (pts[:, :2].min(0) + pts[:, :2].max(0)) / 2
        return c, float(np.linalg.norm(pts[:, :2] - c, axis=1).max())

    def _table(self, T_w2c: np.ndarray, half: np.ndarray, texture: np.ndarray):
        """Analytic table: depth (H, W) mm (0 off the table), texture colour (H, W, 3), normal (3,)."""
        cam = self.camera
        R, t = T_w2c[:3, :3], T_w2c[:3, 3]
        eye = -R.T @ t
        # Ray eye + s * R^T d (s = camera depth, as d_z = 1) meets z = 0 at s = -eye_z / (R^T d)_z.
        # d = (x_u, y_v, 1), so each world component of R^T d is separable in u and v.
        K = cam.K
        x = ((np.arange(cam.width) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
        y = ((np.arange(cam.height) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
        Rf = R.astype(np.float32)
        dx, dy, dz = (Rf[0, k] * x + Rf[1, k] * y + Rf[2, k] for k in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32(-eye[2]) / dz
        px = np.float32(eye[0]) + s * dx
        py = np.float32(eye[1]) + s * dy
        on = (s > 0) & (np.abs(px) <= half[0]) & (np.abs(py) <= half[1])
        depth = np.where(on, s, np.float32(0.0))
        n = texture.shape[0]
        tu = np.where(on, (px + np.float32(half[0])) * np.float32((n - 1) / (2 * half[0])), np.float32(0.0))
        tv = np.where(on, (py + np.float32(half[1])) * np.float32((n - 1) / (2 * half[1])), np.float32(0.0))
        colour = cv2.remap(texture, tu, tv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return depth, colour, R @ np.array([0.0, 0.0, 1.0])

    def render_image(self, T_w2c: np.ndarray, placements: list[Placement], table: tuple, background: np.ndarray,
                     rng: np.random.Generator):
        """Returns: rgb (H, W, 3) uint8, depth (H, W) float32 mm as written (noisy, quantised to
        depth_scale), and the Rendering of the placements (its normals and colours then include the
        table)."""
        rgb, depth, r = self.render_exact(T_w2c, placements, table, background, rng)
        noisy = apply_depth_noise(depth, r.normals, self.camera.K, self.noise, rng)
        q = np.round(noisy / self.cfg.depth_scale)
        if q.max(initial=0) > 65535:
            raise ConfigError(f"synth: depth {noisy.max():.0f} mm exceeds the uint16 range at depth_scale {self.cfg.depth_scale}")
        written = q.astype(np.uint16).astype(np.float32) * np.float32(self.cfg.depth_scale)
        return rgb, written, r

    def _surfaces(self, T_w2c: np.ndarray, placements: list[Placement], table: tuple):
        """The placements and the table as the camera sees them. Returns: the Rendering, whose normals
        and colours then include the table (its own buffers, updated in place); depth (H, W) float32 mm;
        on_table (H, W) bool, where the table is seen."""
        cam = self.camera
        r = self.renderer.render(cam.K, cam.width, cam.height, [(p.key, compose(T_w2c, p.T_m2w)) for p in placements])
        t_depth, t_colour, t_normal = self._table(T_w2c, *table)
        on_table = (t_depth > 0) & ((r.depth == 0) | (t_depth < r.depth))
        np.copyto(r.normals, t_normal.astype(np.float32), where=on_table[..., None])
        np.copyto(r.colors, t_colour, where=on_table[..., None])
        return r, np.where(on_table, t_depth, r.depth), on_table

    def render_exact(self, T_w2c: np.ndarray, placements: list[Placement], table: tuple, background: np.ndarray,
                     rng: np.random.Generator):
        """As render_image, before the sensor: the depth (H, W) float32 mm is exact."""
        r, depth, on_table = self._surfaces(T_w2c, placements, table)
        obj = r.depth > 0
        normals, albedo = r.normals, r.colors
        if self.cfg.clutter == "desk":  # patterned distractors: a texture in image space
            patterned = np.array([not p.gt and rng.random() < 0.7 for p in placements] + [False])
            seen = obj & ~on_table & patterned[r.visible]
            albedo[seen] = appearance.dead_leaves(albedo, rng, 1500, (3.0, 80.0))[seen]
        light_w = np.array([*rng.normal(0, 0.5, 2), 1.0])
        light_w /= np.linalg.norm(light_w)
        light = T_w2c[:3, :3] @ light_w
        lit = highlight = None
        if self.cfg.lighting == "shadows":
            lamp_w = light_w * rng.uniform(1000.0, 2500.0)
            light, lit, highlight = self.lamp(T_w2c, placements, lamp_w, depth, normals, np.where(on_table, -1, r.visible),
                                              rng.uniform(1.0, 4.0), rng)
        if self.cfg.randomise_appearance:
            cast = rng.uniform(0.6, 1.4, (len(placements), 3)).astype(np.float32)
            seen = obj & ~on_table
            albedo[seen] = np.clip(albedo[seen] * cast[r.visible[seen]], 0.0, 1.0)
            rgb = appearance.shade(albedo, normals, light, rng.uniform(0.15, 0.7), lit, highlight)
            rgb = np.clip(rgb * rng.uniform(0.7, 1.3, 3).astype(np.float32), 0.0, 1.0)
        else:
            rgb = appearance.shade(albedo, normals, light, rng.uniform(0.3, 0.5), lit, highlight)
        np.copyto(rgb, background, where=(depth == 0)[..., None])
        rgb = appearance.finish_rgb(rgb, rng)
        return rgb, depth.astype(np.float32), r

    def lamp(self, T_w2c: np.ndarray, placements: list[Placement], lamp_w: np.ndarray, depth: np.ndarray,
             normals: np.ndarray, surface: np.ndarray, penumbra_px: float, rng: np.random.Generator):
        """A point light at ``lamp_w`` (3,) world mm. Shadows by shadow mapping: the placements' depth seen
        from the lamp (SHADOW_MAP_PX square, its view just holding them), against each pixel's distance
        to it, softened by a blur of ``penumbra_px`` (a lamp is not a point). Highlights: Blinn-Phong, strength
        0-0.5 and shininess 8-64 per instance, 0-0.3 on the table. Args: depth (H, W) mm (0: nothing);
        normals (H, W, 3) camera frame; surface (H, W): the instance index seen, -1 the table.
        Returns: light directions (H, W, 3) toward the lamp, lit (H, W) in [0, 1], highlight (H, W)."""
        cam = self.camera
        T_w2l = look_at(lamp_w, np.zeros(3), 0.0)
        centres = transform_points(T_w2l, np.array([p.T_m2w[:3, 3] for p in placements]))
        radii = np.array([self.radius[p.key] for p in placements])
        half_angle = np.max(np.arctan2(np.linalg.norm(centres[:, :2], axis=1), centres[:, 2])
                            + np.arcsin(np.clip(radii / np.linalg.norm(centres, axis=1), 0, 1)))
        f = SHADOW_MAP_PX / 2 / np.tan(min(half_angle, np.deg2rad(80)))
        K_l = np.array([[f, 0, SHADOW_MAP_PX / 2], [0, f, SHADOW_MAP_PX / 2], [0, 0, 1]])
        seen = self.renderer.render(K_l, SHADOW_MAP_PX, SHADOW_MAP_PX, [(p.key, compose(T_w2l, p.T_m2w)) for p in placements])
        points = depth[..., None] * pixel_rays(cam.K, cam.width, cam.height)  # camera frame
        T_c2l = compose(T_w2l, invert(T_w2c))
        p_l = points @ T_c2l[:3, :3].T.astype(np.float32) + T_c2l[:3, 3].astype(np.float32)
        z = np.maximum(p_l[..., 2], 1.0)
        u = np.round(p_l[..., 0] / z * f + SHADOW_MAP_PX / 2).astype(np.int64)
        v = np.round(p_l[..., 1] / z * f + SHADOW_MAP_PX / 2).astype(np.int64)
        inside = (depth > 0) & (u >= 0) & (u < SHADOW_MAP_PX) & (v >= 0) & (v < SHADOW_MAP_PX)
        occluder = np.zeros_like(z)
        occluder[inside] = seen.depth[v[inside], u[inside]]
        to_lamp = (T_w2c[:3, :3] @ lamp_w + T_w2c[:3, 3]).astype(np.float32) - points
        to_lamp /= np.maximum(np.linalg.norm(to_lamp, axis=-1, keepdims=True), 1e-6)
        facing = np.clip((normals * to_lamp).sum(-1), 0.2, 1.0)
        bias = 1.0 + 2.0 * z / f / facing  # two light pixels' depth change on a slanted surface
        shadow = (inside & (occluder > 0) & (occluder < z - bias)).astype(np.float32)
        lit = 1.0 - (cv2.GaussianBlur(shadow, (0, 0), penumbra_px) if penumbra_px > 0 else shadow)
        strength = np.r_[rng.uniform(0.0, 0.5, len(placements)), rng.uniform(0.0, 0.3)].astype(np.float32)
        shininess = rng.uniform(8.0, 64.0, len(placements) + 1).astype(np.float32)
        view = -points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-6)
        highlight = appearance.blinn_phong(normals, to_lamp, view, strength[surface], shininess[surface])
        return to_lamp, lit, highlight

    def scene_look(self, scene_id: int):
        """The scene's table (half-extents (2,) mm, texture) and background image, from its own seed."""
        scene_rng = np.random.default_rng([self.cfg.seed, scene_id, 0])
        texture = appearance.table_texture(512, scene_rng)
        half = scene_rng.uniform(*self.cfg.table_mm, 2)
        background = appearance.background_image((self.camera.height, self.camera.width), scene_rng)
        if self.cfg.clutter == "desk":  # papers, books and mats on the table; a room's clutter behind it
            texture = appearance.dead_leaves(texture, scene_rng, 40, (32.0, 128.0), cover=scene_rng.uniform(0.2, 0.8))
            background = appearance.dead_leaves(background, scene_rng, 1500, (4.0, 200.0))
        return half, texture, background

    def write_scene(self, scene_dir: Path, scene_id: int, progress) -> list[dict[str, int]]:
        cfg, cam = self.cfg, self.camera
        half, texture, background = self.scene_look(scene_id)
        cams, gts, infos, targets = {}, {}, {}, []
        big_K = cam.K + np.array([[0, 0, cam.width], [0, 0, cam.height], [0, 0, 0]])
        for im_id, T_w2c, placements, rng in self._views(scene_id):
            rgb, depth, r = self.render_image(T_w2c, placements, (half, texture), background, rng)
            io.save_rgb(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
            io.save_depth(scene_dir / "depth" / f"{im_id:06d}.png", depth, cfg.depth_scale)
            cams[im_id] = io.SceneCamera(cam.K, cfg.depth_scale, T_w2c[:3, :3], T_w2c[:3, 3])
            gts[im_id], infos[im_id] = [], []
            counts: dict[int, int] = {}
            for i, p in enumerate(placements):
                if not p.gt:
                    continue
                mask = r.masks[i]
                T_m2c = compose(T_w2c, p.T_m2w)
                full = None
                if mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
                    full = self.renderer.silhouette(p.key, T_m2c, big_K, 3 * cam.width, 3 * cam.height)
                if full is not None and not full.any() or full is None and not mask.any():
                    continue  # outside the image
                visib = visib_mask(depth, r.depths[i], cam.K)
                gt_id = len(gts[im_id])
                io.save_mask(scene_dir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", mask)
                io.save_mask(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", visib)
                gts[im_id].append(io.GtPose(int(p.key), T_m2c[:3, :3], T_m2c[:3, 3]))
                info = gt_info(mask, visib, depth, full, (cam.width, cam.height))
                infos[im_id].append(info)
                if info.visib_fract >= TARGET_MIN_VISIB:
                    counts[int(p.key)] = counts.get(int(p.key), 0) + 1
            targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": n} for o, n in sorted(counts.items())]
            progress.update(1)
        io.save_scene_camera(scene_dir / "scene_camera.json", cams)
        io.save_scene_gt(scene_dir / "scene_gt.json", gts)
        io.save_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
        io.save_json(scene_dir / _SCENE_TARGETS, targets)  # collected into test_targets_bop19.json
        return targets

    def write_models(self, out: Path) -> None:
        for o in self.obj_ids:
            shutil.copyfile(self.models_dir / f"obj_{o:06d}.ply", out / f"obj_{o:06d}.ply")
        io.save_models_info(out / "models_info.json", self.infos)


@dataclass(frozen=True)
class ExactView:
    """One rendered view before the sensor model. depth (H, W) float32 mm, exact, 0 = no surface;
    normals (H, W, 3) camera frame, facing the camera (table included); rgb (H, W, 3) uint8; K (3, 3);
    T_w2c (4, 4) mm; placements: the bodies in view (GT instances first); visible (H, W) int32: the
    index in placements of the body seen at each pixel, -1 for the table or nothing."""

    scene_id: int
    im_id: int
    K: np.ndarray
    T_w2c: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    placements: list[Placement]
    visible: np.ndarray


def render_views(models_dir: str | Path, config: SynthConfig = SynthConfig()):
    """Yield the views ``generate_dataset`` would write, as :class:`ExactView` (exact depth and the
    normals the noise model needs) instead of files: to apply several noise models to the same views.
    ``config.noise`` and ``config.depth_scale`` are not used. Raises ConfigError as generate_dataset."""
    config = dataclasses.replace(config, noise="none")
    config.check()
    gen = _Generator(Path(models_dir), config)
    for scene_id in range(config.scenes):
        half, texture, background = gen.scene_look(scene_id)
        for im_id, T_w2c, placements, rng in gen._views(scene_id):
            rgb, depth, r = gen.render_exact(T_w2c, placements, (half, texture), background, rng)
            visible = np.where((r.depth > 0) & (depth == r.depth), r.visible, -1).astype(np.int32)
            yield ExactView(scene_id, im_id, gen.camera.K, T_w2c, rgb, depth, r.normals, placements, visible)


def _config_json(cfg: SynthConfig, models_dir: Path) -> dict:
    """The synth_config.json record: the configuration, the models folder and the parameters of the
    noise preset (``noise_model``: a preset re-tuned under the same name makes other frames)."""
    d = dataclasses.asdict(cfg)
    d.pop("overwrite")
    d["models_dir"] = str(models_dir.resolve())
    d["noise_model"] = preset_parameters(cfg.noise)
    return json.loads(json.dumps(d))


def same_config(stored: dict, cfg: SynthConfig, models_dir: Path) -> bool:
    """Whether a dataset's synth_config.json record ``stored`` is that of ``cfg``; a field the record
    lacks (written before the field existed) counts as its default, except ``noise_model``: a record
    without it may hold another version of the preset."""
    defaults = _config_json(SynthConfig(), models_dir)
    defaults.pop("noise_model")
    return {**defaults, **stored} == _config_json(cfg, models_dir)


def generate_dataset(models_dir: str | Path, out_dir: str | Path, config: SynthConfig = SynthConfig()) -> Path:
    """Write a synthetic BOP dataset.

    Args: models_dir: BOP models folder (obj_XXXXXX.ply, optional models_info.json); out_dir: the
    dataset folder to create (refused when it exists and is not empty, unless config.overwrite);
    config: what to make. Returns: out_dir.
    Layout written: camera.json, models/, test/SCENE/{rgb, depth, mask, mask_visib, scene_camera.json,
    scene_gt.json, scene_gt_info.json}, test_targets_bop19.json, synth_config.json.
    Raises: ConfigError for bad arguments, BopFormatError for unreadable models or camera.
    """
    config.check()
    models_dir, out = Path(models_dir), Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not config.overwrite:
        raise ConfigError(f"synth: output {out} exists and is not empty; pass --overwrite to replace it")
    gen = _Generator(models_dir, config)
    work = out.parent / f".{out.name}.partial"
    record = _config_json(config, models_dir)
    if work.exists():
        try:
            same = same_config(json.loads((work / "synth_config.json").read_text()), config, models_dir)
        except (OSError, json.JSONDecodeError):
            same = False
        if not same:
            shutil.rmtree(work)
    (work / "models").mkdir(parents=True, exist_ok=True)
    io.save_json(work / "synth_config.json", record)
    io.save_camera(work / "camera.json", dataclasses.replace(gen.camera, depth_scale=config.depth_scale))
    gen.write_models(work / "models")
    targets = []
    with tqdm(total=config.scenes * config.images, desc="synth", unit="img") as progress:
        for scene_id in range(config.scenes):
            final = work / "test" / f"{scene_id:06d}"
            if not final.exists():
                tmp = work / "test" / f".{scene_id:06d}.tmp"
                if tmp.exists():
                    shutil.rmtree(tmp)
                gen.write_scene(tmp, scene_id, progress)
                tmp.rename(final)
            else:
                progress.update(config.images)
            targets += io.load_test_targets(final / _SCENE_TARGETS)
    for scene_id in range(config.scenes):
        (work / "test" / f"{scene_id:06d}" / _SCENE_TARGETS).unlink()
    io.save_test_targets(work / "test_targets_bop19.json", targets)
    if out.exists():
        trash = out.parent / f".{out.name}.old"
        shutil.rmtree(trash, ignore_errors=True)
        out.rename(trash)
        work.rename(out)
        shutil.rmtree(trash)
    else:
        work.rename(out)
    return out
