"""Slow: real LM models trained with ``patchvote train`` (fast preset), poses estimated with
``patchvote estimate`` on noisy synthetic LM-O-style frames, evaluated with ``patchvote evaluate``."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from patchvote.synth.scenes import SynthConfig, generate_dataset

pytestmark = pytest.mark.slow


def _cli(*args):
    res = subprocess.run([sys.executable, "-m", "patchvote", *map(str, args)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


# The cat, and the eggbox (symmetric). Thresholds below what was measured: obj 6 67 % of 94 LM-O-style
# targets in the benchmark (docs/ABLATIONS.md) and 50 % (11 of 22) here; a broken stage gives ~0 %.
@pytest.mark.parametrize("obj_id, min_accuracy", [(6, 0.4), (10, 0.75)])
def test_trained_lm_model_finds_its_object(lmo_dir, tmp_path, obj_id, min_accuracy):
    _cli("train", "--models", lmo_dir / "models", "--obj-id", obj_id, "--out", tmp_path / "ckpts", "--quiet")
    data = generate_dataset(lmo_dir / "models", tmp_path / "lmo", SynthConfig(
        scenes=6, images=4, layout="lmo-gt", layout_file=str(lmo_dir / "test" / "000002" / "scene_gt.json"),
        camera=str(lmo_dir / "camera.json"), distractors=3, seed=5))
    csv = tmp_path / "3dpvnet_lmo-test.csv"
    _cli("estimate", "--dataset", data, "--checkpoints", tmp_path / "ckpts", "--objects", obj_id, "--out", csv, "--quiet")
    _cli("evaluate", "--dataset", data, "--results", csv, "--metrics", "add")
    result = json.loads((tmp_path / "3dpvnet_lmo-test_eval.json").read_text())
    acc = result["objects"][str(obj_id)]["add"]["accuracy"]
    assert acc >= min_accuracy, result["objects"][str(obj_id)]["add"]
