"""A tiny synthetic BOP dataset (procedural coloured boxes and a cylinder, 160x120 px) for the
segmentation tests: rendered with the project's renderer, written with patchvote.bop.io."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from patchvote.bop import io
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.segment.coco import mask_bbox
from patchvote.synth.render import Renderer

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
COLORS = {1: (0.9, 0.2, 0.1), 2: (0.1, 0.8, 0.2), 3: (0.2, 0.3, 0.9)}


def _meshes() -> dict[int, trimesh.Trimesh]:
    return {1: trimesh.creation.box((60, 40, 30)), 2: trimesh.creation.cylinder(20, 60, sections=24),
            3: trimesh.creation.box((30, 30, 70))}


def _as_mesh(t: trimesh.Trimesh, color) -> Mesh:
    v = np.asarray(t.vertices, dtype=np.float64)
    return Mesh(v, np.asarray(t.faces, dtype=np.int64), np.asarray(t.vertex_normals, dtype=np.float64),
                np.tile(np.asarray(color, dtype=np.float64), (len(v), 1)))


def write_dataset(root: Path, n_frames: int = 4, seed: int = 0) -> Path:
    """A BOP dataset at ``root`` with one test scene of ``n_frames`` frames, 2-3 objects each."""
    rng = np.random.default_rng(seed)
    meshes = {o: _as_mesh(t, COLORS[o]) for o, t in _meshes().items()}
    (root / "models").mkdir(parents=True)
    infos = {}
    for o, t in _meshes().items():
        t.export(root / "models" / f"obj_{o:06d}.ply")
        lo, hi = t.bounds
        infos[o] = io.ModelInfo(float(np.linalg.norm(hi - lo)), lo, hi - lo)
    io.save_models_info(root / "models" / "models_info.json", infos)
    io.save_camera(root / "camera.json", io.Camera(K, W, H, 1.0))
    renderer = Renderer(meshes)
    scene = root / "test" / "000001"
    cams, gts, gt_infos = {}, {}, {}
    for im in range(n_frames):
        objs = rng.permutation([1, 2, 3])[: rng.integers(2, 4)]
        poses = []
        for j, o in enumerate(objs):
            T = np.eye(4)
            T[:3, :3] = axis_angle_to_matrix(rng.normal(size=3))
            T[:3, 3] = [(j - 1) * 70 + rng.uniform(-10, 10), rng.uniform(-20, 20), rng.uniform(450, 550)]
            poses.append((int(o), T))
        r = renderer.render(K, W, H, poses)
        shade = np.clip(np.abs(r.normals[..., 2:3]), 0.3, 1.0)
        bg = rng.uniform(0.3, 0.6, 3) + 0.1 * rng.standard_normal((H, W, 3))
        rgb = np.where(r.visible[..., None] >= 0, r.colors * shade, bg)
        io.save_rgb(scene / "rgb" / f"{im:06d}.png", np.clip(rgb * 255, 0, 255).astype(np.uint8))
        io.save_depth(scene / "depth" / f"{im:06d}.png", r.depth, 1.0)
        cams[im] = io.SceneCamera(K, 1.0)
        gts[im], gt_infos[im] = [], []
        for i, (o, T) in enumerate(poses):
            visib = r.visible == i
            io.save_mask(scene / "mask" / f"{im:06d}_{i:06d}.png", r.masks[i])
            io.save_mask(scene / "mask_visib" / f"{im:06d}_{i:06d}.png", visib)
            n_all, n_vis = int(r.masks[i].sum()), int(visib.sum())
            gts[im].append(io.GtPose(o, T[:3, :3], T[:3, 3]))
            gt_infos[im].append(io.GtInfo(tuple(mask_bbox(r.masks[i])), tuple(mask_bbox(visib)), n_all, n_vis, n_vis, n_vis / max(n_all, 1)))
    io.save_scene_camera(scene / "scene_camera.json", cams)
    io.save_scene_gt(scene / "scene_gt.json", gts)
    io.save_scene_gt_info(scene / "scene_gt_info.json", gt_infos)
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("bop") / "tiny")


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A tiny MobileNet Mask R-CNN trained one epoch (2 steps of 2 images, 120 px) by the CLI."""
    from patchvote.cli import main

    out = tmp_path_factory.mktemp("ckpt") / "maskrcnn"
    assert main(["segment", "train", "--dataset", str(tiny_dataset), "--out", str(out), "--epochs", "1",
                 "--batch", "2", "--min-size", "120", "--max-size", "160"]) == 0
    return out
