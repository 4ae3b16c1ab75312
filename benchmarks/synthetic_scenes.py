"""Synthetic BOP test scenes for the segmentation benchmarks: real LM-O models (../shared/data/lmo)
at random poses over a tilted textured table plane, rendered with patchvote.synth.render, with RGB
(vertex colours, Lambert shading, noisy background), exact or noisy depth, mask and mask_visib.

Depth noise here is deliberately simple: lateral jitter (each pixel takes the depth of a neighbour
offset by a rounded N(0, 0.5 px) shift: ragged depth edges) and axial N(0, 1 mm + 2.5e-6 mm^-1 (z - 400)^2).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.segment.coco import mask_bbox
from patchvote.synth.render import Renderer

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


def _plane() -> Mesh:
    t = trimesh.creation.box((4000, 4000, 1))
    v = np.asarray(t.vertices, dtype=np.float64)
    return Mesh(v, np.asarray(t.faces, dtype=np.int64), np.asarray(t.vertex_normals, dtype=np.float64), None)


def noisy_depth(depth: np.ndarray, rng: np.random.Generator, lateral_px: float = 0.5) -> np.ndarray:
    """Args: depth (H, W) mm exact, 0 = none. Returns: (H, W) float32 mm with lateral and axial noise."""
    h, w = depth.shape
    vv, uu = np.mgrid[0:h, 0:w]
    du, dv = np.rint(rng.normal(0, lateral_px, (2, h, w))).astype(int)
    d = depth[np.clip(vv + dv, 0, h - 1), np.clip(uu + du, 0, w - 1)].astype(np.float64)
    sigma = 1.0 + 2.5e-6 * (d - 400.0) ** 2
    d = np.where(d > 0, d + rng.normal(0, 1, d.shape) * sigma, 0.0)
    return d.astype(np.float32)


def write_scenes(root: Path, obj_ids: list[int], n_frames: int, seed: int, noise: bool = True,
                 scene_id: int = 1, split: str = "test") -> BopDataset:
    """Render ``n_frames`` frames of 2-len(obj_ids) objects each into ``root`` (a BOP dataset; models
    copied from LM-O). Returns: the dataset."""
    rng = np.random.default_rng(seed)
    cam = io.load_camera(LMO / "camera.json")
    infos = io.load_models_info(LMO / "models" / "models_info.json")
    meshes = {o: io.load_model(LMO / "models" / f"obj_{o:06d}.ply") for o in obj_ids}
    if not (root / "models" / "models_info.json").exists():
        (root / "models").mkdir(parents=True, exist_ok=True)
        for o in obj_ids:
            (root / "models" / f"obj_{o:06d}.ply").write_bytes((LMO / "models" / f"obj_{o:06d}.ply").read_bytes())
        io.save_models_info(root / "models" / "models_info.json", {o: infos[o] for o in obj_ids})
        io.save_camera(root / "camera.json", cam)
    renderer = Renderer({**meshes, "plane": _plane()})
    K, w, h = cam.K, cam.width, cam.height
    scene = root / split / f"{scene_id:06d}"
    cams, gts, gt_infos = {}, {}, {}
    for im in tqdm(range(n_frames), desc=f"rendering scene {scene_id}"):
        n = int(rng.integers(2, len(obj_ids) + 1))
        objs = rng.permutation(obj_ids)[:n]
        z_table = rng.uniform(950, 1250)
        poses = []
        for o in objs:
            T = np.eye(4)
            T[:3, :3] = axis_angle_to_matrix(rng.normal(size=3) * 2)
            z = rng.uniform(600, z_table - 150)
            T[:3, 3] = [rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.25, 0.25) * z, z]
            poses.append((int(o), T))
        T_plane = np.eye(4)
        T_plane[:3, :3] = axis_angle_to_matrix(np.array([rng.uniform(-0.6, -0.3), rng.uniform(-0.2, 0.2), 0]))
        T_plane[:3, 3] = [0, 0, z_table]
        r = renderer.render(K, w, h, poses + [("plane", T_plane)])
        light = rng.normal(size=3)
        light = light / np.linalg.norm(light) * np.sign(-light[2] + 1e-9)
        shade = 0.35 + 0.65 * np.clip(-(r.normals @ light), 0, 1)[..., None]
        yy, xx = np.mgrid[0:h, 0:w] / 80.0
        phase = rng.uniform(0, 6.3, (3, 2))
        bg = np.stack([0.45 + 0.25 * np.sin(xx * rng.uniform(0.3, 2) + phase[c, 0]) * np.cos(yy * rng.uniform(0.3, 2) + phase[c, 1])
                       for c in range(3)], -1) + 0.05 * rng.standard_normal((h, w, 3))
        on_obj = (r.visible >= 0) & (r.visible < len(poses))
        rgb = np.where(on_obj[..., None], r.colors * shade, bg * (0.6 + 0.4 * shade))
        rgb = rgb * rng.uniform(0.7, 1.3) + 0.02 * rng.standard_normal(rgb.shape)
        io.save_rgb(scene / "rgb" / f"{im:06d}.png", np.clip(rgb * 255, 0, 255).astype(np.uint8))
        depth = noisy_depth(r.depth, rng) if noise else r.depth
        io.save_depth(scene / "depth" / f"{im:06d}.png", depth, 1.0)
        cams[im] = io.SceneCamera(K, 1.0)
        gts[im], gt_infos[im] = [], []
        for i, (o, T) in enumerate(poses):
            visib = r.visible == i
            io.save_mask(scene / "mask" / f"{im:06d}_{i:06d}.png", r.masks[i])
            io.save_mask(scene / "mask_visib" / f"{im:06d}_{i:06d}.png", visib)
            n_all, n_vis = int(r.masks[i].sum()), int(visib.sum())
            gts[im].append(io.GtPose(o, T[:3, :3], T[:3, 3]))
            gt_infos[im].append(io.GtInfo(tuple(mask_bbox(r.masks[i])), tuple(mask_bbox(visib)), n_all, n_vis, n_vis,
                                          n_vis / max(n_all, 1)))
    io.save_scene_camera(scene / "scene_camera.json", cams)
    io.save_scene_gt(scene / "scene_gt.json", gts)
    io.save_scene_gt_info(scene / "scene_gt_info.json", gt_infos)
    return BopDataset(root, split)


class SurfaceDistance:
    """Exact distance (mm) of camera-frame points to the GT-posed model surfaces of a dataset."""

    def __init__(self, dataset: BopDataset, obj_ids: list[int]):
        import open3d as o3d

        self._o3d = o3d
        self.scenes = {}
        for o in obj_ids:
            m = dataset.model(o)
            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
            self.scenes[o] = s

    def __call__(self, obj_id: int, T_m2c: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Args: points (N, 3) mm camera frame; T_m2c (4, 4). Returns: (N,) mm."""
        from patchvote.geometry.se3 import invert, transform_points

        local = transform_points(invert(T_m2c), points).astype(np.float32)
        return self.scenes[obj_id].compute_distance(self._o3d.core.Tensor(local)).numpy()
