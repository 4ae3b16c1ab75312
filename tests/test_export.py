"""ONNX export: ONNX Runtime reproduces PyTorch for several input sizes (dynamic axes), on random and on
real patch inputs; the file records how to decode its output; bad checkpoints are refused."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from patchvote import cli
from patchvote.errors import CheckpointError
from patchvote.export import INPUTS, OPSET, OUTPUT, example_inputs, export_onnx, run_onnx
from patchvote.geometry.mesh import load_mesh, sample_surface
from patchvote.patches import cut_patches
from patchvote.train.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def exported(tiny_checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "obj1.onnx"
    return export_onnx(tiny_checkpoints / "obj_000001", out, patches=20), tiny_checkpoints / "obj_000001"


def test_onnx_runtime_matches_torch_for_two_sizes(exported):
    report, folder = exported
    assert report.path.is_file() and report.max_abs_diff < 1e-4
    net, cfg, _ = load_checkpoint(folder)
    g = torch.Generator().manual_seed(7)
    for P, B in ((7, 3), (61, 61)):  # neither is the tracing size (20, 20)
        x = example_inputs(P, B, cfg.patch.points, cfg.patch.neighbours, g)
        with torch.no_grad():
            ref = net(*x).numpy()
        got = run_onnx(report.path, x)
        assert got.shape == (B, 9)
        assert np.abs(got - ref).max() < 1e-4
        assert np.abs(ref).max() > 1e-3  # a real output, not zeros


def test_onnx_on_real_patches_gives_the_same_votes(exported):
    report, folder = exported
    net, cfg, info = load_checkpoint(folder)
    cloud, _ = sample_surface(load_mesh(folder / "model.ply"), 3000, np.random.default_rng(0))
    p = cut_patches(cloud, info.diameter, cfg.patch, np.random.default_rng(1))
    x = (torch.from_numpy(p.inputs), torch.arange(len(p)), torch.from_numpy(p.neighbours), torch.from_numpy(p.omega),
         torch.from_numpy(p.geometry))
    with torch.no_grad():
        ref = net(*x)
    got = torch.from_numpy(run_onnx(report.path, x))
    (R_ref, t_ref, c_ref), (R_got, t_got, c_got) = net.decode(ref), net.decode(got)
    assert torch.allclose(R_got, R_ref, atol=1e-4) and torch.allclose(t_got, t_ref, atol=1e-4)
    assert torch.allclose(c_got, c_ref, atol=1e-4)


def test_onnx_file_declares_names_dynamic_axes_and_decoding(exported):
    report, _ = exported
    model = onnx.load(str(report.path))
    assert [i.name for i in model.graph.input] == list(INPUTS)
    assert [o.name for o in model.graph.output] == [OUTPUT]
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= OPSET
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input}
    assert dims["points"][0] == "P" and dims["points"][1:] == [32, 3]
    assert dims["centres"] == ["B"] and dims["neighbours"] == ["B", 4] and dims["geometry"] == ["B", 4, 9]
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["rotation"] == "rot6d" and meta["obj_id"] == "1" and float(meta["radius"]) == 0.3


def test_bad_checkpoints_are_refused_and_nothing_is_written(tiny_checkpoints, tmp_path):
    out = tmp_path / "x.onnx"
    with pytest.raises(CheckpointError, match="not found"):
        export_onnx(tmp_path / "obj_000009", out)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((tiny_checkpoints / "obj_000001" / "config.json").read_text())
    (bad / "weights.safetensors").write_bytes(b"\x00not safetensors" * 8)
    with pytest.raises(CheckpointError, match="unreadable weights"):
        export_onnx(bad, out)
    assert list(tmp_path.glob("*.onnx")) == [] and list(tmp_path.glob(".x.onnx*")) == []


def test_cli_prints_the_difference(tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert cli.main(["export-onnx", "--checkpoint", str(tiny_checkpoints / "obj_000001"), "--out", str(out),
                     "--patches", "16"]) == 0
    assert "max abs diff" in capsys.readouterr().out and out.is_file()
    assert cli.main(["export-onnx", "--checkpoint", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "checkpoint file not found" in capsys.readouterr().err


@pytest.mark.parametrize("net", [{"fusion": "concat", "rotation": "axis-angle"}, {"fusion": "none", "geometry": False}])
def test_other_architectures_export(net, tmp_path):
    from patchvote.model.net import PatchVoteNet
    from patchvote.train.checkpoint import CheckpointInfo, save_checkpoint
    from tests.tiny import tiny

    cfg = tiny(net=net)
    torch.manual_seed(0)
    save_checkpoint(tmp_path, PatchVoteNet(cfg.net, cfg.patch.neighbours), cfg, CheckpointInfo(3, 80.0, "0" * 64, [], 0))
    report = export_onnx(tmp_path, tmp_path / "m.onnx", patches=12)
    assert report.max_abs_diff < 1e-4 and report.metadata["rotation"] == cfg.net.rotation
    x = example_inputs(30, 9, cfg.patch.points, cfg.patch.neighbours, torch.Generator().manual_seed(1))
    assert run_onnx(report.path, x).shape == (9, 6 if cfg.net.rotation == "axis-angle" else 9)
    names = [i.name for i in onnx.load(str(report.path)).graph.input]
    assert names == [n for n in INPUTS if n in names] and names[:2] == ["points", "centres"]
