"""Where the object masks of a frame come from, behind one interface (``--masks`` of ``patchvote estimate``):

- ``gt``: the dataset's ground-truth ``mask_visib`` (score 1);
- ``PATH.json``: an external segmentation results file (BOP/COCO format, see patchvote.segment.coco);
- ``maskrcnn:CKPT``: our Mask R-CNN (patchvote.segment.maskrcnn) run on the frame's RGB image.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.errors import ConfigError, EstimationError
from patchvote.segment.coco import Segmentation, read_segmentations
from patchvote.segment.maskrcnn import load_segmenter, predict

__all__ = ["Detection", "MaskSource", "GtMasks", "SegmentationFile", "MaskRCNNMasks", "open_mask_source"]


@dataclass(frozen=True)
class Detection:
    """One object instance found in a frame. mask (H, W) bool; score in [0, 1], higher is better."""

    obj_id: int
    mask: np.ndarray
    score: float


class MaskSource(abc.ABC):
    """Gives the masks of the requested objects in a frame. ``name``: the kind of source, 'gt',
    'json' or 'maskrcnn' (what a frame must load for it: mask_visib files, nothing, the RGB image)."""

    name: str = ""

    @abc.abstractmethod
    def masks(self, frame: Frame, obj_ids: list[int] | set[int]) -> list[Detection]:
        """Detections of the objects ``obj_ids`` in ``frame``, best score first; [] when none.
        Masks have the frame's image shape. Raises EstimationError when the frame cannot be used."""

    def cannot(self, obj_id: int) -> str | None:
        """Why this source can never give masks of ``obj_id``; None when it can."""
        return None


def _frame_shape(frame: Frame) -> tuple[int, int]:
    if frame.depth is not None:
        return frame.depth.shape
    if frame.rgb is not None:
        return frame.rgb.shape[:2]
    raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: neither depth nor rgb")


def _ranked(dets: list[Detection]) -> list[Detection]:
    return sorted(dets, key=lambda d: -d.score)


class GtMasks(MaskSource):
    """The ground-truth visible masks (``mask_visib``) of the frame's annotated instances, score 1."""

    name = "gt"

    def masks(self, frame: Frame, obj_ids) -> list[Detection]:
        wanted = set(obj_ids)
        out = []
        for inst in frame.instances:
            if inst.obj_id not in wanted:
                continue
            if inst.mask_visib is None:
                raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: no mask_visib file for "
                                      f"ground-truth instance {inst.gt_id}")
            if inst.mask_visib.any():
                out.append(Detection(inst.obj_id, inst.mask_visib, 1.0))
        return out


class SegmentationFile(MaskSource):
    """Detections read from a BOP/COCO segmentation results file, indexed by (scene_id, image_id).
    Detections scoring below ``score_threshold`` are left out."""

    name = "json"

    def __init__(self, path: str | Path, score_threshold: float = 0.0):
        self.path = Path(path)
        self.score_threshold = score_threshold
        self._index: dict[tuple[int, int], list[Segmentation]] = {}
        for s in read_segmentations(self.path):
            self._index.setdefault((s.scene_id, s.image_id), []).append(s)

    def masks(self, frame: Frame, obj_ids) -> list[Detection]:
        wanted, shape = set(obj_ids), _frame_shape(frame)
        out = []
        for s in self._index.get((frame.scene_id, frame.im_id), []):
            if s.obj_id not in wanted or s.score < self.score_threshold:
                continue
            if s.shape != shape:
                raise EstimationError(f"{self.path}: scene {frame.scene_id} image {frame.im_id}: segmentation of size "
                                      f"{s.shape} does not match the image {shape}")
            out.append(Detection(s.obj_id, s.mask, s.score))
        return _ranked(out)


class MaskRCNNMasks(MaskSource):
    """Our Mask R-CNN run on the frame's RGB image. Objects the checkpoint was not trained on get no
    detection (see ``cannot``); the frame's other objects are segmented as usual."""

    name = "maskrcnn"

    def __init__(self, checkpoint: str | Path, score_threshold: float = 0.5, device: str = "cpu"):
        self.checkpoint = Path(checkpoint)
        self.model, self.config, _, _ = load_segmenter(self.checkpoint)
        self.model.to(device)
        self.device = device
        self.score_threshold = score_threshold

    @property
    def obj_ids(self) -> tuple[int, ...]:
        return self.config.obj_ids

    def cannot(self, obj_id: int) -> str | None:
        if obj_id in self.config.obj_ids:
            return None
        return f"{self.checkpoint}: the Mask R-CNN was trained for objects {list(self.config.obj_ids)}, not {obj_id}"

    def masks(self, frame: Frame, obj_ids) -> list[Detection]:
        wanted = set(obj_ids) & set(self.config.obj_ids)
        if not wanted:
            return []
        if frame.rgb is None:
            raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: no rgb image for Mask R-CNN")
        dets = predict(self.model, self.config, frame.rgb, self.score_threshold)
        return _ranked([Detection(o, m, s) for o, s, m in dets if o in wanted])


def open_mask_source(spec: str, dataset: BopDataset | None = None, score_threshold: float | None = None) -> MaskSource:
    """Parse a ``--masks`` value: 'gt', 'maskrcnn:CKPT' or the path of a segmentation JSON file.
    ``dataset``: when given, a Mask R-CNN checkpoint sharing no object with it is refused.
    ``score_threshold``: None keeps each source's default (JSON 0, Mask R-CNN 0.5).
    Raises ConfigError for an unknown spec, CheckpointError / BopFormatError for unreadable files."""
    kw = {} if score_threshold is None else {"score_threshold": score_threshold}
    if spec == "gt":
        return GtMasks()
    if spec.startswith("maskrcnn:"):
        src = MaskRCNNMasks(spec[len("maskrcnn:"):], **kw)
        if dataset is not None and not set(src.obj_ids) & set(dataset.models_info):
            raise ConfigError(f"{src.checkpoint}: trained for objects {list(src.obj_ids)}, none of which is in "
                              f"{dataset.root} (objects {sorted(dataset.models_info)})")
        return src
    path = Path(spec)
    if path.suffix == ".json":
        if not path.is_file():
            raise ConfigError(f"--masks: segmentation file {path} not found")
        return SegmentationFile(path, **kw)
    raise ConfigError(f"--masks: expected 'gt', 'maskrcnn:CHECKPOINT' or a segmentation .json file, got '{spec}'")
