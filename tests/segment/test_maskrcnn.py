import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from patchvote.bop.dataset import BopDataset
from patchvote.cli import main
from patchvote.errors import CheckpointError, ConfigError
from patchvote.segment.coco import mask_bbox, read_segmentations, rle_decode
from patchvote.segment.maskrcnn import (LIGHT_BOX_FEATURES, MaskRCNNConfig, Segmenter, TrainState, build_model,
                                        fuse_detections, load_segmenter, load_weights_file, predict, save_segmenter)
from patchvote.segment.training import TrainOptions, augment, frame_targets, train_segmenter

SMALL = dict(min_size=120, max_size=160)


def test_targets_come_from_visible_masks(tiny_dataset):
    frame = next(BopDataset(tiny_dataset).frames())
    t = frame_targets(frame, {1: 1, 2: 2, 3: 3})
    kept = [i for i in frame.instances if i.info.visib_fract >= 0.1 and i.mask_visib.sum() >= 32]
    assert len(t["labels"]) == len(kept) > 0
    for box, label, m, inst in zip(t["boxes"], t["labels"], t["masks"], kept):
        assert label == inst.obj_id
        np.testing.assert_array_equal(m.numpy().astype(bool), inst.mask_visib)
        x, y, w, h = mask_bbox(inst.mask_visib)
        assert box.tolist() == [x, y, x + w, y + h]
    assert len(frame_targets(frame, {1: 1}, min_visib=1.01)["labels"]) == 0


def test_flip_moves_boxes_with_masks(tiny_dataset):
    frame = next(BopDataset(tiny_dataset).frames())
    t = frame_targets(frame, {1: 1, 2: 2, 3: 3})
    image = torch.rand(3, *frame.rgb.shape[:2])
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):  # some draws flip, some do not
        im2, t2 = augment(image, t, gen, jitter=0.3, flip=True)
        assert im2.shape == image.shape and 0 <= im2.min() and im2.max() <= 1
        for box, m in zip(t2["boxes"], t2["masks"]):
            x, y, w, h = mask_bbox(m.numpy().astype(bool))
            assert box.tolist() == [x, y, x + w, y + h]


def test_camera_effects(tiny_dataset):
    frame = next(BopDataset(tiny_dataset).frames())
    t = frame_targets(frame, {1: 1, 2: 2, 3: 3})
    image = torch.from_numpy(frame.rgb).permute(2, 0, 1).float() / 255
    draws = [augment(image, t, torch.Generator().manual_seed(s), jitter=0.0, flip=False, effects=True) for s in (0, 0, 1)]
    (a, ta), (b, _), (c, _) = draws
    torch.testing.assert_close(a, b)  # the generator's draws, nothing else
    assert a.shape == image.shape and 0 <= a.min() and a.max() <= 1 and not torch.equal(a, c)
    assert (a - image).abs().mean() > 0.01  # a visible change of the image...
    assert ta is t  # ... and none of the targets
    # Without effects (and without jitter and flip) the image is left as it is.
    torch.testing.assert_close(augment(image, t, torch.Generator(), jitter=0.0, flip=False)[0], image)


def test_checkpoint_round_trip(tiny_checkpoint, tiny_dataset):
    model, config, state, _ = load_segmenter(tiny_checkpoint)
    assert config.backbone == "efficientnet_lite0" and config.obj_ids == (1, 2, 3) and config.min_size == 120
    assert (state.epoch, state.step) == (1, 2)
    saved = load_file(str(tiny_checkpoint / "weights.safetensors"))
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, saved[k])
    frame = next(BopDataset(tiny_dataset).frames())
    model2, _, _, _ = load_segmenter(tiny_checkpoint)
    a, b = predict(model, config, frame.rgb, score_threshold=0.0), predict(model2, config, frame.rgb, score_threshold=0.0)
    assert [(o, s) for o, s, _ in a] == [(o, s) for o, s, _ in b]


def test_resume_continues_from_the_checkpoint(tiny_checkpoint, tiny_dataset, tmp_path):
    folder = tmp_path / "ck"
    folder.mkdir()
    for f in tiny_checkpoint.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    before = load_file(str(folder / "weights.safetensors"))
    with pytest.raises(ConfigError, match="--resume"):
        train_segmenter(BopDataset(tiny_dataset), folder, MaskRCNNConfig("mobilenet", (1, 2, 3), **SMALL), TrainOptions(epochs=2))
    # a time limit stops mid-epoch with a checkpoint; resuming goes on with the images not yet seen
    state = train_segmenter(BopDataset(tiny_dataset), folder, None, TrainOptions(epochs=2, batch=2, time_limit_s=0), resume=True,
                  progress=False)
    assert (state.epoch, state.epoch_images, state.step) == (1, 2, 3)
    assert load_segmenter(folder)[2] == state
    # past 3/4 of its time limit the rate is divided by 10 even before an epoch of lr_steps
    assert load_segmenter(folder, with_optimizer=True)[3]["param_groups"][0]["lr"] == pytest.approx(6e-4 * 0.1 * 3 / 100)
    state = train_segmenter(BopDataset(tiny_dataset), folder, None, TrainOptions(epochs=2, batch=2, lr_steps=(1,)), resume=True,
                  progress=False)
    assert (state.epoch, state.epoch_images, state.step) == (2, 0, 4)
    _, _, _, opt = load_segmenter(folder, with_optimizer=True)
    assert int(opt["state"][0]["step"]) == 4  # AdamW's step count went on from 2
    # the rate of the last step: divided by 10 in epoch 2, still in its warm-up (step 4 of 100)
    assert opt["param_groups"][0]["lr"] == pytest.approx(6e-4 * 0.1 * 4 / 100)
    with pytest.raises(ConfigError, match="lr_steps"):
        TrainOptions(epochs=2, lr_steps=(2,))
    after = load_file(str(folder / "weights.safetensors"))
    assert any(not torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train_segmenter(BopDataset(tiny_dataset), tmp_path / "none", None, TrainOptions(), resume=True)


def test_the_checkpoint_predicts_with_the_weights_average(tiny_dataset, tmp_path):
    config = MaskRCNNConfig("mobilenet", (1, 2, 3), **SMALL)
    torch.manual_seed(0)
    start = build_model(config).state_dict()
    # one step (the time limit stops after it): the average is 0.1 of the start and 0.9 of the step's
    # weights, the decay 0.5 ramped up to (1 + 0) / (10 + 0)
    opts = TrainOptions(epochs=2, batch=2, average=0.5, time_limit_s=0)
    state = train_segmenter(BopDataset(tiny_dataset), tmp_path / "one", config, opts, progress=False)
    assert state.step == 1 and state.average == 0.5
    own = load_file(str(tmp_path / "one" / "training.safetensors"))
    averaged = load_file(str(tmp_path / "one" / "weights.safetensors"))
    moved = [k for k in own if own[k].is_floating_point() and not torch.equal(own[k], start[k])]
    assert moved
    for k in moved:
        torch.testing.assert_close(averaged[k], 0.1 * start[k] + 0.9 * own[k])
    torch.testing.assert_close(load_segmenter(tmp_path / "one")[0].state_dict(), averaged)
    # stopped after an epoch and resumed, it ends where an uninterrupted run does, average and own weights alike
    opts = replace(opts, time_limit_s=None)
    train_segmenter(BopDataset(tiny_dataset), tmp_path / "ck", config, replace(opts, epochs=1), progress=False)
    resumed = train_segmenter(BopDataset(tiny_dataset), tmp_path / "ck", None, opts, resume=True, progress=False)
    whole = train_segmenter(BopDataset(tiny_dataset), tmp_path / "whole", config, opts, progress=False)
    assert resumed == whole and whole.step == 4
    for name in ("weights.safetensors", "training.safetensors"):
        torch.testing.assert_close(load_file(str(tmp_path / "ck" / name)), load_file(str(tmp_path / "whole" / name)),
                                   rtol=0, atol=0)
    (tmp_path / "ck" / "training.safetensors").unlink()
    with pytest.raises(CheckpointError, match="training.safetensors: the network's own weights not found"):
        train_segmenter(BopDataset(tiny_dataset), tmp_path / "ck", None, replace(opts, epochs=3), resume=True)
    with pytest.raises(ConfigError, match="average"):
        TrainOptions(average=1.0)


def _box_mask(x0, y0, x1, y1):
    m = np.zeros((40, 60), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_an_ensembles_detections_are_fused():
    a = [(1, 0.9, _box_mask(0, 0, 10, 10)), (2, 0.8, _box_mask(20, 20, 30, 30)), (1, 0.3, _box_mask(40, 0, 50, 10))]
    b = [(1, 0.7, _box_mask(1, 0, 11, 10)),  # IoU 9/11 with a's first: the same detection
         (2, 0.6, _box_mask(25, 20, 35, 30)),  # IoU 1/3 with a's object 2: another one
         (1, 0.5, _box_mask(40, 0, 50, 10)), (1, 0.4, _box_mask(40, 0, 50, 10))]  # one member pairs once
    fused = fuse_detections([a, b])
    assert [(o, round(s, 6)) for o, s, _ in fused] == [(1, 0.8), (2, 0.4), (1, 0.4), (2, 0.3), (1, 0.2)]
    assert fused[0][2] is a[0][2]  # the best-scored member's mask
    assert fuse_detections([a, []]) == [(o, s / 2, m) for o, s, m in a] and fuse_detections([[], []]) == []


def test_an_ensemble_of_one_network_twice_is_that_network(tiny_checkpoint, tiny_dataset, tmp_path, capsys):
    frame = next(BopDataset(tiny_dataset).frames())
    one, twice = Segmenter.load(tiny_checkpoint), Segmenter.load([tiny_checkpoint, tiny_checkpoint])
    expected = one.detect(frame.rgb, score_threshold=0.0)
    got = twice.detect(frame.rgb, score_threshold=0.0)
    assert expected and [(o, s) for o, s, _ in got] == [(o, s) for o, s, _ in expected]
    assert all(np.array_equal(m, n) for (_, _, m), (_, _, n) in zip(got, expected))
    assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint),
                 str(tiny_checkpoint), "--out", str(tmp_path / "dets.json"), "--score-threshold", "0"]) == 0
    assert len(read_segmentations(tmp_path / "dets.json")) > 0
    other = tmp_path / "other"
    config = MaskRCNNConfig("mobilenet", (1, 2), **SMALL)
    other.mkdir()
    save_segmenter(other, build_model(config), config, TrainState())
    with pytest.raises(CheckpointError, match="trained for objects \\[1, 2\\].*must agree"):
        Segmenter.load([tiny_checkpoint, other])
    assert main(["estimate", "--dataset", str(tiny_dataset), "--checkpoints", str(tmp_path), "--method", "ppf",
                 "--out", str(tmp_path / "ppf_tiny-test.csv"), "--masks", f"maskrcnn:{tiny_checkpoint},{other}"]) == 2
    assert "must agree" in capsys.readouterr().err


def test_a_flipping_segmenter_sees_the_mirrored_image_mirrored(tiny_checkpoint, tiny_dataset, tmp_path):
    """With flip (the default), a network's detections in the image and in its mirror image are fused:
    the mirror image gets the same detections, mirrored; without it, a network's are not
    mirror-symmetric. (Without the appearance check, whose ImageNet features are not.)"""
    rgb = next(BopDataset(tiny_dataset).frames()).rgb
    mirror = np.ascontiguousarray(rgb[:, ::-1])
    flipping = Segmenter.load(tiny_checkpoint, appearance=False)
    seen, mirrored = flipping.detect(rgb, score_threshold=0.0), flipping.detect(mirror, score_threshold=0.0)
    assert seen and [(o, round(s, 5)) for o, s, _ in seen] == [(o, round(s, 5)) for o, s, _ in mirrored]
    assert all(np.array_equal(m[:, ::-1], n) for (_, _, m), (_, _, n) in zip(seen, mirrored))
    plain = Segmenter.load(tiny_checkpoint, flip=False, appearance=False)
    assert [s for _, s, _ in plain.detect(rgb, score_threshold=0.0)] != [s for _, s, _ in plain.detect(mirror, score_threshold=0.0)]
    for flag, segmenter in ((["--no-appearance"], flipping), (["--no-flip", "--no-appearance"], plain)):  # segment predict
        assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint), "--out",
                     str(tmp_path / "dets.json"), "--score-threshold", "0", "--scenes", "0", *flag]) == 0
        first = [d for d in read_segmentations(tmp_path / "dets.json") if d.image_id == 0]
        assert [round(d.score, 6) for d in first] == [round(s, 6) for _, s, _ in segmenter.detect(rgb, score_threshold=0.0)]


def test_half_written_checkpoint_is_detected(tiny_checkpoint, tmp_path):
    folder = tmp_path / "ck"
    folder.mkdir()
    for f in tiny_checkpoint.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    cfg = json.loads((folder / "config.json").read_text())
    cfg["train"]["step"] = 99
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="interrupted"):
        load_segmenter(folder)
    cfg["format_version"] = 0
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="format_version"):
        load_segmenter(folder)
    with pytest.raises(CheckpointError, match="no config.json"):
        load_segmenter(tmp_path)


def test_fine_tuning_reinitialises_the_class_heads_only(tmp_path):
    torch.manual_seed(0)
    src = build_model(MaskRCNNConfig("mobilenet", (1, 2, 3), **SMALL))
    path = tmp_path / "coco.pth"
    torch.save(src.state_dict(), path)
    torch.manual_seed(1)
    dst = build_model(MaskRCNNConfig("mobilenet", (4, 5, 6, 7, 8), **SMALL))
    reinit = load_weights_file(dst, path)
    assert sorted(reinit) == ["roi_heads.box_predictor.bbox_pred.bias", "roi_heads.box_predictor.bbox_pred.weight",
                              "roi_heads.box_predictor.cls_score.bias", "roi_heads.box_predictor.cls_score.weight",
                              "roi_heads.mask_predictor.mask_fcn_logits.bias", "roi_heads.mask_predictor.mask_fcn_logits.weight"]
    s, d = src.state_dict(), dst.state_dict()
    torch.testing.assert_close(d["backbone.body.0.0.weight"], s["backbone.body.0.0.weight"])
    assert d["roi_heads.box_predictor.cls_score.weight"].shape == (6, LIGHT_BOX_FEATURES)
    st = tmp_path / "w.safetensors"  # the same through safetensors
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(st))
    assert sorted(load_weights_file(dst, st)) == sorted(reinit)


def test_wrong_architecture_weights_are_refused(tmp_path):
    resnet = build_model(MaskRCNNConfig("resnet50", (1, 2), **SMALL))
    path = tmp_path / "resnet.pth"
    torch.save(resnet.state_dict(), path)
    light = build_model(MaskRCNNConfig("mobilenet", (1, 2), **SMALL))
    with pytest.raises(CheckpointError, match=r"not a state dict of this Mask R-CNN.*backbone\.body\.") as e:
        load_weights_file(light, path)
    assert "missing keys" in str(e.value) and "unexpected keys" in str(e.value)
    pickled = tmp_path / "pickle.pth"
    torch.save({"model": {"x": object()}}, pickled)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_weights_file(light, pickled)
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_weights_file(light, tmp_path / "junk.safetensors")
    with pytest.raises(CheckpointError, match="not found"):
        load_weights_file(light, tmp_path / "none.pth")


def test_cli_predict_writes_bop_segmentations(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "segm.json"
    assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint),
                 "--out", str(out), "--score-threshold", "0"]) == 0
    data = json.loads(out.read_text())
    assert len(data) > 0
    for d in data:
        assert set(d) == {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"}
        assert d["scene_id"] == 0 and d["category_id"] in (1, 2, 3) and 0 <= d["score"] <= 1 and d["time"] > 0
        m = rle_decode(d["segmentation"])
        assert m.shape == (120, 160) and d["bbox"] == mask_bbox(m)
    assert len(read_segmentations(out)) == len(data)
    # nothing scores 1: no detections at all is an empty, valid results file
    assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tiny_checkpoint),
                 "--out", str(out), "--score-threshold", "1"]) == 0
    assert json.loads(out.read_text()) == []
    assert main(["segment", "predict", "--dataset", str(tiny_dataset), "--checkpoint", str(tmp_path),
                 "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_coco_weights_come_from_torchvisions_cache(tmp_path, monkeypatch):
    import torchvision
    from torch import hub
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    from patchvote.segment.maskrcnn import initialise

    config = MaskRCNNConfig("resnet50", (1, 2), frozen_bn=True, trainable_layers=3, **SMALL)
    model = build_model(config)
    monkeypatch.setattr(hub, "_hub_dir", str(tmp_path / "hub"))
    monkeypatch.setenv("https_proxy", "http://127.0.0.1:9")  # nothing listens there: as offline as these machines
    monkeypatch.setenv("HTTPS_PROXY", "http://127.0.0.1:9")
    cached = tmp_path / "hub" / "checkpoints" / MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url.rsplit("/", 1)[-1]
    with pytest.raises(CheckpointError, match=r"--weights coco: .*cannot be downloaded.*offline, place the file .* at .*"
                                              + cached.name):
        initialise(model, config, "coco")
    assert not cached.exists()  # no partial file left in the cache
    # a file in torchvision's own format (its COCO model has 91 classes) placed in the cache is used
    torch.save(torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None).state_dict(), cached)
    said = initialise(model, config, "coco")
    assert str(cached) in said and "roi_heads.box_predictor.cls_score.weight" in said
    torch.testing.assert_close(model.state_dict()["backbone.fpn.layer_blocks.0.0.weight"],
                               torch.load(cached, weights_only=True)["backbone.fpn.layer_blocks.0.0.weight"])
    with pytest.raises(ConfigError, match="fits the resnet50 backbone, not efficientnet_lite0"):
        light = MaskRCNNConfig("efficientnet_lite0", (1, 2), **SMALL)
        initialise(build_model(light), light, "coco")


def test_cli_train_refuses_bad_budget_and_weights(tiny_dataset, tmp_path, capsys):
    base = ["segment", "train", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "ck"), "--min-size", "120"]
    assert main(base + ["--minutes", "0"]) == 2
    assert "--minutes: expected a positive number, got 0" in capsys.readouterr().err
    assert main(base + ["--backbone", "mobilenet", "--weights", "imagenet"]) == 2
    assert "fits the efficientnet_lite0 or efficientnet_lite2 backbone, not mobilenet" in capsys.readouterr().err
    assert main(base + ["--backbone", "mobilenet", "--inputs", "rgbd"]) == 2
    assert "needs an efficientnet_lite backbone" in capsys.readouterr().err
    assert not (tmp_path / "ck").exists()  # nothing written
