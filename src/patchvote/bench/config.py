"""The benchmark's settings: what is measured (BenchConfig), the datasets and runs, the tiny
configuration of the test suite, and the paper's figures the ablations are set beside."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from patchvote.config import Config
from patchvote.errors import ConfigError
from patchvote.methods import METHODS
from patchvote.objectness import SCENES

__all__ = ["RUNS", "DATASET_TITLES", "METHODS", "BASELINES", "LM_MIN_VISIB", "BIN_INSTANCES", "K_SWEEP", "PAPER_TABLE4",
           "PAPER_NETWORK", "PAPER_SUFFIX", "TINY_TRAIN", "TINY_OBJECTNESS_SCENES", "BenchConfig", "say", "training_record", "config_hash"]

# What is estimated: (name, dataset, masks); "merged" = one mask per object and image; "predicted" =
# the segmenter's masks (only with --segmenter).
RUNS = (("lm", "lm", "gt"), ("lmo", "lmo", "gt"), ("lmo-predicted", "lmo", "predicted"), ("lmo-whole", "lmo", "none"),
        ("bin", "bin", "gt"), ("bin-merged", "bin", "merged"))


DATASET_TITLES = {"lm": "LM-style (unoccluded)", "lmo": "LM-O-style (occluded)", "bin": "bin-picking (multi-instance)",
                  "bin-merged": "bin-picking, one mask for all instances",
                  "lmo-predicted": "LM-O-style, predicted masks", "lmo-whole": "LM-O-style, no masks (whole scene)"}


# Every method (patchvote.methods) is benched. The back-end forms of PPF and FPFH say what the network
# adds over them under equal verification, 3dpvnet-classic what the back-end adds to the network.
BASELINES = METHODS[1:]  # the rows compared with 3DPVNet's


LM_MIN_VISIB = 0.9


BIN_INSTANCES = 5


IMAGES_PER_SCENE = 4


K_SWEEP = (0, 4, 8, 16, 24)


# The paper's Table 4 (ADD on LineMOD, real images, 600 epochs), for the page's comparison.
PAPER_TABLE4 = {"k = 0 (no neighbouring patches)": 0.634, "concatenation": 0.846, "WNFF": 0.955}


# The paper's network at the fast preset's sizes and budget: no neighbour geometry, one axis-angle
# vote per patch, k = 8.
PAPER_NETWORK = {"net": {"geometry": False, "hypotheses": 1, "rotation": "axis-angle"}, "patch": {"neighbours": 8}}


PAPER_SUFFIX = ", paper's network"


# The tiny configuration of --tiny (the test suite): a small network trained for a moment.
TINY_TRAIN = dict(patch={"radius": 0.3, "points": 32, "patches": 24, "neighbours": 4},
                  net={"backbone": (16, 32), "head": (64, 32)},
                  data={"views": 8, "distance_mm": (500.0, 700.0)},
                  train={"epochs": 1, "lr_steps": (100,)})
TINY_OBJECTNESS_SCENES = 10  # and its objectness head's training scenes


@dataclass(frozen=True)


class BenchConfig:
    """What ``patchvote bench`` measures.

    models: BOP models folder (obj_XXXXXX.ply + models_info.json); out: the work folder; objects: the
    object ids to benchmark (None: 1, 6, 10 when present, else the first three); frames: images per
    dataset; epochs: 3DPVNet training epochs (None: the preset's); methods: of METHODS; settings:
    ``section.key=value`` changes of every method's settings (``patchvote estimate --set``);
    ablations: also run Table 4 and the k sweep (on ``lmo``, object ``ablation_object``, default the
    first of ``objects``); k_sweep: the k values (None: K_SWEEP, or 0 and the
    configured k with ``tiny``); tiny: the tiny training configuration
    (TINY_TRAIN); segmenter: Mask R-CNN checkpoint folders, comma-separated (several: their
    ensemble), or 'train' to train one (see
    patchvote.bench.segmentation), whose masks the ``lmo-predicted`` run uses (None: no such run);
    segmenter_minutes: the training budget of 'train'; real_images: a BOP dataset of real RGB images
    with ground truth of the benchmarked objects (e.g. 50 real LM-O test images), on which the
    segmenter's detections are scored (AP50, top-1 recall, ...; with ``segmenter`` only; None: not
    measured); objectness_scenes: the rendered scenes each 3DPVNet checkpoint's objectness head trains
    on (``patchvote objectness``; the whole-scene run weights its votes by it); results_md: the page to write (None: OUT/RESULTS.md); scene_gt: a BOP scene_gt.json for the
    ``lmo`` layout (None: MODELS/../test/000002/scene_gt.json when it exists); workers: estimation
    processes; seed: data seed.
    """

    models: str
    out: str
    objects: tuple[int, ...] | None = None
    frames: int = 50
    epochs: int | None = None
    methods: tuple[str, ...] = METHODS
    ablations: bool = False
    k_sweep: tuple[int, ...] | None = None
    ablation_object: int | None = None
    tiny: bool = False
    results_md: str | None = None
    scene_gt: str | None = None
    workers: int = 1
    seed: int = 0
    segmenter: str | None = None
    segmenter_minutes: float = 60.0
    settings: tuple[str, ...] = ()
    objectness_scenes: int = SCENES
    real_images: str | None = None

    def check(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"bench: --frames must be >= 1, got {self.frames}")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"bench: --epochs must be >= 1, got {self.epochs}")
        if not self.methods or set(self.methods) - set(METHODS):
            raise ConfigError(f"bench: --methods: expected some of {','.join(METHODS)}, got {','.join(self.methods) or 'none'}")
        if self.k_sweep is not None and (not self.k_sweep or any(k < 0 for k in self.k_sweep)):
            raise ConfigError(f"bench: --k-sweep values must be >= 0, got {self.k_sweep}")
        for folder in [] if self.segmenter in (None, "train") else self.segmenter.split(","):
            if not (Path(folder) / "config.json").is_file():
                raise ConfigError(f"bench: --segmenter {folder}: not a checkpoint folder of `patchvote segment train` "
                                  "(no config.json); or pass 'train'")
        if self.real_images is not None:
            if not self.segmenter:
                raise ConfigError("bench: --real-images scores the segmenter's detections; it needs --segmenter")
            if not (Path(self.real_images) / "test").is_dir():
                raise ConfigError(f"bench: --real-images {self.real_images}: not a BOP dataset (no test/ folder of "
                                  "scenes with rgb/ and scene_gt.json)")
        if self.segmenter_minutes <= 0:
            raise ConfigError(f"bench: --segmenter-minutes must be > 0, got {self.segmenter_minutes}")
        if self.objectness_scenes < 1:
            raise ConfigError(f"bench: --objectness-scenes must be >= 1, got {self.objectness_scenes}")
        if self.workers < 1:
            raise ConfigError(f"bench: --workers must be >= 1, got {self.workers}")


def say(text: str) -> None:
    print(f"[bench] {text}", flush=True)


def training_record(tcfg: Config) -> dict:
    """What names a training in the bench's caches: its configuration and the parameters of its
    noise preset (a preset re-tuned under the same name trains another network)."""
    from patchvote.synth.noise import preset_parameters

    return {**tcfg.to_dict(), "noise_model": preset_parameters(tcfg.data.noise)}


def config_hash(obj) -> str:
    """A short, stable hash of a JSON-able value (dataclasses included)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]
