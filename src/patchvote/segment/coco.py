"""Segmentation results in the BOP/COCO format, and the RLE mask codec (pycocotools).

A results file is a JSON list of detections ``{scene_id, image_id, category_id (= obj_id), score,
bbox [x, y, w, h] px, segmentation {size [H, W], counts str}, time s}``, as the BOP challenge's
"default detections/segmentations" files. ``counts`` is COCO's compressed RLE (column-major).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pycocotools import mask as mask_utils

from patchvote.bop import io
from patchvote.errors import BopFormatError

__all__ = ["rle_encode", "rle_decode", "mask_bbox", "Segmentation", "read_segmentations", "write_segmentations"]


def rle_encode(mask: np.ndarray) -> dict:
    """Args: mask (H, W) bool. Returns: {"size": [H, W], "counts": str} (compressed COCO RLE)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected an (H, W) array, got shape {mask.shape}")
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def _compressed_counts(s: bytes) -> list[int]:
    """The run lengths of COCO's compressed RLE string (pycocotools' rleFrString). Raises ValueError."""
    counts, p = [], 0
    while p < len(s):
        x = k = 0
        more = True
        while more:
            if p >= len(s):
                raise ValueError("compressed RLE 'counts' ends inside a number")
            c = s[p] - 48
            if not 0 <= c < 64:
                raise ValueError(f"compressed RLE 'counts' has an invalid character {chr(s[p])!r}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _checked_rle(rle) -> dict:
    """A valid compressed RLE {"size": [H, W], "counts": str} from any RLE form; raises ValueError."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise ValueError("expected an RLE object with 'size' and 'counts'")
    size = rle["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise ValueError(f"expected 'size' [H, W] of positive integers, got {size!r}")
    counts = rle["counts"]
    if isinstance(counts, list):  # uncompressed RLE
        if sum(counts) != size[0] * size[1] or any(not isinstance(c, int) or c < 0 for c in counts):
            raise ValueError(f"uncompressed RLE counts must be non-negative integers summing to H*W = {size[0] * size[1]}")
        obj = mask_utils.frPyObjects({"size": size, "counts": counts}, *size)
    elif isinstance(counts, (str, bytes)):
        try:
            obj = {"size": size, "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
        except UnicodeEncodeError:
            raise ValueError("compressed RLE 'counts' must be ASCII") from None
        runs = _compressed_counts(obj["counts"])
        if any(c < 0 for c in runs) or sum(runs) != size[0] * size[1]:
            raise ValueError(f"compressed RLE 'counts' must decode to non-negative runs summing to H*W = "
                             f"{size[0] * size[1]}, got {len(runs)} runs summing to {sum(runs)}")
    else:
        raise ValueError(f"expected 'counts' as a string or a list of integers, got {type(counts).__name__}")
    return {"size": list(size), "counts": obj["counts"].decode("ascii")}


def rle_decode(rle: dict) -> np.ndarray:
    """Args: {"size": [H, W], "counts": str | bytes | list[int]} (compressed or uncompressed RLE).
    Returns: (H, W) bool. Raises ValueError for a malformed RLE."""
    rle = _checked_rle(rle)
    mask = mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode("ascii")})
    if mask.shape != tuple(rle["size"]):
        raise ValueError(f"RLE decodes to shape {mask.shape}, 'size' says {tuple(rle['size'])}")
    return mask.astype(bool)


def mask_bbox(mask: np.ndarray) -> list[int]:
    """Args: mask (H, W) bool. Returns: [x, y, w, h] px of the tight box; [-1, -1, -1, -1] if empty."""
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return [-1, -1, -1, -1]
    return [int(u.min()), int(v.min()), int(u.max() - u.min() + 1), int(v.max() - v.min() + 1)]


@dataclass(frozen=True)
class Segmentation:
    """One detection of a results file. rle: its mask as compressed COCO RLE (see rle_encode; kept
    encoded, so a large results file stays small in memory); bbox (x, y, w, h) px; time s (per image)."""

    scene_id: int
    image_id: int
    obj_id: int
    score: float
    bbox: tuple[int, int, int, int]
    rle: dict
    time: float = -1.0

    @classmethod
    def from_mask(cls, scene_id: int, image_id: int, obj_id: int, score: float, mask: np.ndarray,
                  time: float = -1.0) -> "Segmentation":
        """Args: mask (H, W) bool; the box is the mask's tight box."""
        return cls(scene_id, image_id, obj_id, score, tuple(mask_bbox(mask)), rle_encode(mask), time)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.rle["size"])

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, decoded on each access."""
        return rle_decode(self.rle)

    def to_json(self) -> dict:
        return {"scene_id": int(self.scene_id), "image_id": int(self.image_id), "category_id": int(self.obj_id),
                "score": float(self.score), "bbox": [int(x) for x in self.bbox],
                "segmentation": self.rle, "time": float(self.time)}


def write_segmentations(path: str | Path, segmentations: list[Segmentation]) -> None:
    """Write a results file atomically (a JSON list, one detection per line)."""
    text = "[\n" + ",\n".join(json.dumps(s.to_json()) for s in segmentations) + "\n]\n"
    io.atomic_write(path, lambda tmp: tmp.write_text(text))


def read_segmentations(path: str | Path) -> list[Segmentation]:
    """Read a results file. Raises BopFormatError naming the entry and the field at fault."""
    path = Path(path)
    data = io.load_json(path)
    if not isinstance(data, list):
        raise BopFormatError(path, f"expected a JSON list of detections, got {type(data).__name__}")
    out = []
    for i, d in enumerate(data):
        if not isinstance(d, dict):
            raise BopFormatError(path, "expected an object", f"[{i}]")
        vals = {}
        for key in ("scene_id", "image_id", "category_id"):
            v = d.get(key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise BopFormatError(path, f"expected an integer, got {v!r}", f"[{i}].{key}")
            vals[key] = v
        score = d.get("score", 1.0)
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not np.isfinite(score):
            raise BopFormatError(path, f"expected a finite number, got {score!r}", f"[{i}].score")
        try:
            rle = _checked_rle(d.get("segmentation"))
        except ValueError as e:
            raise BopFormatError(path, str(e), f"[{i}].segmentation") from None
        bbox = d.get("bbox")
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(x, (int, float)) for x in bbox)):
            bbox = mask_bbox(rle_decode(rle))
        t = d.get("time", -1.0)
        out.append(Segmentation(vals["scene_id"], vals["image_id"], vals["category_id"], float(score),
                                tuple(int(round(x)) for x in bbox), rle, float(t) if isinstance(t, (int, float)) else -1.0))
    return out
