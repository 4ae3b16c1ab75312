"""Units checked where they are read: a CAD model whose size is implausible in mm (diameter below 5 mm
or above 5 m) and a depth image whose depths, x depth_scale, lie mostly outside 0.05-20 m are refused
with the likely unit and the fix; ``train --model-scale`` trains such a model in mm."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.errors import BopFormatError, ConfigError
from patchvote.estimate import PatchVoteEstimator
from patchvote.segment.masks import check_scale
from patchvote.train.checkpoint import load_checkpoint
from patchvote.train.loop import train
from tests.faults.cli import fails
from tests.tiny import tiny


def _scaled_models(part_models: Path, folder: Path, mesh_scale: float, info_scale: float) -> Path:
    """The test part's models folder with its mesh and its models_info.json scaled apart."""
    folder.mkdir()
    mesh = trimesh.load(part_models / "obj_000001.ply")
    mesh.apply_scale(mesh_scale)
    mesh.export(folder / "obj_000001.ply")
    info = io.load_models_info(part_models / "models_info.json")[1]
    (folder / "models_info.json").write_text(json.dumps({"1": {
        "diameter": info.diameter * info_scale, **{f"min_{a}": v * info_scale for a, v in zip("xyz", info.min)},
        **{f"size_{a}": v * info_scale for a, v in zip("xyz", info.size)}}}))
    return folder


@pytest.mark.parametrize("scale, says", [
    (0.001, ("1.diameter", "mm is implausible", "likely in metres (9", "--model-scale 1000")),
    (1000.0, ("1.diameter", "mm is implausible", "likely in micrometres (9", "--model-scale 0.001")),
])
def test_train_refuses_a_model_not_in_mm_at_once(part_models, tmp_path, capsys, scale, says):
    models = _scaled_models(part_models, tmp_path / "models", scale, scale)
    t0 = time.perf_counter()
    fails(capsys, "train", "--models", str(models), "--obj-id", "1", "--out", str(tmp_path / "ckpts"), "--epochs", "1",
          "--quiet", says=("models_info.json", *says))
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "ckpts").exists()
    with pytest.raises(BopFormatError, match="likely in"):  # the same wherever models are read
        io.load_models_info(models / "models_info.json")


def test_mesh_in_other_units_than_its_models_info(part_models, tmp_path, capsys):
    models = _scaled_models(part_models, tmp_path / "models", 0.001, 1.0)  # mesh in metres, models_info in mm
    fails(capsys, "train", "--models", str(models), "--obj-id", "1", "--out", str(tmp_path / "ckpts"), "--epochs", "1",
          "--quiet", says=("obj_000001.ply", "the mesh spans 0.09", "0.001x its models_info diameter", "different units", "rescale the mesh to mm"))
    fails(capsys, "synth", "--models", str(models), "--out", str(tmp_path / "ds"), "--images", "1",
          says=("obj_000001.ply", "different units"))
    (models / "models_info.json").unlink()  # synth without models_info: the mesh's own size
    fails(capsys, "synth", "--models", str(models), "--out", str(tmp_path / "ds"), "--images", "1",
          says=("obj_000001.ply", "likely in metres", "Rescale"))


def test_model_scale_trains_a_model_in_metres_as_the_one_in_mm(part_models, data, tmp_path):
    models = _scaled_models(part_models, tmp_path / "models", 0.001, 0.001)
    info = io.load_models_info(models / "models_info.json", scale=1000.0)[1]
    mm = io.load_models_info(part_models / "models_info.json")[1]
    assert info.diameter == pytest.approx(mm.diameter) and np.allclose(info.min, mm.min)
    cfg = tiny(train={"epochs": 1})
    res = train(models / "obj_000001.ply", 1, info, tmp_path / "ckpts", cfg, progress=False, model_scale=1000.0)
    _, _, ckpt = load_checkpoint(res.folder)
    assert ckpt.model_scale == 1000.0 and ckpt.diameter == pytest.approx(mm.diameter)
    ours = io.load_model(res.folder / "model.ply").vertices  # the checkpoint's model is the mesh in mm
    assert np.abs(ours.min(0) - mm.min).max() < 1e-3 and np.abs(np.ptp(ours, axis=0) - mm.size).max() < 1e-3
    PatchVoteEstimator.load(tmp_path / "ckpts").check_models(BopDataset(data))  # and fits the dataset in mm
    with pytest.raises(ConfigError, match="--model-scale 1000, resumed with 1"):
        train(models / "obj_000001.ply", 1, info, tmp_path / "ckpts", cfg, progress=False, resume=True)


def test_depth_outside_a_cameras_range_names_the_unit(data, tmp_path):
    png = BopDataset(data).scene_dir(0) / "depth" / "000000.png"
    assert np.median(io.load_depth(png, 0.1)[io.load_depth(png, 0.1) > 0]) > 400  # the frames: 0.5-0.7 m
    for scale, says in ((1e-4, r"median 0\.\d+ mm .*likely in metres, not mm: depth_scale 0\.1 would give mm"),
                        (10.0, r"likely in 0\.1 mm, not mm: depth_scale 1 would give mm"),
                        (100.0, r"likely in micrometres, not mm: depth_scale 0\.1 would give mm")):
        with pytest.raises(BopFormatError, match=says) as e:
            io.load_depth(png, scale)
        assert "000000.png" in str(e.value) and "camera.json or scene_camera.json" in str(e.value)
    mostly_empty = np.zeros((48, 64))
    mostly_empty[:2] = 600.0  # a few valid pixels, all in range
    io.save_depth(tmp_path / "d.png", mostly_empty, 0.1)
    assert io.load_depth(tmp_path / "d.png", 0.1).max() == pytest.approx(600.0)


def test_check_scale_refuses_a_segment_no_object_of_that_size_gives():
    rng = np.random.default_rng(0)
    cube = lambda side: rng.uniform(0, side, (500, 3)) + [0, 0, 600.0]  # noqa: E731
    check_scale(cube(60.0), 90.0)
    with pytest.raises(ConfigError, match=r"about \d+x too near for its model"):
        check_scale(cube(1.0), 90.0)
    with pytest.raises(ConfigError, match=r"about \d+x too far for its model"):
        check_scale(cube(2000.0), 90.0)
    check_scale(cube(400.0), 90.0, instances=3)  # several instances: a wider segment
