"""2D detection and segmentation scores of a segmentation results file (``coco.read_segmentations``)
against a BOP dataset's ground truth: boxes and visible fractions of scene_gt_info.json, poses of
scene_gt.json, the CAD models. No depth and no mask files are needed.

Definitions (docs/DECISIONS.md, "Masks on real images, measured"), boxes (x, y, w, h) px, area w·h:
- Positives: ground truths with ``visib_fract >= min_visib``; the others are ignore regions.
- IoU: of a detection's box (its mask's tight box) with a ground truth's ``bbox_visib``. BOP writes
  boxes as bop_toolkit's calc_2d_bbox does, w = x_max - x_min, where a mask's box (COCO's, and
  ``coco.mask_bbox``) counts the pixels, w = x_max - x_min + 1; bbox_visib is read as the pixels
  x..x + w (w + 1 of them), so that a detection whose mask is the visible mask has IoU 1.
- Matching at one IoU threshold t, per image and object, as COCO's: detections by decreasing score
  (ties in file order) each take the unmatched positive they overlap most at IoU >= t, else the
  unmatched ignore region they overlap most at IoU >= t, and are then left out of the scores;
  otherwise they are false positives. Each ground truth is matched once at most.
- AP at t: COCO's 101-point interpolated average precision over an object's detections pooled over
  the images: the precision made non-increasing in recall, read at recall 0, 0.01, ..., 1 (0 past the
  last recall reached), averaged. AP50: t = 0.5; AP: the mean over t = 0.50, 0.55, ..., 0.95 (BOP's 2D
  detection metric). No cap on detections per image.
- Top-1 recall: over the (image, object) pairs with a positive, the share where the object's
  best-scoring detection in the image overlaps one of its positives at IoU >= 0.5.
- Mask IoU: of the detections matched at IoU 0.5 with the ground truth's mask rendered from its pose
  (all the image's ground truths rendered together, so they occlude each other) clipped to its
  ``bbox_visib`` (occluders that are not annotated are thus cut off at the visible box).
- Precision and recall against the score threshold: all objects' detections matched at IoU 0.5,
  pooled; the default threshold is the lowest score whose detections at or above it are at least
  ``min_precision`` precise (the most recall at that precision).

pycocotools' COCOeval is not used: it marks ground truths as ignored only through ``iscrowd``, which
also changes their IoU (intersection over the detection's area) and lets them absorb any number of
detections.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.errors import BopFormatError, ConfigError
from patchvote.segment.coco import Segmentation
from patchvote.synth.render import Renderer

__all__ = ["IOU_THRESHOLDS", "RECALL_POINTS", "ImageTruth", "box_iou", "match", "average_precision",
           "threshold_curve", "default_threshold", "load_truths", "rendered_masks", "evaluate_segmentations",
           "format_table", "plot_threshold_curve"]

IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)  # BOP's / COCO's 0.50:0.05:0.95
RECALL_POINTS = np.linspace(0.0, 1.0, 101)  # COCO's interpolation points
TRUE, FALSE, IGNORED = 1, 0, -1  # what a detection is after matching


@dataclass(frozen=True)
class ImageTruth:
    """The ground truth of one image. K (3, 3); obj_ids (N,) int; boxes (N, 4) bbox_visib as (x, y, w, h)
    px with w, h counting pixels (BOP's w + 1, h + 1, see the module docstring); positive (N,) bool
    (visib_fract >= min_visib); T_m2c (N, 4, 4) mm."""

    K: np.ndarray
    obj_ids: np.ndarray
    boxes: np.ndarray
    positive: np.ndarray
    T_m2c: np.ndarray


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Args: a (N, 4), b (M, 4) boxes (x, y, w, h) px. Returns: (N, M) IoU (0 where a box is empty)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    aw, ah, bw, bh = (np.maximum(x, 0.0) for x in (a[:, 2], a[:, 3], b[:, 2], b[:, 3]))
    iw = np.minimum(a[:, None, 0] + aw[:, None], b[None, :, 0] + bw[None]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 1] + ah[:, None], b[None, :, 1] + bh[None]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0.0, None) * np.clip(ih, 0.0, None)
    union = (aw * ah)[:, None] + (bw * bh)[None] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def match(scores: np.ndarray, iou: np.ndarray, positive: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """COCO's greedy matching of one image's detections of one object (see the module docstring).
    Args: scores (N,); iou (N, M) of the detections with the object's ground truths; positive (M,)
    bool; threshold: IoU. Returns: outcome (N,) int (TRUE, FALSE or IGNORED), matched (N,) int, the
    ground truth's index or -1."""
    n, m = iou.shape
    outcome = np.full(n, FALSE, dtype=np.int64)
    matched = np.full(n, -1, dtype=np.int64)
    taken = np.zeros(m, dtype=bool)
    positive = np.asarray(positive, dtype=bool)
    for d in np.argsort(-np.asarray(scores, dtype=np.float64), kind="mergesort"):
        for pool, result in ((positive, TRUE), (~positive, IGNORED)):
            ok = pool & ~taken & (iou[d] >= threshold)
            if ok.any():
                g = int(np.flatnonzero(ok)[np.argmax(iou[d][ok])])
                taken[g], outcome[d], matched[d] = True, result, g
                break
    return outcome, matched


def average_precision(scores: np.ndarray, true: np.ndarray, n_positive: int) -> float:
    """COCO's 101-point interpolated AP. Args: scores (N,), true (N,) bool: the detections left after
    matching (ignored ones removed), pooled over images; n_positive: positives. Returns: AP in [0, 1],
    NaN when there is no positive."""
    if n_positive == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="mergesort")
    tp = np.cumsum(np.asarray(true, dtype=bool)[order])
    if len(tp) == 0:
        return 0.0
    recall = tp / n_positive
    precision = tp / np.arange(1, len(tp) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, RECALL_POINTS, side="left")
    return float(np.where(idx < len(tp), precision[np.minimum(idx, len(tp) - 1)], 0.0).mean())


def threshold_curve(scores: np.ndarray, true: np.ndarray, n_positive: int) -> dict[str, list[float]]:
    """Precision and recall of the detections scoring at or above each threshold. Args as
    average_precision. Returns: {"threshold", "precision", "recall"}, thresholds the distinct scores,
    decreasing."""
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(-scores, kind="mergesort")
    s, tp = scores[order], np.cumsum(np.asarray(true, dtype=bool)[order])
    last = np.flatnonzero(np.append(s[1:] != s[:-1], len(s) > 0))  # the last detection of each distinct score
    return {"threshold": s[last].tolist(), "precision": (tp[last] / (last + 1)).tolist(),
            "recall": (tp[last] / max(n_positive, 1)).tolist()}


def default_threshold(curve: dict[str, list[float]], min_precision: float = 0.9) -> dict | None:
    """The lowest threshold of ``curve`` (threshold_curve) whose precision is at least ``min_precision``.
    Returns: {"threshold", "precision", "recall"}, or None when no threshold reaches it."""
    ok = [i for i, p in enumerate(curve["precision"]) if p >= min_precision]
    if not ok:
        return None
    i = ok[-1]  # thresholds decrease along the curve
    return {k: curve[k][i] for k in ("threshold", "precision", "recall")}


def load_truths(dataset: BopDataset, min_visib: float = 0.1) -> dict[tuple[int, int], ImageTruth]:
    """(scene_id, im_id) -> ImageTruth of every image of the split's scene_camera.json files. Raises
    BopFormatError when an image with ground truth has no scene_gt_info.json entry."""
    truths = {}
    for scene_id in dataset.scene_ids():
        cams, gts, infos = dataset.scene_camera(scene_id), dataset.scene_gt(scene_id), dataset.scene_gt_info(scene_id)
        for im_id, cam in sorted(cams.items()):
            g, info = gts.get(im_id, []), infos.get(im_id)
            if g and (info is None or len(info) != len(g)):
                raise BopFormatError(dataset.scene_dir(scene_id) / "scene_gt_info.json",
                                     f"image {im_id}: expected {len(g)} entries (one per scene_gt.json instance), "
                                     f"got {0 if info is None else len(info)}")
            truths[(scene_id, im_id)] = ImageTruth(
                cam.K, np.array([x.obj_id for x in g], dtype=np.int64),
                np.array([x.bbox_visib for x in info or []], dtype=np.float64).reshape(-1, 4) + [0, 0, 1, 1],
                np.array([x.visib_fract >= min_visib for x in info or []], dtype=bool),
                np.array([x.T_m2c for x in g], dtype=np.float64).reshape(-1, 4, 4))
    return truths


def rendered_masks(renderer: Renderer, truth: ImageTruth, width: int, height: int) -> np.ndarray:
    """The ground truths' masks: all rendered together (each pixel to the nearest), each clipped to its
    bbox_visib. Returns: (N, H, W) bool."""
    r = renderer.render(truth.K, width, height, list(zip(truth.obj_ids.tolist(), truth.T_m2c)))
    masks = np.zeros((len(truth.obj_ids), height, width), dtype=bool)
    for i, (x, y, w, h) in enumerate(truth.boxes.astype(int)):
        if w > 0 and h > 0:
            masks[i, y:y + h, x:x + w] = r.visible[y:y + h, x:x + w] == i
    return masks


def _check(path: Path, segs: list[Segmentation], truths: dict, obj_ids: set[int], shape: tuple[int, int]) -> None:
    for i, s in enumerate(segs):
        if (s.scene_id, s.image_id) not in truths:
            raise BopFormatError(path, f"scene {s.scene_id} image {s.image_id} is not an image of the dataset", f"[{i}]")
        if s.obj_id not in obj_ids:
            raise BopFormatError(path, f"unknown object {s.obj_id}; known: {sorted(obj_ids)}", f"[{i}].category_id")
        if s.shape != shape:
            raise BopFormatError(path, f"mask of size {list(s.shape)}, the dataset's images are {list(shape)} (H, W)",
                                 f"[{i}].segmentation.size")


def evaluate_segmentations(dataset: BopDataset, segs: list[Segmentation], min_visib: float = 0.1,
                           min_precision: float = 0.9, source: str | Path = "detections",
                           images: tuple[int, int] | None = None, objects: set[int] | None = None) -> dict:
    """Score ``segs`` against ``dataset`` (its camera.json, scene files and models). Args: source: the
    results file, named in errors; images: (first, last) im_id, inclusive: score these images alone
    (e.g. one half of a sequence to choose settings on, the other to report on); objects: score these
    objects alone (e.g. those a segmenter knows; None: every object of the dataset's models).
    Returns: {"settings", "objects": {obj_id: {n_gt, n_det, ap50, ap, top1_recall, mask_iou,
    n_matched}}, "mean", "curve" (threshold_curve), "default_threshold"}. Raises BopFormatError for a
    detection of an unknown image or object or of the wrong size, ConfigError when no image is in
    ``images`` or an object of ``objects`` has no model."""
    truths = load_truths(dataset, min_visib)
    cam = dataset.camera
    obj_ids = set(dataset.models_info)
    _check(Path(source), segs, truths, obj_ids, (cam.height, cam.width))
    if images is not None:
        truths = {k: t for k, t in truths.items() if images[0] <= k[1] <= images[1]}
        if not truths:
            raise ConfigError(f"--images {images[0]}-{images[1]}: no image of {dataset.root} in that range")
        segs = [s for s in segs if (s.scene_id, s.image_id) in truths]
    if objects is not None and not set(objects) <= obj_ids:
        raise ConfigError(f"objects {sorted(set(objects) - obj_ids)}: not models of {dataset.root} (known: {sorted(obj_ids)})")
    scored = obj_ids if objects is None else set(objects)
    segs = [s for s in segs if s.obj_id in scored]
    by_image: dict[tuple[int, int], list[Segmentation]] = {}
    for s in segs:
        by_image.setdefault((s.scene_id, s.image_id), []).append(s)
    seen = sorted(scored & ({int(o) for t in truths.values() for o in t.obj_ids} | {s.obj_id for s in segs}))
    renderer = Renderer({o: dataset.model(o) for o in {int(o) for t in truths.values() for o in t.obj_ids}})

    # Per object: scores, outcome per IoU threshold, mask IoUs of the matches at 0.5, top-1 hits.
    rows = {o: {"scores": [], "outcome": [], "n_gt": 0, "top1": [], "mask_iou": []} for o in seen}
    for key, truth in sorted(truths.items()):
        dets = by_image.get(key, [])
        masks = rendered_masks(renderer, truth, cam.width, cam.height) if dets else None
        for o in ({int(x) for x in truth.obj_ids} | {d.obj_id for d in dets}) & scored:
            row, gi = rows[o], np.flatnonzero(truth.obj_ids == o)
            mine = [d for d in dets if d.obj_id == o]
            pos = truth.positive[gi]
            row["n_gt"] += int(pos.sum())
            scores = np.array([d.score for d in mine])
            iou = box_iou(np.array([d.bbox for d in mine]), truth.boxes[gi])
            outcomes = [match(scores, iou, pos, t) for t in IOU_THRESHOLDS]
            row["scores"].append(scores)
            row["outcome"].append(np.stack([oc for oc, _ in outcomes]).reshape(len(IOU_THRESHOLDS), len(mine)))
            if pos.any():
                best = int(np.argmax(scores)) if len(mine) else -1  # the first of equal scores
                row["top1"].append(best >= 0 and bool((iou[best][pos] >= 0.5).any()))
            oc50, m50 = outcomes[0]
            for d in np.flatnonzero(oc50 == TRUE):
                gt = masks[gi[m50[d]]]
                dm = mine[d].mask
                union = (gt | dm).sum()
                row["mask_iou"].append(float((gt & dm).sum() / union) if union else 0.0)

    objects, pooled_s, pooled_t, n_pos = {}, [], [], 0
    for o, row in rows.items():
        scores = np.concatenate(row["scores"]) if row["scores"] else np.zeros(0)
        outcome = np.concatenate(row["outcome"], axis=1) if row["outcome"] else np.zeros((len(IOU_THRESHOLDS), 0))
        aps = [average_precision(scores[oc != IGNORED], oc[oc != IGNORED] == TRUE, row["n_gt"]) for oc in outcome]
        keep = outcome[0] != IGNORED
        pooled_s.append(scores[keep])
        pooled_t.append(outcome[0][keep] == TRUE)
        n_pos += row["n_gt"]
        objects[o] = {"n_gt": row["n_gt"], "n_det": int(len(scores)),
                      "ap50": None if row["n_gt"] == 0 else aps[0], "ap": None if row["n_gt"] == 0 else float(np.mean(aps)),
                      "top1_recall": float(np.mean(row["top1"])) if row["top1"] else None,
                      "mask_iou": float(np.mean(row["mask_iou"])) if row["mask_iou"] else None,
                      "n_matched": len(row["mask_iou"])}
    mean = {k: _mean([v[k] for v in objects.values()]) for k in ("ap50", "ap", "top1_recall", "mask_iou")}
    mean.update(n_gt=n_pos, n_det=len(segs), n_matched=sum(v["n_matched"] for v in objects.values()))
    curve = threshold_curve(np.concatenate(pooled_s) if pooled_s else np.zeros(0),
                            np.concatenate(pooled_t) if pooled_t else np.zeros(0, bool), n_pos)
    return {"settings": {"dataset": str(dataset.root), "split": dataset.split, "detections": str(source),
                         "min_visib": min_visib, "min_precision": min_precision, "iou": "box vs bbox_visib",
                         "images": len(truths), "im_ids": None if images is None else list(images)},
            "objects": objects, "mean": mean, "curve": curve,
            "default_threshold": default_threshold(curve, min_precision)}


def _mean(values: list[float | None]) -> float | None:
    """The mean of the defined values (None: undefined, e.g. AP of an object without positives)."""
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def format_table(report: dict) -> str:
    """The per-object table of an evaluate_segmentations report (AP50, AP, top-1 recall, mask IoU),
    the mean row, and the default threshold."""
    head = ["object", "n_gt", "n_det", "AP50", "AP", "top-1 recall", "mask IoU"]

    def cells(name: str, r: dict) -> list[str]:
        return [name, str(r["n_gt"]), str(r["n_det"])] + \
               ["-" if r[k] is None else f"{r[k]:.3f}" for k in ("ap50", "ap", "top1_recall", "mask_iou")]

    lines = [cells(str(o), r) for o, r in report["objects"].items()] + [cells("mean", report["mean"])]
    widths = [max(len(r[i]) for r in [head] + lines) for i in range(len(head))]
    text = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in [head] + lines]
    d, p = report["default_threshold"], report["settings"]["min_precision"]
    text.append(f"default score threshold (precision >= {p:g}, IoU 0.5): " +
                (f"{d['threshold']:.3f} (precision {d['precision']:.3f}, recall {d['recall']:.3f})" if d
                 else "none: no threshold reaches that precision"))
    return "\n".join(text)


def plot_threshold_curve(report: dict, path: str | Path) -> None:
    """Precision and recall against the score threshold (PNG), the default threshold marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c, d = report["curve"], report["default_threshold"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(c["threshold"], c["precision"], label="precision")
    ax.plot(c["threshold"], c["recall"], label="recall")
    if d:
        ax.axvline(d["threshold"], color="grey", ls="--", lw=1, label=f"default {d['threshold']:.2f}")
    ax.axhline(report["settings"]["min_precision"], color="grey", ls=":", lw=1)
    ax.set(xlabel="score threshold", ylabel="at or above the threshold", xlim=(0, 1), ylim=(0, 1.02),
           title=f"{report['mean']['n_gt']} instances, IoU >= 0.5 against bbox_visib")
    ax.legend(loc="lower left")
    fig.tight_layout()
    io.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
