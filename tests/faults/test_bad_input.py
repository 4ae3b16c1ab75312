"""Fault injection: each bad input, through the public CLI and API, gives a clear error naming the file
or field (or a counted skip), no traceback, no partial output; a re-run after fixing the input
completes with every row."""
from __future__ import annotations

import copy
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from patchvote import errors
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import read_results
from patchvote.config import Config
from patchvote.errors import BopFormatError, CheckpointError, ConfigError
from patchvote.estimate import PatchVoteEstimator, Target
from patchvote.runner import image_targets
from tests.faults.cli import CSV, ENV, REPO, estimate_args, fails, rows
from tests.faults.cli import run as run_cli
from tests.procs import alive, children
from tests.tiny import train_again_in_place

# --------------------------------------------------------------------------------------- exceptions
@pytest.mark.parametrize("cls", [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, Exception)])
def test_every_error_round_trips_through_pickle(cls):
    e = cls("/data/x.json", "expected a list", "field") if cls is BopFormatError else cls("something is wrong")
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is cls and str(back) == str(e)
    if cls is BopFormatError:
        assert (back.path, back.field) == (e.path, e.field)


# -------------------------------------------------------------------------------------- masks, frames
def test_load_mask_non_zero_is_object(tmp_path):
    square = np.zeros((120, 160), np.uint8)
    square[10:110, 20:120] = 1
    for name, img in {"01": square, "0255": square * 255, "u16": square.astype(np.uint16) * 65535,
                      "u16_one": square.astype(np.uint16)}.items():
        cv2.imwrite(str(tmp_path / f"{name}.png"), img)
        assert io.load_mask(tmp_path / f"{name}.png").sum() == 100 * 100, name
    cv2.imwrite(str(tmp_path / "rgb.png"), np.dstack([square * 255] * 3))
    with pytest.raises(BopFormatError, match=r"rgb.png.*single-channel.*3 channel"):
        io.load_mask(tmp_path / "rgb.png")


def _frame_inputs(data: Path, tmp: Path, depth_scale: float | None = None, **camera) -> dict[str, Path]:
    """estimate-frame's inputs from image 0 of the dataset: depth, camera.json, the instance's mask 0/255."""
    ds = BopDataset(data)
    cam = ds.scene_camera(0)[0]
    K = cam.K
    d = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": 640, "height": 480,
         "depth_scale": cam.depth_scale if depth_scale is None else depth_scale}
    d.update(camera)
    (tmp / "camera.json").write_text(json.dumps(d))
    shutil.copy(ds.scene_dir(0) / "depth" / "000000.png", tmp / "depth.png")
    shutil.copy(ds.scene_dir(0) / "mask_visib" / "000000_000000.png", tmp / "mask.png")
    return {"depth": tmp / "depth.png", "camera": tmp / "camera.json", "mask": tmp / "mask.png"}


def _frame_args(f: dict[str, Path], ckpts: Path, *more: str, mask: str | None = None) -> list[str]:
    return ["estimate-frame", "--depth", str(f["depth"]), "--camera", str(f["camera"]), "--checkpoints", str(ckpts),
            "--mask", mask or f"1:{f['mask']}", *more]


def test_estimate_frame_masks_01_0255_16bit_agree(data, tiny_checkpoints, tmp_path, capsys):
    f = _frame_inputs(data, tmp_path)
    m = cv2.imread(str(f["mask"]), cv2.IMREAD_UNCHANGED) > 0
    variants = {"0255": f["mask"]}
    for name, img in {"01": m.astype(np.uint8), "u16": m.astype(np.uint16) * 65535}.items():
        variants[name] = tmp_path / f"mask_{name}.png"
        cv2.imwrite(str(variants[name]), img)
    poses = {}
    for name, path in variants.items():
        code, out, err = run_cli(capsys, *_frame_args(f, tiny_checkpoints, "--out", str(tmp_path / f"{name}.json"),
                                                   mask=f"1:{path}"))
        assert code == 0, err
        poses[name] = json.loads((tmp_path / f"{name}.json").read_text())["poses"]
        assert json.loads(out)["poses"] == poses[name]
        for p in poses[name]:
            assert p.pop("timings_s").keys() >= {"cloud", "network", "refine"}
    assert poses["0255"]
    for name in ("01", "u16"):  # the same cloud: the same poses, to the last bit
        assert poses[name] == poses["0255"]


def test_estimate_frame_bad_inputs(data, tiny_checkpoints, tmp_path, capsys):
    f = _frame_inputs(data, tmp_path)
    ok = _frame_args(f, tiny_checkpoints)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640), np.uint8))
    dot = tmp_path / "dot.png"
    one = np.zeros((480, 640), np.uint8)
    one[tuple(np.argwhere(cv2.imread(str(f["mask"]), 0) > 0)[0])] = 255
    cv2.imwrite(str(dot), one)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((240, 320), 255, np.uint8))
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(f["depth"].read_bytes()[:300])
    not_png = tmp_path / "not_png.png"
    not_png.write_text('{"a": 1}')
    out = tmp_path / "poses.json"
    cases = {
        "empty mask": (_frame_args(f, tiny_checkpoints, mask=f"1:{blank}"), ("blank.png", "empty mask")),
        "1-pixel mask": (_frame_args(f, tiny_checkpoints, mask=f"1:{dot}"), ("dot.png", "only 1 valid depth pixels")),
        "mask of another size": (_frame_args(f, tiny_checkpoints, mask=f"1:{small}"), ("small.png", "expected a mask of shape (480, 640)")),
        "missing mask": (_frame_args(f, tiny_checkpoints, mask=f"1:{tmp_path / 'none.png'}"), ("none.png", "not found")),
        "mask without id": (_frame_args(f, tiny_checkpoints, mask=str(f["mask"])), ("--mask", "OBJ_ID:MASK.png")),
        "object without checkpoint": (_frame_args(f, tiny_checkpoints, mask=f"2:{f['mask']}"), ("obj_000002", "not found")),
        "truncated depth PNG": (ok[:2] + [str(truncated)] + ok[3:], ("truncated.png", "not a readable image")),
        "JSON as depth PNG": (ok[:2] + [str(not_png)] + ok[3:], ("not_png.png", "not a readable image")),
        "mask as depth PNG": (ok[:2] + [str(f["mask"])] + ok[3:], ("mask.png", "16-bit depth PNG")),
        "instances 0": (ok + ["--instances", "0"], ("--instances", "at least 1")),
        "instances -1": (ok + ["--instances", "-1"], ("--instances", "at least 1")),
        "masks json": (ok[:-2] + ["--masks", "segm.json", "--obj", "1"], ("--masks", "expected 'plane', 'none' or 'maskrcnn:")),
        "maskrcnn without colour": (ok[:-2] + ["--masks", f"maskrcnn:{tmp_path}", "--obj", "1"], ("--masks maskrcnn", "give --rgb")),
        "maskrcnn and mask files": (ok + ["--masks", f"maskrcnn:{tmp_path}", "--obj", "1"], ("exclude each other", "Mask R-CNN")),
    }
    for name, (argv, says) in cases.items():
        fails(capsys, *argv, "--out", str(out), says=says)
        assert not out.exists(), name


@pytest.mark.parametrize("camera, says", [
    ({"depth_scale": 0}, ("camera.json", "depth_scale", "positive")),
    ({"depth_scale": -0.1}, ("camera.json", "depth_scale", "positive")),
    ({"depth_scale": 1e-4}, ("depth.png", "median 0.", "likely in metres", "depth_scale 0.1 would give mm")),
    ({"depth_scale": 100.0}, ("depth.png", "likely in micrometres", "depth_scale 0.1 would give mm")),
    ({"fx": 0}, ("camera.json", "fx/fy", "positive focal lengths")),
    ({"fy": float("nan")}, ("camera.json", "fy", "finite number")),
    ({"cx": float("inf")}, ("camera.json", "cx", "finite number")),
    ({"cx": 900.0}, ("camera.json", "principal point")),
    ({"width": 320.5}, ("camera.json", "width/height", "integer")),
    ({"width": 320}, ("depth.png", "shape (480, 320)")),
])
def test_estimate_frame_bad_camera(data, tiny_checkpoints, tmp_path, capsys, camera, says):
    f = _frame_inputs(data, tmp_path, **camera)
    fails(capsys, *_frame_args(f, tiny_checkpoints), says=says)


def test_depth_nan_inf_zero_and_degenerate_clouds(data, tiny_checkpoints):
    est = PatchVoteEstimator.load(tiny_checkpoints)
    frame = BopDataset(data).frame(0, 0)
    mask = frame.instances[0].mask_visib
    depth = frame.depth.copy()
    depth[::3] = np.nan
    depth[1::3] = np.inf
    for e in est.estimate(depth, frame.K, [Target(1, mask=mask)]):
        assert np.all(np.isfinite(e.T_m2c))
    assert est.estimate(np.zeros_like(depth), frame.K, [Target(1, mask=mask)]) == []
    assert "no valid" in est.skips[0].reason
    bad_K = frame.K.copy()
    bad_K[0, 0] = np.nan
    assert est.estimate(frame.depth, bad_K, [Target(1, mask=mask)]) == [] and "non-finite" in est.skips[0].reason
    for cloud in (np.tile([[0.0, 0.0, 600.0]], (500, 1)),  # all identical
                  np.c_[np.linspace(0, 100, 500), np.zeros(500), np.full(500, 600.0)]):  # colinear
        assert est.estimate(frame.depth, frame.K, [Target(1, cloud=cloud)]) == []
        assert len(est.skips) == 1 and est.skips[0].obj_id == 1


# ------------------------------------------------------------------------------------- checkpoints
def _tampered(tiny_checkpoints: Path, tmp_path: Path, edit) -> Path:
    root = tmp_path / "ckpts"
    shutil.copytree(tiny_checkpoints, root)
    cfg = root / "obj_000001" / "config.json"
    meta = json.loads(cfg.read_text())
    edit(meta)
    cfg.write_text(json.dumps(meta))
    return root


@pytest.mark.parametrize("edit, says", [
    (lambda m: m["config"]["net"].update(backbone=64), "net.backbone: expected a list"),
    (lambda m: m["config"]["patch"].update(radius="0.25"), "patch.radius: expected float, got '0.25'"),
    (lambda m: m["config"]["patch"].update(radius=float("nan")), "patch.radius: expected a finite number"),
    (lambda m: m["config"]["train"].update(epochs=0), "train: expected epochs >= 1"),
    (lambda m: m["config"]["data"].update(sources="views"), "data: unknown fields ['sources']"),
    (lambda m: m.update(symmetries=[[1, 2, 3]]), "'symmetries': expected a list of finite 4x4 matrices"),
    (lambda m: m.update(diameter=float("nan")), "'diameter': expected a finite number > 0"),
    (lambda m: m.update(diameter=-5), "'diameter': expected a finite number > 0"),
    (lambda m: m.update(obj_id="1"), "'obj_id': expected an integer >= 1"),
    (lambda m: m.update(obj_id=2), "holds the checkpoint of object 2"),
    (lambda m: m.update(model_sha256="abc"), "'model_sha256': expected 64 hexadecimal digits"),
    (lambda m: m.update(model_sha256="0" * 64), "model.ply: not the CAD model the network was trained on"),
])
def test_tampered_checkpoint_config(tiny_checkpoints, tmp_path, edit, says):
    root = _tampered(tiny_checkpoints, tmp_path, edit)
    with pytest.raises(CheckpointError) as e:
        PatchVoteEstimator.load(root)
    msg = str(e.value)
    assert says in msg and ("config.json" in msg or "model.ply" in msg), msg


def test_tampered_checkpoint_through_the_cli(data, tiny_checkpoints, tmp_path, capsys):
    root = _tampered(tiny_checkpoints, tmp_path, lambda m: m["config"]["patch"].update(radius="0.25"))
    out = tmp_path / CSV
    fails(capsys, *estimate_args(data, root, out), says=("config.json", "patch.radius"))
    assert not out.exists()
    f = _frame_inputs(data, tmp_path)
    fails(capsys, *_frame_args(f, root), says=("config.json", "patch.radius"))


def test_checkpoint_folders_must_match_their_object(tiny_checkpoints, tmp_path):
    root = tmp_path / "ckpts"
    shutil.copytree(tiny_checkpoints, root)
    shutil.copytree(root / "obj_000001", root / "obj_1")  # two folders of one id
    with pytest.raises(CheckpointError, match=r"obj_1: the folder holds the checkpoint of object 1.*obj_000001"):
        PatchVoteEstimator.load(root)
    shutil.rmtree(root / "obj_1")
    with open(root / "obj_000001" / "model.ply", "ab") as fh:  # a model swapped after training
        fh.write(b"\n")
    with pytest.raises(CheckpointError, match="model.ply: not the CAD model"):
        PatchVoteEstimator.load(root)


def test_corrupt_resume_file(tiny_checkpoints, tmp_path):
    import torch
    from safetensors.torch import save_file

    from patchvote.model.net import PatchVoteNet
    from patchvote.train.checkpoint import load_checkpoint, load_resume

    net, cfg, _ = load_checkpoint(tiny_checkpoints / "obj_000001")
    opt = torch.optim.Adam(net.parameters())
    folder = tmp_path / "obj_000001"
    folder.mkdir()
    (folder / "resume.safetensors").write_bytes(b"\x00garbage" * 20)
    with pytest.raises(CheckpointError, match="resume.safetensors: unreadable resume state"):
        load_resume(folder, net, opt)
    tensors = {f"net.{k}": v.contiguous() for k, v in net.state_dict().items()}
    save_file(tensors, str(folder / "resume.safetensors"), metadata={"format_version": "1", "epoch": "x", "param_groups": "{"})
    with pytest.raises(CheckpointError, match="resume.safetensors: malformed optimiser state or epoch"):
        load_resume(folder, PatchVoteNet(cfg.net, cfg.patch.neighbours), opt)


def test_config_round_trip_and_types():
    for name in ("fast", "paper"):
        cfg = Config.preset(name)
        assert Config.from_dict(json.loads(cfg.to_json())) == cfg
    d = Config.preset("fast").to_dict()
    for section, key, value in (("net", "geometry", 1), ("train", "lr_steps", [40, "52"]), ("data", "distance_mm", [400.0])):
        bad = copy.deepcopy(d)
        bad[section][key] = value
        with pytest.raises(ConfigError, match=f"{section}.{key}"):
            Config.from_dict(bad)
    with pytest.raises(ConfigError, match="unknown sections"):
        Config.from_dict({**d, "extra": {}})


# ---------------------------------------------------------------------------- dataset-level estimate
def test_bad_or_missing_file_is_reported_and_retried_after_fixing(copy_of, tiny_checkpoints, reference, tmp_path, capsys):
    ds = copy_of()
    depth = ds / "test" / "000000" / "depth" / "000003.png"
    good = depth.read_bytes()
    depth.write_bytes(good[:200])  # truncated
    mask = ds / "test" / "000000" / "mask_visib" / "000005_000000.png"
    good_mask = mask.read_bytes()
    mask.write_text("not a png")
    gone = {p: p.read_bytes() for p in (ds / "test" / "000000" / "depth" / "000001.png",
                                          ds / "test" / "000000" / "mask_visib" / "000006_000000.png")}
    for p in gone:
        p.unlink()
    out = tmp_path / CSV
    err = fails(capsys, *estimate_args(ds, tiny_checkpoints, out),
                says=("4 images not estimated", "000003.png: not a readable image", "000005_000000.png",
                      "depth/000001.png: depth image not found", "mask_visib/000006_000000.png: mask file not found"))
    assert all(f"scene 0 image {i}:" in err for i in (1, 3, 5, 6))
    assert {(r[0], r[1]) for r in rows(out)} == {(r[0], r[1]) for r in reference} - {(0, 1), (0, 3), (0, 5), (0, 6)}
    depth.write_bytes(good)
    mask.write_bytes(good_mask)
    for p, b in gone.items():
        p.write_bytes(b)
    code, stdout, err = run_cli(capsys, *estimate_args(ds, tiny_checkpoints, out))
    assert code == 0, err
    assert "4 images estimated (4 already done)" in stdout
    assert rows(out) == reference


def test_depth_scale_off_by_1000_fails_the_images(copy_of, tiny_checkpoints, reference, tmp_path, capsys):
    ds = copy_of()
    cams = ds / "test" / "000000" / "scene_camera.json"
    good = cams.read_text()
    cams.write_text(good.replace('"depth_scale": 0.1', '"depth_scale": 0.0001'))
    out = tmp_path / CSV
    fails(capsys, *estimate_args(ds, tiny_checkpoints, out), says=("8 images not estimated", "depth/000000.png", "likely in metres",
                                                                       "depth_scale 0.1 would give mm"))
    assert read_results(out) == []
    cams.write_text(good.replace('"depth_scale": 0.1', '"depth_scale": 0'))
    fails(capsys, *estimate_args(ds, tiny_checkpoints, out), says=("scene_camera.json", "0.depth_scale", "positive"))
    cams.write_text(good)
    assert run_cli(capsys, *estimate_args(ds, tiny_checkpoints, out))[0] == 0
    assert rows(out) == reference


@pytest.mark.parametrize("file, text, says", [
    ("test/000000/scene_camera.json", '{"0": {"cam_K": [1, 2]', ("scene_camera.json", "not valid JSON")),
    ("test/000000/scene_camera.json", "[]", ("scene_camera.json", "expected a JSON object")),
    ("test/000000/scene_camera.json", "", ("scene_camera.json", "not valid JSON")),
    ("test_targets_bop19.json", '[{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 0}]',
     ("test_targets_bop19.json", "[0].inst_count", "integer >= 1")),
    ("test_targets_bop19.json", '{"scene_id": 0}', ("test_targets_bop19.json", "expected a list of targets")),
    ("models/models_info.json", '{"1": {"diameter": "90"}}', ("models_info.json", "1.diameter", "finite number")),
])
def test_malformed_dataset_json_writes_nothing(copy_of, tiny_checkpoints, tmp_path, capsys, file, text, says):
    ds = copy_of()
    (ds / file).write_text(text)
    out = tmp_path / CSV
    fails(capsys, *estimate_args(ds, tiny_checkpoints, out), says=says)
    assert not out.exists()


def test_segmentation_json_with_bad_rle(data, tiny_checkpoints, tmp_path, capsys):
    from patchvote.segment.coco import Segmentation, write_segmentations

    m = np.zeros((480, 640), bool)
    m[100:200, 100:200] = True
    seg = Segmentation.from_mask(0, 0, 1, 0.9, m).to_json()
    seg["segmentation"]["size"] = [480, 641]  # counts now sum to 480*640, not H*W
    path = tmp_path / "segm.json"
    path.write_text(json.dumps([seg]))
    out = tmp_path / CSV
    fails(capsys, *estimate_args(data, tiny_checkpoints, out, "--masks", str(path)),
           says=("segm.json", "[0].segmentation", "summing to H*W = 307680"))
    assert not out.exists()
    write_segmentations(path, [Segmentation.from_mask(0, 0, 1, 0.9, m)])
    assert run_cli(capsys, *estimate_args(data, tiny_checkpoints, out, "--masks", str(path)))[0] == 0


def test_results_csv_resumption(data, tiny_checkpoints, reference, tmp_path, capsys):
    out = tmp_path / CSV
    done = out.with_name(CSV + ".done")
    argv = estimate_args(data, tiny_checkpoints, out)
    assert run_cli(capsys, *argv)[0] == 0
    # the CSV deleted, its record kept: everything is estimated again
    out.unlink()
    code, stdout, _ = run_cli(capsys, *argv)
    assert code == 0 and "8 images estimated (0 already done)" in stdout and rows(out) == reference
    # the CSV replaced by an older, shorter copy: the images it lacks are estimated again
    lines = out.read_text().splitlines(keepends=True)
    out.write_text("".join(lines[:4]))
    code, stdout, _ = run_cli(capsys, *argv)
    assert code == 0 and "5 images estimated (3 already done)" in stdout and rows(out) == reference
    # a CSV with a bad row: refused, untouched
    bad = "".join(lines[:3]) + "0,4,1,0.5,1 0 0,0 0 500,0.1\n" + "".join(lines[3:])
    out.write_text(bad)
    fails(capsys, *argv, says=(CSV, "line 4 column R", "expected 9 values"))
    assert out.read_text() == bad
    fails(capsys, "evaluate", "--dataset", str(data), "--results", str(out), "--metrics", "add",
           says=(CSV, "line 4 column R"))
    # another tool's CSV (no record beside it): refused, untouched
    out.write_text("".join(lines))
    done.unlink()
    fails(capsys, *argv, says=(CSV, "no 3dpvnet_part-test.csv.done record"))
    assert out.read_text() == "".join(lines)
    # a corrupt record
    done.write_text("0 0 1\nzero one\n0 2 1\n")
    fails(capsys, *argv, says=(".done", "line 2", "SCENE IMAGE ROWS"))
    assert out.read_text() == "".join(lines)


def test_results_csv_of_another_run_is_not_resumed(data, tiny_checkpoints, reference, tmp_path, capsys):
    out = tmp_path / CSV
    argv = estimate_args(data, tiny_checkpoints, out)
    assert run_cli(capsys, *argv)[0] == 0
    run_file = out.with_name(CSV + ".run.json")
    run = json.loads(run_file.read_text())
    assert run["method"] == "3dpvnet" and run["source"] == str(tiny_checkpoints.resolve()) and len(run["code"]) == 12
    # complete, though estimated by another code: reused as it is
    run_file.write_text(json.dumps({**run, "code": "0" * 12}))
    code, stdout, _ = run_cli(capsys, *argv)
    assert code == 0 and "0 images estimated (8 already done)" in stdout and rows(out) == reference
    # images left to do: refused, naming what differs
    lines = out.read_text().splitlines(keepends=True)
    out.write_text("".join(lines[:4]))
    fails(capsys, *argv, says=(CSV, f"code {'0' * 12} -> {run['code']}", "move it away"))
    assert rows(out) and set(rows(out)) < set(reference)  # its whole images kept, nothing added
    # another masks source likewise
    run_file.write_text(json.dumps(run))
    fails(capsys, *argv[:-1], "--masks", "plane", "--quiet", says=(CSV, "masks gt -> plane"))
    assert run_cli(capsys, *argv)[0] == 0 and rows(out) == reference  # the same run resumes


def test_results_csv_of_a_network_trained_again_in_its_folder_is_not_resumed(data, tiny_checkpoints, tmp_path, capsys):
    ckpts = tmp_path / "ckpts"
    shutil.copytree(tiny_checkpoints, ckpts)
    out = tmp_path / CSV
    argv = estimate_args(data, ckpts, out)
    assert run_cli(capsys, *argv)[0] == 0
    before = json.loads(out.with_name(CSV + ".run.json").read_text())["source_content"]
    out.write_text("".join(out.read_text().splitlines(keepends=True)[:4]))  # images left to do
    train_again_in_place(ckpts)  # the same folder, other weights
    fails(capsys, *argv, says=(CSV, f"source_content {before} -> ", "move it away"))


def test_out_where_a_file_is(data, tiny_checkpoints, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    fails(capsys, *estimate_args(data, tiny_checkpoints, tmp_path / "file" / CSV), says=("file",))


def test_targets_rule_is_the_evaluations(copy_of, tiny_checkpoints, tmp_path, capsys):
    ds = copy_of()
    (ds / "test_targets_bop19.json").unlink()
    info_path = ds / "test" / "000000" / "scene_gt_info.json"
    infos = json.loads(info_path.read_text())
    infos["2"][0]["visib_fract"] = 0.05  # barely visible: neither estimated nor scored
    info_path.write_text(json.dumps(infos))
    dataset = BopDataset(ds)
    targets = image_targets(dataset)
    assert (0, 2) not in targets and len(targets) == 7
    out = tmp_path / CSV
    assert run_cli(capsys, *estimate_args(ds, tiny_checkpoints, out))[0] == 0
    assert {(r.scene_id, r.im_id) for r in read_results(out)} == set(targets)
    assert run_cli(capsys, "evaluate", "--dataset", str(ds), "--results", str(out), "--metrics", "f1")[0] == 0
    result = json.loads(out.with_name(out.stem + "_eval.json").read_text())
    assert result["counts"]["targets"] == 7 and "visib_fract >= 0.1" in result["targets"]
    (ds / "test" / "000000" / "scene_gt_info.json").unlink()
    with pytest.raises(BopFormatError, match="scene_gt_info.json: missing"):
        image_targets(BopDataset(ds))


def test_bench_results_page_defaults_inside_out():
    from patchvote.bench import BenchConfig
    from patchvote.cli import build_parser

    args = build_parser().parse_args(["bench", "--models", "m", "--out", "o"])
    assert args.results_md is None and BenchConfig("m", "o").results_md is None


def test_bench_names_the_segmenter_folder_that_is_no_checkpoint(part_models, tmp_path, capsys):
    one = tmp_path / "seg0"
    one.mkdir()
    (one / "config.json").write_text("{}")
    fails(capsys, "bench", "--models", str(part_models), "--out", str(tmp_path / "out"), "--tiny", "--segmenter",
          f"{one},{tmp_path / 'seg1'}", says=(f"--segmenter {tmp_path / 'seg1'}: not a checkpoint folder", "no config.json"))
    assert not (tmp_path / "out").exists()


def test_bench_real_images_need_a_segmenter_and_a_bop_folder(part_models, tmp_path, capsys):
    base = ["bench", "--models", str(part_models), "--out", str(tmp_path / "out"), "--tiny"]
    fails(capsys, *base, "--real-images", str(tmp_path), says=("--real-images scores the segmenter's detections",
                                                                "it needs --segmenter"))
    fails(capsys, *base, "--segmenter", "train", "--real-images", str(tmp_path / "none"),
          says=(f"--real-images {tmp_path / 'none'}: not a BOP dataset", "no test/ folder"))
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------- kill, resume
def test_kill_workers_mid_run_then_resume(data24, tiny_checkpoints, tmp_path):
    ds = data24
    argv = ["-m", "patchvote", *estimate_args(ds, tiny_checkpoints, tmp_path / "full" / CSV, "--workers", "2")]
    assert subprocess.run([sys.executable, *argv], env=ENV, cwd=REPO, capture_output=True, timeout=600).returncode == 0
    full = rows(tmp_path / "full" / CSV)
    assert len({r[:2] for r in full}) == 24
    out = argv.index(str(tmp_path / "full" / CSV))
    for stop in ("SIGKILL to the group", "SIGTERM to the parent", "SIGKILL to the parent"):
        cut = tmp_path / stop.replace(" ", "-") / CSV
        argv[out] = str(cut)
        proc = subprocess.Popen([sys.executable, *argv], env=ENV, cwd=REPO, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        done = cut.with_name(CSV + ".done")
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if done.exists() and len(done.read_text().splitlines()) >= 3:
                break
            time.sleep(0.01)
        if stop == "SIGKILL to the group":
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        else:  # the parent alone: by SIGTERM (a scheduler) it stops its workers; by SIGKILL they end with it
            workers = children(proc.pid)
            assert workers, "no worker processes seen"
            os.kill(proc.pid, getattr(signal, stop.split()[0]))
            assert proc.wait(timeout=60) == (130 if stop.startswith("SIGTERM") else -signal.SIGKILL)
            deadline = time.time() + 30
            while time.time() < deadline and any(map(alive, workers)):
                time.sleep(0.1)
            assert not any(map(alive, workers)), "workers outlived their parent"
        n = len(done.read_text().splitlines())
        assert 3 <= n < 24, f"{stop}: the run was not interrupted mid-way"
        assert subprocess.run([sys.executable, *argv], env=ENV, cwd=REPO, capture_output=True, timeout=600).returncode == 0
        assert rows(cut) == full, stop  # no duplicate, none missing
