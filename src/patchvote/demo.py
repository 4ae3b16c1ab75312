"""The demo: needs no external data. Makes the project's demo objects, a small synthetic BOP dataset
with occlusion and sensor noise, and an overview picture of a few of its frames."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from patchvote.bop.dataset import BopDataset
from patchvote.bop.io import atomic_write
from patchvote.show import colormap_depth
from patchvote.synth.objects import write_demo_models
from patchvote.synth.scenes import SynthConfig, generate_dataset

__all__ = ["run_demo", "overview"]


def _mask_overlay(rgb: np.ndarray, masks: list[np.ndarray]) -> np.ndarray:
    out = rgb.astype(np.float32) * 0.45
    palette = np.array([cv2.cvtColor(np.uint8([[[int(179 * i / max(len(masks), 1)), 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0]
                        for i in range(len(masks))], dtype=np.float32)
    for m, c in zip(masks, palette):
        out[m] = 0.35 * rgb[m] + 0.65 * c
    return out.astype(np.uint8)


def overview(dataset_dir: str | Path, out_png: str | Path, frames: int = 4) -> Path:
    """Write a picture with one row per frame: rgb | depth (colour map, black = missing) | visible
    masks over the rgb. Args: a BOP dataset folder; the PNG to write; how many frames. Returns: the PNG."""
    rows = []
    for frame in BopDataset(dataset_dir).frames():
        masks = [inst.mask_visib for inst in frame.instances if inst.mask_visib is not None]
        rows.append(np.hstack([frame.rgb, colormap_depth(frame.depth), _mask_overlay(frame.rgb, masks)]))
        if len(rows) == frames:
            break
    img = cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR)
    out_png = Path(out_png)

    def write(tmp: Path) -> None:
        cv2.imwrite(str(tmp), img)

    atomic_write(out_png, write)
    return out_png


def run_demo(out_dir: str | Path, seed: int = 0) -> Path:
    """Demo objects -> OUT/models, a synthetic dataset (2 scenes x 3 images, 4 distractors, two
    instances of each part, structured-light noise) -> OUT/synth, and OUT/overview.png. Re-running
    replaces them. Returns: the overview PNG's path."""
    out = Path(out_dir)
    models = write_demo_models(out / "models")
    cfg = SynthConfig(scenes=2, images=3, instances=2, distractors=4, noise="structured-light", seed=seed, overwrite=True)
    data = generate_dataset(models, out / "synth", cfg)
    return overview(data, out / "overview.png", frames=4)
