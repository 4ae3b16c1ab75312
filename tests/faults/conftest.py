"""The datasets the fault tests break: 8 (and 24) noisy frames of the test part, and the rows of an
uninterrupted run on the 8 (the tiny network of tests/conftest.py)."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from patchvote.runner import MethodSpec, estimate_dataset
from tests.faults.cli import CSV, rows


@pytest.fixture(scope="session")
def data(part_models, tmp_path_factory) -> Path:
    """8 noisy frames of the test part (one instance each), the dataset every test copies."""
    from patchvote.synth.scenes import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("bad") / "part"
    return generate_dataset(part_models, out, SynthConfig(scenes=1, images=8, instances=1, distractors=1,
                                                          distance_mm=(500.0, 700.0), seed=5))


@pytest.fixture(scope="session")
def data24(part_models, tmp_path_factory) -> Path:
    """24 frames in two scenes, for runs to be interrupted mid-way."""
    from patchvote.synth.scenes import SynthConfig, generate_dataset

    return generate_dataset(part_models, tmp_path_factory.mktemp("long") / "part",
                            SynthConfig(scenes=2, images=12, instances=1, distractors=1, distance_mm=(500.0, 700.0), seed=8))


@pytest.fixture(scope="session")
def reference(data, tiny_checkpoints, tmp_path_factory) -> list:
    """The rows of an uninterrupted run on the intact dataset."""
    out = tmp_path_factory.mktemp("ref") / CSV
    s = estimate_dataset(data, MethodSpec("3dpvnet", str(tiny_checkpoints)), "gt", out, progress=False)
    assert s.images == 8 and not s.failed
    return rows(out)


@pytest.fixture
def copy_of(data, tmp_path):
    def make(name: str = "part") -> Path:
        return Path(shutil.copytree(data, tmp_path / name))
    return make
