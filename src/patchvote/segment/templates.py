"""The appearance check: each detection's masked crop against masked crops of its object in the renders.

A Mask R-CNN trained on renders leans on colour: on real LM-O images the holepuncher's best false
detections are blue cups, toy cars and bins. Templates are masked crops of the training renders'
instances at least ``MIN_VISIB`` visible on ``MIN_AREA`` of the image, ``PER_OBJECT`` per object,
embedded by EfficientNet-Lite0's ImageNet features (the head convolution, average-pooled, unit length;
the ImageNet weights, not the segmenter's fine-tuned ones). A detection's similarity is the mean cosine
of its crop to its object's ``TOP_K`` nearest templates, and its score is multiplied by min(1,
exp(``WEIGHT`` (similarity - reference))), the reference being how alike the templates are: the median
of each template's similarity to the others of its object. Only each object's ``TOP_DETECTIONS`` best
detections in an image are embedded; the others take the least factor among them, so their order is
kept (docs/DECISIONS.md D51).

File: ``templates.safetensors`` in the segmenter's checkpoint folder (``features`` (T, C) float16,
``obj_ids`` (T,) int64; its metadata the format version and the embedding).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.errors import CheckpointError, ConfigError

__all__ = ["Templates", "Embedder", "crop", "build_templates", "TEMPLATES_FILE"]

TEMPLATES_FILE = "templates.safetensors"
TEMPLATES_FORMAT_VERSION = "1"
EMBEDDING = "efficientnet_lite0-head-224"  # what the features are; a file of another embedding is refused
CROP_PX = 224  # the square crop's side
CROP_MARGIN = 0.1  # of the mask box's longer side, on each side
FILL = 127  # the grey outside the mask
MIN_VISIB, MIN_AREA, PER_OBJECT = 0.5, 900 / (640 * 480), 400  # the render instances that become templates
TOP_K = 20  # nearest templates averaged
WEIGHT = 4.0  # score factor min(1, exp(WEIGHT (similarity - reference)))
TOP_DETECTIONS = 3  # per object and image, the detections embedded


def crop(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The square around the mask's box, ``CROP_MARGIN`` wider on each side, ``FILL`` outside the mask
    and the image, resized to ``CROP_PX``. rgb (H, W, 3) uint8, mask (H, W) bool (not empty) ->
    (CROP_PX, CROP_PX, 3) uint8."""
    import cv2

    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    y, x = rows[0], cols[0]
    h, w = rows[-1] + 1 - y, cols[-1] + 1 - x
    side = max(w, h) + 2 * (int(CROP_MARGIN * max(w, h)) + 2)
    x0, y0 = int(round(x + w / 2 - side / 2)), int(round(y + h / 2 - side / 2))
    H, W = mask.shape
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
    canvas = np.full((side, side, 3), FILL, np.uint8)
    patch = rgb[sy0:sy1, sx0:sx1].copy()
    patch[~mask[sy0:sy1, sx0:sx1]] = FILL
    canvas[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = patch
    return cv2.resize(canvas, (CROP_PX, CROP_PX), interpolation=cv2.INTER_AREA)


class Embedder:
    """EfficientNet-Lite0 with its ImageNet weights (installed with patchvote). __call__: crops
    (N, CROP_PX, CROP_PX, 3) uint8 RGB -> (N, 1280) float32, unit length."""

    BATCH = 32

    def __init__(self):
        from efficientnet_lite_pytorch import EfficientNet

        from patchvote.segment.efficientnet import IMAGE_MEAN, IMAGE_STD, VARIANTS, imagenet_weights_file

        self.net = EfficientNet.from_name(VARIANTS["efficientnet_lite0"].arch, image_size=None)
        self.net.load_state_dict(torch.load(imagenet_weights_file("efficientnet_lite0"), map_location="cpu", weights_only=True))
        self.net.eval()
        self.mean, self.std = 255 * IMAGE_MEAN, 255 * IMAGE_STD

    @torch.no_grad()
    def __call__(self, crops: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(crops), self.BATCH):
            x = torch.from_numpy(np.ascontiguousarray(crops[i:i + self.BATCH])).permute(0, 3, 1, 2).float()
            f = self.net.extract_features((x - self.mean) / self.std).mean((2, 3))
            out.append(torch.nn.functional.normalize(f, dim=1))
        return torch.cat(out).numpy() if out else np.zeros((0, 1280), np.float32)


@dataclass(frozen=True)
class Templates:
    """features (T, C) float32, unit rows; obj_ids (T,) int64: the object each row shows."""

    features: np.ndarray
    obj_ids: np.ndarray

    @cached_property
    def embedder(self) -> Embedder:
        return Embedder()

    @cached_property
    def reference(self) -> float:
        """The median over the templates of each one's similarity to the others of its object (1 when
        no object has two)."""
        alike = []
        for obj in np.unique(self.obj_ids):
            own = self.features[self.obj_ids == obj]
            cos = own @ own.T
            np.fill_diagonal(cos, -np.inf)
            k = min(TOP_K, len(own) - 1)
            if k:
                alike.append(np.sort(cos, axis=1)[:, -k:].mean(1))
        return float(np.median(np.concatenate(alike))) if alike else 1.0

    def save(self, folder: str | Path) -> None:
        """Write ``folder/templates.safetensors`` atomically."""
        tensors = {"features": torch.from_numpy(self.features.astype(np.float16)),
                   "obj_ids": torch.from_numpy(self.obj_ids.astype(np.int64))}
        meta = {"format_version": TEMPLATES_FORMAT_VERSION, "embedding": EMBEDDING}
        io.atomic_write(Path(folder) / TEMPLATES_FILE, lambda tmp: save_file(tensors, str(tmp), metadata=meta))

    @classmethod
    def load(cls, folder: str | Path) -> "Templates | None":
        """``folder``'s templates, None when it has none. Raises CheckpointError (unreadable, another
        format or embedding)."""
        path = Path(folder) / TEMPLATES_FILE
        if not path.exists():
            return None
        tensors, meta = io.read_safetensors(path, "templates")
        if meta.get("format_version") != TEMPLATES_FORMAT_VERSION or meta.get("embedding") != EMBEDDING:
            raise CheckpointError(f"{path}: expected format {TEMPLATES_FORMAT_VERSION} of embedding {EMBEDDING}, got "
                                  f"{meta.get('format_version')!r} of {meta.get('embedding')!r}; rebuild it with "
                                  "`patchvote segment templates`")
        features, obj_ids = tensors.get("features"), tensors.get("obj_ids")
        if features is None or obj_ids is None or features.ndim != 2 or obj_ids.shape != (features.shape[0],):
            raise CheckpointError(f"{path}: expected 'features' (T, C) and 'obj_ids' (T,)")
        return cls(features.float().numpy(), obj_ids.numpy())

    def similarity(self, obj_id: int, features: np.ndarray) -> np.ndarray:
        """features (N, C) unit rows -> (N,): the mean cosine to the ``TOP_K`` nearest templates of
        ``obj_id`` (0 without one)."""
        own = self.features[self.obj_ids == obj_id]
        if not len(own) or not len(features):
            return np.zeros(len(features))
        cos = features @ own.T
        return np.sort(cos, axis=1)[:, -min(TOP_K, len(own)):].mean(1)

    def rescore(self, rgb: np.ndarray, detections: list[tuple[int, float, np.ndarray]]) -> list[tuple[int, float, np.ndarray]]:
        """One image's detections (obj_id, score, mask (H, W) bool), best first -> the same, each score
        times min(1, exp(WEIGHT (similarity - reference))), best first (see the module)."""
        if not detections:
            return []
        groups = {}
        for i, d in enumerate(detections):  # per object, best first
            groups.setdefault(d[0], []).append(i)
        checked = [i for group in groups.values() for i in group[:TOP_DETECTIONS]]  # embedded in one batch
        features = dict(zip(checked, self.embedder(np.stack([crop(rgb, detections[i][2]) for i in checked]))))
        factor = np.ones(len(detections))
        for obj, group in groups.items():
            top = group[:TOP_DETECTIONS]
            sim = self.similarity(obj, np.stack([features[i] for i in top]))
            factor[top] = np.minimum(1.0, np.exp(WEIGHT * (sim - self.reference)))
            factor[group[TOP_DETECTIONS:]] = factor[top].min()
        return sorted(((o, float(s * f), m) for (o, s, m), f in zip(detections, factor)), key=lambda d: -d[1])

    @classmethod
    def of_members(cls, folders: list[Path]) -> "Templates | None":
        """The templates of an ensemble's checkpoint folders: every distinct set among them, joined;
        None when no folder has templates."""
        sets, seen = [], set()
        for f in folders:
            t = cls.load(f)
            if t is not None and t.features.tobytes() not in seen:
                seen.add(t.features.tobytes())
                sets.append(t)
        if not sets:
            return None
        return cls(np.concatenate([t.features for t in sets]), np.concatenate([t.obj_ids for t in sets]))


def build_templates(dataset: BopDataset, obj_ids, scene_ids: list[int] | None = None, seed: int = 0,
                    progress: bool = True) -> Templates:
    """Templates of ``obj_ids`` from ``dataset``'s frames (the segmenter's training renders): up to
    ``PER_OBJECT`` instances per object, drawn with ``seed`` among those at least ``MIN_VISIB`` visible
    on ``MIN_AREA`` of the image. Raises ConfigError when an object has none."""
    candidates = {int(o): [] for o in obj_ids}
    min_pixels = MIN_AREA * dataset.camera.width * dataset.camera.height
    for scene_id in (scene_ids or dataset.scene_ids()):
        gts, infos = dataset.scene_gt(scene_id), dataset.scene_gt_info(scene_id)
        for im_id, poses in sorted(gts.items()):
            for k, (gt, info) in enumerate(zip(poses, infos.get(im_id, []))):
                if gt.obj_id in candidates and info.visib_fract >= MIN_VISIB and info.px_count_visib >= min_pixels:
                    candidates[gt.obj_id].append((scene_id, im_id, k))
    empty = [o for o, c in candidates.items() if not c]
    if empty:
        raise ConfigError(f"{dataset.root / dataset.split}: no instance of objects {empty} is at least {MIN_VISIB} visible "
                          f"on {min_pixels:.0f} pixels; the appearance check needs one")
    rng = np.random.default_rng(seed)
    chosen = sorted((c[j], o) for o, c in candidates.items() for j in rng.choice(len(c), min(PER_OBJECT, len(c)), replace=False))
    embedder, features, frame = Embedder(), [], None
    chunks = [chosen[i:i + Embedder.BATCH] for i in range(0, len(chosen), Embedder.BATCH)]
    for chunk in tqdm(chunks, desc="templates", unit="batch", disable=not progress):
        crops = []
        for (scene_id, im_id, k), _ in chunk:
            if frame is None or (frame.scene_id, frame.im_id) != (scene_id, im_id):
                frame = dataset.frame(scene_id, im_id)
            mask = frame.instances[k].mask_visib
            if frame.rgb is None or mask is None:
                raise ConfigError(f"{dataset.scene_dir(scene_id)}: image {im_id} lacks its rgb or mask_visib; "
                                  "templates need both")
            crops.append(crop(frame.rgb, mask))
        features.append(embedder(np.stack(crops)))
    stored = np.concatenate(features).astype(np.float16).astype(np.float32)  # as the file will hold them
    return Templates(stored, np.array([o for _, o in chosen], np.int64))
