"""Stage 1, the data: the three synthetic BOP datasets, their targets restricted to the benchmarked
objects, and the merged masks of the bin-picking frames."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from patchvote.bench.config import BIN_INSTANCES, DATASET_TITLES, IMAGES_PER_SCENE, LM_MIN_VISIB, BenchConfig, say
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset, visible_counts
from patchvote.errors import ConfigError

__all__ = ["model_ids", "chosen_objects", "dataset_configs", "restrict_targets", "make_datasets", "merged_masks"]


def model_ids(models: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in models.glob("obj_*.ply") if p.stem.split("_")[1].isdigit())


def chosen_objects(cfg: BenchConfig, available: list[int]) -> tuple[int, ...]:
    if cfg.objects:
        unknown = sorted(set(cfg.objects) - set(available))
        if unknown:
            raise ConfigError(f"bench: --objects {unknown} not in {cfg.models} (it has {available})")
        return tuple(cfg.objects)
    if cfg.tiny:
        return tuple(available[:1])
    default = [o for o in (1, 6, 10) if o in available]
    return tuple(default or available[:3])


def layout_scene_gt(cfg: BenchConfig) -> Path | None:
    if cfg.scene_gt:
        path = Path(cfg.scene_gt)
        if not path.is_file():
            raise ConfigError(f"bench: --scene-gt {path} not found")
        return path
    path = Path(cfg.models).resolve().parent / "test" / "000002" / "scene_gt.json"
    return path if path.is_file() else None


def dataset_configs(cfg: BenchConfig, obj_ids: tuple[int, ...], available: list[int], scene_gt: Path | None) -> dict:
    """The SynthConfig of each dataset (see the module docstring), ``frames`` images each."""
    from patchvote.synth.scenes import SynthConfig

    scenes = math.ceil(cfg.frames / IMAGES_PER_SCENE)
    images = math.ceil(cfg.frames / scenes)
    common = dict(scenes=scenes, images=images, seed=cfg.seed, noise="structured-light")
    lm = SynthConfig(objects=obj_ids, instances=1, distractors=2, elevation_deg=(45.0, 85.0),
                     distance_mm=(500.0, 1100.0), **common)
    if scene_gt is not None:
        gt_ids = {g.obj_id for lst in io.load_scene_gt(scene_gt).values() for g in lst}
        lmo = SynthConfig(scenes=1, images=cfg.frames, objects=tuple(o for o in available if o in gt_ids),
                          layout="lmo-gt", layout_file=str(scene_gt), distractors=3, seed=cfg.seed, noise="structured-light")
    else:
        lmo = SynthConfig(objects=tuple(available), instances=1, distractors=4, elevation_deg=(15.0, 45.0),
                          distance_mm=(500.0, 1100.0), **common)
    binp = SynthConfig(objects=obj_ids[:1], instances=3 if cfg.tiny else BIN_INSTANCES, distractors=2,
                       elevation_deg=(60.0, 90.0), distance_mm=(500.0, 900.0), **common)
    return {"lm": lm, "lmo": lmo, "bin": binp}


def restrict_targets(root: Path, obj_ids: tuple[int, ...], min_visib: float | None) -> list[dict[str, int]]:
    """Rewrite ROOT/test_targets_bop19.json from test_targets_all.json: the targets of ``obj_ids``,
    and, with ``min_visib``, only the instances at least that visible (inst_count recounted)."""
    all_path = root / "test_targets_all.json"
    if not all_path.exists():
        io.save_test_targets(all_path, io.load_test_targets(root / "test_targets_bop19.json"))
    ds = BopDataset(root)
    keep, cache = [], {}
    for t in io.load_test_targets(all_path):
        if t["obj_id"] not in obj_ids:
            continue
        if min_visib is not None:
            s = t["scene_id"]
            if s not in cache:
                cache = {s: (ds.scene_gt(s), ds.scene_gt_info(s))}
            gts, infos = cache[s]
            n = visible_counts(gts[t["im_id"]], infos[t["im_id"]], min_visib).get(t["obj_id"], 0)
            if n == 0:
                continue
            t = {**t, "inst_count": n}
        keep.append(t)
    io.save_test_targets(root / "test_targets_bop19.json", keep)
    return keep


def _visibility(root: Path, targets: list[dict[str, int]]) -> dict:
    """visib_fract of the targets' ground truths: mean, min, and their number."""
    ds = BopDataset(root)
    fr, cache = [], {}
    for t in targets:
        s = t["scene_id"]
        if s not in cache:
            cache = {s: (ds.scene_gt(s), ds.scene_gt_info(s))}
        gts, infos = cache[s]
        fr += [i.visib_fract for g, i in zip(gts[t["im_id"]], infos[t["im_id"]]) if g.obj_id == t["obj_id"]]
    return {"gt": len(fr), "visib_mean": float(np.mean(fr)) if fr else None, "visib_min": float(np.min(fr)) if fr else None}


def make_datasets(cfg: BenchConfig, obj_ids: tuple[int, ...], available: list[int]) -> dict:
    """Generate (or reuse) the three datasets. Returns: name -> record (path, config, targets...)."""
    from patchvote.synth.scenes import _config_json, generate_dataset, same_config

    models = Path(cfg.models)
    out = {}
    for name, synth in dataset_configs(cfg, obj_ids, available, layout_scene_gt(cfg)).items():
        root = Path(cfg.out) / "data" / name
        done = root / "synth_config.json"
        if done.exists():
            if not same_config(json.loads(done.read_text()), synth, models):
                raise ConfigError(f"bench: {root} was generated with other options; delete it or choose another --out")
            say(f"data {name}: reusing {root}")
        else:
            say(f"data {name}: generating {synth.scenes * synth.images} images ({DATASET_TITLES[name]})")
            generate_dataset(models, root, synth)
        targets = restrict_targets(root, obj_ids, LM_MIN_VISIB if name == "lm" else None)
        images = {(t["scene_id"], t["im_id"]) for t in targets}
        out[name] = {"path": str(root), "title": DATASET_TITLES[name], "synth": _config_json(synth, models),
                     "images": len(images), "targets": len(targets), "instances": sum(t["inst_count"] for t in targets),
                     **_visibility(root, targets)}
        if not targets:
            raise ConfigError(f"bench: dataset {name} has no target of the objects {list(obj_ids)}; raise --frames")
    return out


def merged_masks(root: Path, obj_ids: tuple[int, ...]) -> Path:
    """Write (or reuse) ROOT/merged_masks.json: for each target image and object, one segmentation
    that is the union of the visible masks of all its instances (score 1), as a semantic segmentation
    network gives. Returns: the file."""
    from patchvote.segment.coco import Segmentation, write_segmentations

    path = root / "merged_masks.json"
    if path.exists():
        return path
    ds = BopDataset(root)
    segs = []
    for t in io.load_test_targets(root / "test_targets_bop19.json"):
        if t["obj_id"] not in obj_ids:
            continue
        frame = ds.frame(t["scene_id"], t["im_id"], load_rgb=False, load_masks=True)
        masks = [i.mask_visib for i in frame.instances if i.obj_id == t["obj_id"] and i.mask_visib is not None]
        if masks:
            segs.append(Segmentation.from_mask(t["scene_id"], t["im_id"], t["obj_id"], 1.0, np.logical_or.reduce(masks)))
    write_segmentations(path, segs)
    return path
