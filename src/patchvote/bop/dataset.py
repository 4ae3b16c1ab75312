"""A BOP dataset on disk: its camera, models and the frames of one split, with ground truth.

Layout (bop_toolkit): ``ROOT/camera.json``, ``ROOT/models/{models_info.json, obj_OBJID.ply}``,
``ROOT/SPLIT/SCENE/{rgb, depth, mask, mask_visib, scene_camera.json, scene_gt.json,
scene_gt_info.json}``, ``ROOT/test_targets_bop19.json``. Ids are zero-padded to 6 digits.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from patchvote.bop import io
from patchvote.errors import BopFormatError
from patchvote.geometry.mesh import Mesh

__all__ = ["VISIB_GT_MIN", "Instance", "Frame", "BopDataset", "visible_counts"]

VISIB_GT_MIN = 0.1  # a ground truth at least this visible is a target (BOP's visib_gt_min)


def visible_counts(gts: list[io.GtPose], infos: list[io.GtInfo], visib_min: float = VISIB_GT_MIN) -> dict[int, int]:
    """One image's targets by the project's one rule: obj_id -> the number of its ground truths at
    least ``visib_min`` visible (objects with none are left out)."""
    counts: dict[int, int] = {}
    for g, info in zip(gts, infos):
        if info.visib_fract >= visib_min:
            counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
    return counts


@dataclass(frozen=True)
class Instance:
    """One annotated object instance in a frame. T_m2c (4, 4) mm; masks (H, W) bool or None."""

    gt_id: int
    obj_id: int
    T_m2c: np.ndarray
    mask: np.ndarray | None
    mask_visib: np.ndarray | None
    info: io.GtInfo | None


@dataclass(frozen=True)
class Frame:
    """One RGB-D image. rgb (H, W, 3) uint8 or None; depth (H, W) float32 mm (0 = missing) or None."""

    scene_id: int
    im_id: int
    K: np.ndarray
    rgb: np.ndarray | None
    depth: np.ndarray | None
    instances: tuple[Instance, ...]


class BopDataset:
    """Read access to a BOP dataset folder. ``split`` is e.g. 'test' or 'train_pbr'."""

    def __init__(self, root: str | Path, split: str = "test", models_dir: str = "models"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(self.root, "dataset folder not found")
        self.split = split
        self.models_dir = self.root / models_dir

    # ------------------------------------------------------------------------------ dataset level
    @cached_property
    def camera(self) -> io.Camera:
        return io.load_camera(self.root / "camera.json")

    @cached_property
    def models_info(self) -> dict[int, io.ModelInfo]:
        return io.load_models_info(self.models_dir / "models_info.json")

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def model(self, obj_id: int) -> Mesh:
        if obj_id not in self.models_info:
            raise BopFormatError(self.models_dir / "models_info.json", f"unknown object id {obj_id}; "
                                 f"known: {sorted(self.models_info)}")
        return io.load_model(self.model_path(obj_id))

    def test_targets(self) -> list[dict[str, int]]:
        return io.load_test_targets(self.root / "test_targets_bop19.json")

    def targets(self, targets_file: str | Path | None = None, visib_min: float = VISIB_GT_MIN) -> tuple[list[dict[str, int]], str]:
        """What estimation finds and evaluation scores, one rule for both: ``targets_file``, else the
        dataset's test_targets_bop19.json, else, image by image, the objects with ground truths at
        least ``visib_min`` visible (:func:`visible_counts`). Returns: targets {scene_id, im_id,
        obj_id, inst_count}, and where they came from."""
        path = Path(targets_file) if targets_file else self.root / "test_targets_bop19.json"
        if targets_file or path.exists():
            return io.load_test_targets(path), path.name
        targets = []
        for scene_id in self.scene_ids():
            gts = self.scene_gt(scene_id)
            if not gts:
                continue
            info_path = self.scene_dir(scene_id) / "scene_gt_info.json"
            if not info_path.exists():
                raise BopFormatError(info_path, "missing; without test_targets_bop19.json the targets are the ground "
                                                f"truths at least {visib_min:g} visible (or give a targets file)")
            infos = self.scene_gt_info(scene_id)
            for im_id in sorted(gts):
                counts = visible_counts(gts[im_id], infos.get(im_id, []), visib_min)
                targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": n} for o, n in sorted(counts.items())]
        return targets, f"derived from scene_gt_info.json (visib_fract >= {visib_min:g})"

    # -------------------------------------------------------------------------------- scene level
    def scene_ids(self) -> list[int]:
        split = self.root / self.split
        if not split.is_dir():
            raise BopFormatError(split, "split folder not found")
        return sorted(int(p.name) for p in split.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / f"{scene_id:06d}"

    def scene_camera(self, scene_id: int) -> dict[int, io.SceneCamera]:
        return io.load_scene_camera(self.scene_dir(scene_id) / "scene_camera.json")

    def scene_gt(self, scene_id: int) -> dict[int, list[io.GtPose]]:
        path = self.scene_dir(scene_id) / "scene_gt.json"
        return io.load_scene_gt(path) if path.exists() else {}

    def scene_gt_info(self, scene_id: int) -> dict[int, list[io.GtInfo]]:
        path = self.scene_dir(scene_id) / "scene_gt_info.json"
        return io.load_scene_gt_info(path) if path.exists() else {}

    def _image(self, scene_id: int, folder: str, im_id: int, suffixes=(".png", ".jpg", ".tif")) -> Path | None:
        for s in suffixes:
            p = self.scene_dir(scene_id) / folder / f"{im_id:06d}{s}"
            if p.exists():
                return p
        return None

    # -------------------------------------------------------------------------------- frame level
    def frames(self, scene_ids: list[int] | None = None, im_ids: dict[int, set[int]] | None = None,
               load_rgb: bool = True, load_masks: bool = True) -> Iterator[Frame]:
        """Iterate the frames of the split, scene by scene, in image-id order.

        Args: scene_ids: restrict to these scenes; im_ids: scene -> image ids to keep; load_rgb /
        load_masks: skip reading those files when not needed.
        """
        for scene_id in scene_ids if scene_ids is not None else self.scene_ids():
            cams, gts, infos = self.scene_camera(scene_id), self.scene_gt(scene_id), self.scene_gt_info(scene_id)
            for im_id in sorted(cams):
                if im_ids is not None and im_id not in im_ids.get(scene_id, ()):
                    continue
                yield self.frame(scene_id, im_id, cams[im_id], gts.get(im_id, []), infos.get(im_id), load_rgb, load_masks)

    def frame(self, scene_id: int, im_id: int, cam: io.SceneCamera | None = None, gts: list[io.GtPose] | None = None,
              infos: list[io.GtInfo] | None = None, load_rgb: bool = True, load_masks: bool = True) -> Frame:
        """One frame; the scene files are read when ``cam``/``gts``/``infos`` are not given."""
        if cam is None:
            cams = self.scene_camera(scene_id)
            if im_id not in cams:
                raise BopFormatError(self.scene_dir(scene_id) / "scene_camera.json", f"no image {im_id}")
            cam = cams[im_id]
            gts = self.scene_gt(scene_id).get(im_id, [])
            infos = self.scene_gt_info(scene_id).get(im_id)
        gts = gts or []
        depth_path = self._image(scene_id, "depth", im_id, (".png",))
        depth = io.load_depth(depth_path, cam.depth_scale) if depth_path else None
        rgb_path = self._image(scene_id, "rgb", im_id) if load_rgb else None
        rgb = io.load_rgb(rgb_path) if rgb_path else None
        shape = depth.shape if depth is not None else (rgb.shape[:2] if rgb is not None else None)
        if rgb is not None and depth is not None and rgb.shape[:2] != depth.shape:
            raise BopFormatError(rgb_path, f"rgb of shape {rgb.shape[:2]} does not match depth {depth.shape}")
        if infos is not None and len(infos) != len(gts):
            raise BopFormatError(self.scene_dir(scene_id) / "scene_gt_info.json",
                                 f"image {im_id} has {len(infos)} entries, scene_gt.json has {len(gts)}")
        instances = []
        for gt_id, gt in enumerate(gts):
            masks = []
            for folder in ("mask", "mask_visib"):
                p = self.scene_dir(scene_id) / folder / f"{im_id:06d}_{gt_id:06d}.png"
                masks.append(io.load_mask(p, shape) if load_masks and p.exists() else None)
            instances.append(Instance(gt_id, gt.obj_id, gt.T_m2c, masks[0], masks[1], infos[gt_id] if infos else None))
        return Frame(scene_id, im_id, cam.K, rgb, depth, tuple(instances))
