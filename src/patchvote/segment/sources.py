"""Where the object masks of a frame come from, behind one interface (``--masks`` of ``patchvote estimate``):

- ``gt``: the dataset's ground-truth ``mask_visib`` (score 1);
- ``PATH.json``: an external segmentation results file (BOP/COCO format, see patchvote.segment.coco);
- ``maskrcnn:CKPT[,CKPT...][,flip=0][,appearance=0]``: our Mask R-CNN (patchvote.segment.maskrcnn) run on the
  frame's RGB image and its mirror image, its detections checked against the renders (flip=0: the image
  alone; appearance=0: unchecked; several checkpoints: their ensemble, maskrcnn.Segmenter);
- ``plane`` (or ``plane:name=value,...``): class-agnostic components standing on the frame's support
  plane (patchvote.segment.plane), offered to every requested object;
- ``none`` (or ``none:name=value,...``, the plane's options): no mask, the whole scene: every valid
  depth pixel but the support plane and its walls when there is one; the estimator searches it.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.errors import BopFormatError, ConfigError, EstimationError
from patchvote.segment.coco import Segmentation, read_segmentations
from patchvote.segment.maskrcnn import SCORE_THRESHOLD, Segmenter, missing_input
from patchvote.segment.plane import NoPlaneError, PlaneParams, expected_instances, segment_plane

__all__ = ["Detection", "MaskSource", "maskrcnn_options", "GtMasks", "SegmentationFile", "MaskRCNNMasks", "PlaneMasks", "WholeScene",
           "open_mask_source"]


@dataclass(frozen=True)
class Detection:
    """One object instance found in a frame. mask (H, W) bool; score in [0, 1], higher is better.
    Class-agnostic sources offer one segment to several objects: ``segment`` numbers it (the same for
    each object it is offered to; None for class-specific sources) and ``instances`` is how many
    instances it may hold (None: the runner decides). ``whole_scene``: the mask is the whole scene, not
    a segment of the object: the estimator searches it for the object (``Target.whole_scene``)."""

    obj_id: int
    mask: np.ndarray
    score: float
    segment: int | None = None
    instances: int | None = None
    whole_scene: bool = False


class MaskSource(abc.ABC):
    """Gives the masks of the requested objects in a frame. ``name``: the kind of source, 'gt',
    'json', 'maskrcnn', 'plane' or 'none' (what a frame must load for it: mask_visib files, nothing, the
    RGB image, nothing, nothing)."""

    name: str = ""

    @abc.abstractmethod
    def masks(self, frame: Frame, obj_ids: list[int] | set[int], counts: dict[int, int] | None = None) -> list[Detection]:
        """Detections of the objects ``obj_ids`` in ``frame``, best score first; [] when none.
        ``counts``: obj_id -> the instances asked for (a class-agnostic source scores its segments by
        them; None: one each). Masks have the frame's image shape. Raises EstimationError when the
        frame cannot be used."""

    def cannot(self, obj_id: int) -> str | None:
        """Why this source can never give masks of ``obj_id``; None when it can."""
        return None


def _frame_shape(frame: Frame) -> tuple[int, int]:
    if frame.depth is not None:
        return frame.depth.shape
    if frame.rgb is not None:
        return frame.rgb.shape[:2]
    raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: neither depth nor rgb")


def _depth_source_objects(frame: Frame, obj_ids, diameters: dict[int, float], what: str) -> list[int]:
    """The requested objects, sorted, for a source working on the depth image at the objects' scale.
    Raises ConfigError for an object of unknown diameter, EstimationError for a frame without depth."""
    wanted = sorted(set(obj_ids))
    unknown = [o for o in wanted if o not in diameters]
    if unknown:
        raise ConfigError(f"{what}: no diameter known for object(s) {unknown} (models_info.json); known: {sorted(diameters)}")
    if wanted and frame.depth is None:
        raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: no depth image for {what}")
    return wanted


def _ranked(dets: list[Detection]) -> list[Detection]:
    return sorted(dets, key=lambda d: -d.score)


class GtMasks(MaskSource):
    """The ground-truth visible masks (``mask_visib``) of the frame's annotated instances, score 1. A
    missing mask file is an error of the frame's input (BopFormatError; the image is not done), not a
    target without a pose; ``dataset`` names its path."""

    name = "gt"

    def __init__(self, dataset: BopDataset | None = None):
        self.dataset = dataset

    def masks(self, frame: Frame, obj_ids, counts=None) -> list[Detection]:
        wanted = set(obj_ids)
        out = []
        for inst in frame.instances:
            if inst.obj_id not in wanted:
                continue
            if inst.mask_visib is None:
                name = Path(f"{frame.scene_id:06d}", "mask_visib", f"{frame.im_id:06d}_{inst.gt_id:06d}.png")
                where = self.dataset.scene_dir(frame.scene_id).parent / name if self.dataset else name
                raise BopFormatError(where, f"mask file not found (ground-truth instance {inst.gt_id} of "
                                            f"scene {frame.scene_id} image {frame.im_id})")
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

    def masks(self, frame: Frame, obj_ids, counts=None) -> list[Detection]:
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
    """Our Mask R-CNN run on the frame's RGB image (several checkpoints: their ensemble, see
    maskrcnn.Segmenter). Objects the checkpoint was not trained on get no detection (see ``cannot``);
    the frame's other objects are segmented as usual."""

    name = "maskrcnn"

    def __init__(self, checkpoints, score_threshold: float = SCORE_THRESHOLD, device: str = "cpu", flip: bool = True,
                 appearance: bool = True):
        self.segmenter = Segmenter.load(checkpoints, flip, appearance).to(device)
        self.checkpoint = self.segmenter.folders[0]
        self.config = self.segmenter.config
        self.score_threshold = score_threshold

    @property
    def obj_ids(self) -> tuple[int, ...]:
        return self.config.obj_ids

    def cannot(self, obj_id: int) -> str | None:
        if obj_id in self.config.obj_ids:
            return None
        return f"{self.checkpoint}: the Mask R-CNN was trained for objects {list(self.config.obj_ids)}, not {obj_id}"

    def masks(self, frame: Frame, obj_ids, counts=None) -> list[Detection]:
        wanted = set(obj_ids) & set(self.config.obj_ids)
        if not wanted:
            return []
        missing = missing_input(frame, self.config)
        if missing:
            raise EstimationError(missing)
        dets = self.segmenter.detect(frame.rgb, frame.depth, self.score_threshold)
        return _ranked([Detection(o, m, s) for o, s, m in dets if o in wanted])


class PlaneMasks(MaskSource):
    """Components standing on the frame's support plane (patchvote.segment.plane), class-agnostic.

    ``whole=False``: each component is offered to every requested object (one Detection per component
    and object, sharing ``segment``), its ``instances`` estimated from its area; ``whole=True``: the
    whole foreground (every component) is one segment per object, holding up to the requested count;
    ``whole=None``: whole when one object is asked for (a one-part bin), components when several.
    The length scale d is the smallest diameter among the requested objects. A frame without a plane
    raises NoPlaneError (an EstimationError: the runner's skip, with the reason)."""

    name = "plane"

    def __init__(self, diameters: dict[int, float], params: PlaneParams = PlaneParams(), whole: bool | None = None):
        self.diameters = dict(diameters)
        self.params = params.check()
        self.whole = whole
        self.last = None  # the PlaneSegmentation of the last frame, for looking at it

    def masks(self, frame: Frame, obj_ids, counts: dict[int, int] | None = None) -> list[Detection]:
        wanted = _depth_source_objects(frame, obj_ids, self.diameters, "plane masks")
        if not wanted:
            return []
        d = min(self.diameters[o] for o in wanted)
        seg = segment_plane(frame.depth, frame.K, d, self.params)
        self.last = seg
        if not seg.components:
            raise EstimationError(f"scene {frame.scene_id} image {frame.im_id}: nothing stands on the support plane "
                                  f"(no component of >= {self.params.min_pixels} px between "
                                  f"{self.params.min_height} d and {self.params.max_height} d above it, d = {d:.0f} mm)")
        counts = counts or {}
        if self.whole or (self.whole is None and len(wanted) == 1):
            fg = np.logical_or.reduce(seg.components)
            return [Detection(o, fg, 1.0) for o in wanted]  # one segment per object, all its instances
        out = []
        for i, m in enumerate(seg.components):
            for o in wanted:
                count = counts.get(o, 1)
                ratio = expected_instances(m, frame.depth, frame.K, self.diameters[o], None)
                # Score: how well the component's area fits 1 to count instances of the object.
                score = ratio if ratio < 1 else (1.0 if ratio <= 1.5 * count else 1.5 * count / ratio)
                out.append(Detection(o, m, float(score), i, int(np.clip(round(ratio), 1, count))))
        return _ranked(out)


class WholeScene(MaskSource):
    """No segmentation: each requested object is searched for in the whole scene, one Detection (score 1,
    ``whole_scene``) per object holding all its requested instances. The scene: when a support plane is found
    (``segment_plane``, d the largest requested diameter), its foreground (between ``params.min_height``
    d and ``params.max_height`` d above it, walls left out); else every valid depth pixel."""

    name = "none"

    def __init__(self, diameters: dict[int, float], params: PlaneParams = PlaneParams()):
        self.diameters = dict(diameters)
        self.params = params.check()

    def masks(self, frame: Frame, obj_ids, counts=None) -> list[Detection]:
        wanted = _depth_source_objects(frame, obj_ids, self.diameters, "--masks none")
        if not wanted:
            return []
        try:
            scene = segment_plane(frame.depth, frame.K, max(self.diameters[o] for o in wanted), self.params).foreground
        except NoPlaneError:
            scene = np.isfinite(frame.depth) & (frame.depth > 0)
        counts = counts or {}
        return [Detection(o, scene, 1.0, instances=counts.get(o, 1), whole_scene=True) for o in wanted]


def _plane_options(spec: str) -> tuple[PlaneParams, list[str]]:
    """The plane options of a 'plane:...' or 'none:...' spec, and the items that are not (``whole=``)."""
    head, _, rest = spec.partition(":")
    items = [x for x in rest.split(",") if x.strip()]
    whole = [x for x in items if x.strip().startswith("whole=")]
    return PlaneParams.parse(":".join([head, ",".join(x for x in items if x not in whole)]).rstrip(":")), whole


def open_mask_source(spec: str, dataset: BopDataset | None = None, score_threshold: float | None = None,
                     diameters: dict[int, float] | None = None) -> MaskSource:
    """Parse a ``--masks`` value: 'gt', 'maskrcnn:CKPT', the path of a segmentation JSON file,
    'plane[:name=value,...]' (with whole=1: the whole foreground is one segment; whole=0: each
    component is one; default auto: whole for one object, components for several), or
    'none[:name=value,...]' (the whole scene, the plane's options deciding what is the support plane).
    ``dataset``: when given, a Mask R-CNN checkpoint sharing no object with it is refused, and the plane
    source takes the objects' diameters from it (else from ``diameters``, obj_id -> mm).
    ``score_threshold``: None keeps each source's default (JSON 0, Mask R-CNN maskrcnn.SCORE_THRESHOLD).
    Raises ConfigError for an unknown spec, CheckpointError / BopFormatError for unreadable files."""
    kw = {} if score_threshold is None else {"score_threshold": score_threshold}
    if spec == "gt":
        return GtMasks(dataset)
    if spec in ("plane", "none") or spec.startswith(("plane:", "none:")):
        params, whole = _plane_options(spec)
        if diameters is None:
            if dataset is None:
                raise ConfigError(f"--masks {spec}: needs the objects' diameters (a dataset or diameters=)")
            diameters = {o: i.diameter for o, i in dataset.models_info.items()}
        if spec.startswith("none"):
            if whole:
                raise ConfigError(f"--masks {spec}: whole= is an option of plane masks, not of none")
            return WholeScene(diameters, params)
        flag = whole[-1].split("=", 1)[1].strip().lower() if whole else "auto"
        if flag not in ("0", "1", "auto"):
            raise ConfigError(f"--masks {spec}: whole must be 0, 1 or auto, got '{flag}'")
        return PlaneMasks(diameters, params, whole=None if flag == "auto" else flag == "1")
    if spec.startswith("maskrcnn:"):
        folders, options = maskrcnn_options(spec)
        src = MaskRCNNMasks(folders, **options, **kw)
        if dataset is not None and not set(src.obj_ids) & set(dataset.models_info):
            raise ConfigError(f"{src.checkpoint}: trained for objects {list(src.obj_ids)}, none of which is in "
                              f"{dataset.root} (objects {sorted(dataset.models_info)})")
        return src
    path = Path(spec)
    if path.suffix == ".json":
        if not path.is_file():
            raise ConfigError(f"--masks: segmentation file {path} not found")
        return SegmentationFile(path, **kw)
    raise ConfigError(f"--masks: expected 'gt', 'plane[:name=value,...]', 'none[:name=value,...]', "
                      f"'maskrcnn:CHECKPOINT[,CHECKPOINT...][,flip=0][,appearance=0]' or a segmentation .json file, got '{spec}'")


MASKRCNN_OPTIONS = ("flip", "appearance")  # the switches of maskrcnn:..., each on unless =0


def maskrcnn_options(spec: str) -> tuple[list[str], dict[str, bool]]:
    """'maskrcnn:CKPT[,CKPT...][,flip=0|1][,appearance=0|1]' -> (checkpoint folders, {option: on}).
    Raises ConfigError."""
    items = spec[len("maskrcnn:"):].split(",")
    folders, options = [i for i in items if "=" not in i], dict.fromkeys(MASKRCNN_OPTIONS, True)
    for item in (i for i in items if "=" in i):
        name, value = (x.strip() for x in item.split("=", 1))
        if name not in options or value not in ("0", "1"):
            raise ConfigError(f"--masks {spec}: expected the options {', '.join(o + '=0|1' for o in MASKRCNN_OPTIONS)}, "
                              f"got '{item}'")
        options[name] = value == "1"
    if not folders:
        raise ConfigError(f"--masks {spec}: expected a checkpoint folder, e.g. maskrcnn:seg_ckpt")
    return folders, options
