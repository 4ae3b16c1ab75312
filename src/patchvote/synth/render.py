"""Depth, mask, normal and colour rendering of posed meshes by ray casting (Open3D RaycastingScene).

Each mesh gets one ray-casting scene, built once in its own model frame; an instance is rendered by
casting the camera rays, moved into the model frame, over the instance's projected bounding box only.
Rays have camera-frame direction ``K^-1 (u, v, 1)``, so the hit distance is the depth z in mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull, QhullError

from patchvote.geometry.camera import pixel_rays
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import transform_points

__all__ = ["Renderer", "Rendering"]


@dataclass(frozen=True)
class Rendering:
    """depth (H, W) float32 mm, 0 where nothing is hit; visible (H, W) int32: index of the instance
    seen at each pixel, -1 for none; masks: per instance (H, W) bool silhouette ignoring occlusion;
    normals (H, W, 3) unit, camera frame, facing the camera; colors (H, W, 3) float in [0, 1] (mesh
    vertex colours, grey when the mesh has none); depths: per instance (H, W) float32 mm, the
    instance's own depth ignoring occlusion, 0 outside its silhouette."""

    depth: np.ndarray
    visible: np.ndarray
    masks: list[np.ndarray]
    normals: np.ndarray
    colors: np.ndarray
    depths: list[np.ndarray]


class _MeshScene:
    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        # The convex hull's vertices bound the silhouette tightly (far fewer rays than the box's corners).
        try:
            self.corners = mesh.vertices[ConvexHull(mesh.vertices).vertices]
        except QhullError:  # flat or degenerate mesh
            lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
            self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.face_normals = mesh.face_normals
        self.colors = mesh.vertex_colors


class Renderer:
    """Renders posed meshes. ``meshes`` maps a key (e.g. obj_id) to a Mesh in its model frame, mm."""

    def __init__(self, meshes: dict[object, Mesh]):
        self._scenes = {key: _MeshScene(m) for key, m in meshes.items()}

    def _window(self, s: _MeshScene, T_m2c: np.ndarray, K: np.ndarray, w: int, h: int):
        c = transform_points(T_m2c, s.corners)
        if np.any(c[:, 2] <= 1e-3):  # partly behind the camera: cast the whole image
            return 0, 0, w, h
        uv = c[:, :2] / c[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
        return max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)

    def _cast(self, s: _MeshScene, T: np.ndarray, K: np.ndarray, width: int, height: int):
        """Cast the rays of the instance's window. Returns: window (u0, v0, u1, v1), hit dict, camera
        ray directions (h, w, 3) with z = 1; None when the window is empty."""
        u0, v0, u1, v1 = self._window(s, T, K, width, height)
        if u1 <= u0 or v1 <= v0:
            return None
        d_cam = pixel_rays(K, width, height)[v0:v1, u0:u1]
        R, t = T[:3, :3], T[:3, 3]
        rays = np.empty(d_cam.shape[:2] + (6,), dtype=np.float32)
        rays[..., :3] = -R.T @ t
        rays[..., 3:] = d_cam @ R.astype(np.float32)
        return (u0, v0, u1, v1), s.scene.cast_rays(o3d.core.Tensor(rays)), d_cam

    def silhouette(self, key: object, T_m2c: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """The instance's silhouette alone. Args: mesh key; T_m2c (4, 4) mm; K (3, 3); image size px.
        Returns: (H, W) bool."""
        mask = np.zeros((height, width), dtype=bool)
        cast = self._cast(self._scenes[key], np.asarray(T_m2c, float), np.asarray(K, float), width, height)
        if cast is not None:
            (u0, v0, u1, v1), hit, _ = cast
            mask[v0:v1, u0:u1] = np.isfinite(hit["t_hit"].numpy())
        return mask

    def render(self, K: np.ndarray, width: int, height: int, instances: list[tuple[object, np.ndarray]]) -> Rendering:
        """Args: K (3, 3); image size px; instances: (mesh key, T_m2c (4, 4) mm). Returns: Rendering."""
        K = np.asarray(K, dtype=np.float64)
        depth = np.full((height, width), np.inf, dtype=np.float32)
        visible = np.full((height, width), -1, dtype=np.int32)
        normals = np.zeros((height, width, 3), dtype=np.float32)
        colors = np.zeros((height, width, 3), dtype=np.float32)
        # Nearest first, so that fewer hits are shaded and then overwritten by a nearer instance.
        order = sorted(range(len(instances)), key=lambda j: float(np.asarray(instances[j][1])[2, 3]))
        masks: list = [None] * len(instances)
        depths: list = [None] * len(instances)
        for i in order:
            key, T = instances[i]
            s = self._scenes[key]
            T = np.asarray(T, dtype=np.float64)
            mask = np.zeros((height, width), dtype=bool)
            own = np.zeros((height, width), dtype=np.float32)
            masks[i], depths[i] = mask, own
            cast = self._cast(s, T, K, width, height)
            if cast is None:
                continue
            (u0, v0, u1, v1), hit, d_cam = cast
            z = hit["t_hit"].numpy()
            ok = np.isfinite(z)
            mask[v0:v1, u0:u1] = ok
            own[v0:v1, u0:u1] = np.where(ok, z, 0.0)
            win = depth[v0:v1, u0:u1]
            front = ok & (z < win)
            if not front.any():
                continue
            win[front] = z[front]
            visible[v0:v1, u0:u1][front] = i
            R = T[:3, :3]
            prim = hit["primitive_ids"].numpy()[front].astype(np.int64)
            n_cam = s.face_normals[prim] @ R.T
            n_cam *= np.where((n_cam * d_cam[front]).sum(-1) > 0, -1.0, 1.0)[:, None]  # face the camera
            normals[v0:v1, u0:u1][front] = n_cam
            if s.colors is not None:
                uv = hit["primitive_uvs"].numpy()[front]
                tri = s.mesh.faces[prim]
                col = (s.colors[tri[:, 0]] * (1 - uv[:, :1] - uv[:, 1:]) + s.colors[tri[:, 1]] * uv[:, :1]
                       + s.colors[tri[:, 2]] * uv[:, 1:])
            else:
                col = np.full((int(front.sum()), 3), 0.6)
            colors[v0:v1, u0:u1][front] = col
        depth[~np.isfinite(depth)] = 0.0
        return Rendering(depth, visible, masks, normals, colors, depths)
