"""What a run saw, in 3D: a Rerun recording (``.rrd``, opened with the Rerun viewer, ``rerun FILE.rrd``)
of frames and the poses estimated in them, for ``patchvote show --rerun`` and ``estimate-bag --rerun``.

Entities, per frame on the timeline ``frame`` (and ``stamp``, the frame's time, when it has one), in the
camera frame, millimetres (x right, y down, z forward):
- ``world/camera``: the pinhole camera (K, image size);
- ``world/scene``: the frame's depth as points, coloured by the RGB image when there is one;
- ``world/estimates/N_obj_XXXXXX``: the N-th pose of the frame (by decreasing score): its transform and,
  below it, ``mesh`` (the model, coloured from red at score 0 to green at 1) and ``label``;
- ``world/ground_truth/N_obj_XXXXXX``: ground-truth poses (white meshes), when known;
- ``world/votes/N_obj_XXXXXX`` and ``world/clusters/N_obj_XXXXXX``: 3DPVNet's pose votes (their
  translations, coloured by cluster, the six largest in colour) and the clusters' centres, when an
  estimator is given, voted on the frame's points within 0.6 d of the pose's model centre;
- ``overlay``: the 2D picture of ``patchvote show`` (silhouette contours and legend).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from tqdm import tqdm

from patchvote.errors import EstimationError
from patchvote.geometry.camera import depth_to_cloud
from patchvote.geometry.mesh import Mesh

__all__ = ["SceneFrame", "SceneRecording", "write_recording", "score_colour", "SCENE_POINTS"]

SCENE_POINTS = 40_000  # most scene points logged per frame (a random subset of the valid depth pixels)
GT_COLOUR = (235, 235, 235)
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (23, 190, 207))
OTHER_VOTES = (158, 158, 158)


@dataclass(frozen=True)
class SceneFrame:
    """One frame to log. index: its place on the timeline; stamp_ns: its time or None; K (3, 3); depth
    (H, W) mm or None (no scene points); rgb (H, W, 3) uint8 or None (neither: no camera); poses:
    (obj_id, score, T_m2c (4, 4) mm), best first; ground_truth: (obj_id, T_m2c); overlay: the 2D picture
    (H', W, 3) uint8 RGB, or None to draw one (every pose yellow, as without ground truth)."""

    index: int
    stamp_ns: int | None
    K: np.ndarray
    depth: np.ndarray | None
    rgb: np.ndarray | None
    poses: list[tuple[int, float, np.ndarray]]
    ground_truth: list[tuple[int, np.ndarray]] = field(default_factory=list)
    overlay: np.ndarray | None = None


def score_colour(score: float) -> tuple[int, int, int]:
    """Score in [0, 1] -> RGB, red (0) through yellow (0.5) to green (1)."""
    s = float(np.clip(score, 0.0, 1.0))
    return (int(255 * min(1.0, 2 * (1 - s))), int(220 * min(1.0, 2 * s)), 40)


class SceneRecording:
    """A Rerun recording written to ``path`` (a temporary file beside it until :meth:`close`), for the
    models ``meshes`` (obj_id -> Mesh, mm); ``estimator``: a PatchVoteEstimator to log the votes with, or
    None."""

    def __init__(self, path: str | Path, meshes: dict[int, Mesh], estimator=None, application: str = "patchvote"):
        import rerun as rr

        self.rr, self.path, self.meshes, self.estimator = rr, Path(path), meshes, estimator
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.partial")
        self.rec = rr.RecordingStream(application)
        self.rec.save(str(self._tmp))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._renderer = None

    def log(self, f: SceneFrame) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=f.index)
        if f.stamp_ns is not None:
            rec.set_time("stamp", timestamp=np.datetime64(int(f.stamp_ns), "ns"))
        image = f.depth if f.depth is not None else f.rgb
        if image is not None:
            h, w = image.shape[:2]
            rec.log("world/camera", rr.Pinhole(image_from_camera=np.asarray(f.K, np.float32), resolution=[w, h]))
        points = np.zeros((0, 3))
        if f.depth is not None:
            points, pixels = depth_to_cloud(f.depth, f.K)
            keep = np.random.default_rng(f.index).choice(len(points), min(len(points), SCENE_POINTS), replace=False)
            colours = f.rgb[pixels[keep, 1], pixels[keep, 0]] if f.rgb is not None else (120, 140, 170)
            rec.log("world/scene", rr.Points3D(points[keep], colors=colours, radii=rr.Radius.ui_points(1.5)))
        for entity in ("world/estimates", "world/ground_truth", "world/votes", "world/clusters"):
            rec.log(entity, rr.Clear(recursive=True))
        for n, (obj_id, score, T) in enumerate(f.poses):
            name = f"{n}_obj_{obj_id:06d}"
            self._model(f"world/estimates/{name}", obj_id, T, (*score_colour(score), 255))
            rec.log(f"world/estimates/{name}/label", rr.Points3D([[0, 0, 0]], labels=[f"obj {obj_id} {score:.2f}"],
                                                                 colors=[score_colour(score)]))
            if self.estimator is not None:
                self._votes(name, obj_id, T, points)
        for n, (obj_id, T) in enumerate(f.ground_truth):
            if obj_id in self.meshes:
                self._model(f"world/ground_truth/{n}_obj_{obj_id:06d}", obj_id, T, (*GT_COLOUR, 110))
        rec.log("overlay", rr.Image(f.overlay if f.overlay is not None else self._overlay(f)))

    def _model(self, entity: str, obj_id: int, T: np.ndarray, rgba: tuple[int, int, int, int]) -> None:
        rr, m = self.rr, self.meshes[obj_id]
        self.rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.rec.log(f"{entity}/mesh", rr.Mesh3D(vertex_positions=m.vertices, triangle_indices=m.faces,
                                                 vertex_normals=m.vertex_normals, albedo_factor=rgba))

    def _votes(self, name: str, obj_id: int, T: np.ndarray, points: np.ndarray) -> None:
        from patchvote.voting import cluster_votes

        est, rr = self.estimator, self.rr
        o = est.objects[obj_id]
        lo, hi = o.mesh.vertices.min(axis=0), o.mesh.vertices.max(axis=0)
        centre = T[:3, :3] @ ((lo + hi) / 2) + T[:3, 3]
        near = points[np.linalg.norm(points - centre, axis=1) < 0.6 * o.info.diameter]
        try:
            _, P, weights = est.vote(obj_id, near)
        except EstimationError:
            return
        if not len(P):
            return
        clusters = cluster_votes(P, o.info.diameter, est.config.cluster, np.random.default_rng(est.config.seed), weights)
        colours = np.tile(OTHER_VOTES, (len(P), 1))
        for j, cl in reversed(list(enumerate(clusters[: len(PALETTE)]))):  # a vote in several: the largest's
            colours[cl.members] = PALETTE[j]
        self.rec.log(f"world/votes/{name}", rr.Points3D(P[:, :3, 3], colors=colours, radii=rr.Radius.ui_points(2.5)))
        if clusters:
            self.rec.log(f"world/clusters/{name}", rr.Points3D(
                [c.T_m2c[:3, 3] for c in clusters], colors=[PALETTE[j % len(PALETTE)] for j in range(len(clusters))],
                radii=rr.Radius.ui_points(8.0), labels=[f"{c.support:.0f} votes" for c in clusters]))

    def _overlay(self, f: SceneFrame) -> np.ndarray:
        from patchvote.bop.results import ResultRow
        from patchvote.show import colormap_depth, judge, overlay
        from patchvote.synth.render import Renderer

        self._renderer = self._renderer or Renderer(self.meshes)
        rows = [ResultRow(0, f.index, o, s, T[:3, :3], T[:3, 3], 0.0) for o, s, T in f.poses]
        image = f.rgb if f.rgb is not None else colormap_depth(f.depth)
        return overlay(image, f.K, self._renderer, rows, judge(rows, None, {}, {}, {}))

    def close(self) -> Path:
        """Finish the file and move it to ``path``. Returns: path."""
        self.rec.flush()
        self.rec.disconnect()
        os.replace(self._tmp, self.path)
        return self.path


def write_recording(path: str | Path, frames: Iterable[SceneFrame], meshes: dict[int, Mesh], estimator=None,
                    progress: bool = True) -> Path:
    """Log ``frames`` into a Rerun recording at ``path`` (see :class:`SceneRecording`). Returns: path."""
    recording = SceneRecording(path, meshes, estimator)
    for f in tqdm(frames, desc="rerun", unit="frame", disable=not progress):
        recording.log(f)
    return recording.close()
