"""The long training commands stopped mid-run through the CLI, by SIGTERM (a scheduler: exit 130) or
SIGKILL, then resumed: the same weights, to the bit, as an uninterrupted run; a corrupt checkpoint to
resume from is refused naming the file."""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
from safetensors.torch import load_file

from tests.faults.cli import cli, lines, start, wait_until

# SIGKILL resumes from the last saved epoch, SIGTERM from where the run stopped; the former is also
# tested for train through the library (tests/train), so its CLI runs are among the slow tests.
STOPS = [("SIGTERM", 130), pytest.param("SIGKILL", -signal.SIGKILL, marks=pytest.mark.slow)]


def _same_weights(a: Path, b: Path) -> None:
    x, y = load_file(str(a)), load_file(str(b))
    assert x.keys() == y.keys()
    for k in x:
        assert x[k].equal(y[k]), k


def _stop(proc, name: str, code: int) -> None:
    os.killpg(proc.pid, getattr(signal, name))
    assert proc.wait(timeout=120) == code, proc.stderr.read()[-2000:]
    if name == "SIGTERM":
        err = proc.stderr.read()
        assert "interrupted" in err and "Traceback" not in err, err[-2000:]


@pytest.fixture(scope="module")
def train_reference(part_models, tmp_path_factory) -> tuple[list[str], Path]:
    """``patchvote train`` of the part for 12 epochs (the fast network, 6 views), uninterrupted."""
    out = tmp_path_factory.mktemp("train_ref")
    argv = ["train", "--models", str(part_models), "--obj-id", "1", "--views", "6", "--epochs", "12", "--quiet"]
    done = cli(*argv, "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    return argv, out / "obj_000001"


@pytest.mark.parametrize("stop, code", STOPS)
def test_train_stopped_then_resumed_equals_uninterrupted(train_reference, tmp_path, stop, code):
    argv, ref = train_reference
    log = tmp_path / "obj_000001" / "metrics.jsonl"
    proc = start(*argv, "--out", str(tmp_path))
    wait_until(proc, lambda: lines(log) >= 3)
    _stop(proc, stop, code)
    assert 3 <= lines(log) < 12, "the run was not stopped mid-way"
    again = cli(*argv, "--out", str(tmp_path), "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    _same_weights(ref / "weights.safetensors", tmp_path / "obj_000001" / "weights.safetensors")
    assert [json.loads(x)["epoch"] for x in log.read_text().splitlines()] == list(range(12))  # each epoch logged once


@pytest.fixture(scope="module")
def segment_data(tmp_path_factory) -> Path:
    from tests.segment.conftest import write_dataset

    return write_dataset(tmp_path_factory.mktemp("seg") / "tiny", images=4)


@pytest.fixture(scope="module")
def segment_reference(segment_data, tmp_path_factory) -> tuple[list[str], Path]:
    """``patchvote segment train``: a MobileNet Mask R-CNN from scratch, 3 epochs of 4 one-image steps
    at 120 px, uninterrupted."""
    out = tmp_path_factory.mktemp("seg_ref") / "ck"
    argv = ["segment", "train", "--dataset", str(segment_data), "--backbone", "mobilenet", "--epochs", "3",
            "--batch", "1", "--min-size", "120", "--max-size", "160"]
    done = cli(*argv, "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    return argv, out


def _step(folder: Path) -> int:
    try:
        return json.loads((folder / "config.json").read_text())["train"]["step"]
    except (OSError, ValueError, KeyError):
        return -1


@pytest.mark.parametrize("stop, code", STOPS)
def test_segment_train_stopped_then_resumed_equals_uninterrupted(segment_reference, tmp_path, stop, code):
    argv, ref = segment_reference
    out = tmp_path / "ck"
    proc = start(*argv, "--out", str(out))
    wait_until(proc, lambda: _step(out) >= 4)  # the first epoch saved
    _stop(proc, stop, code)
    assert 4 <= _step(out) < 12, "the run was not stopped mid-way"
    again = cli(*argv, "--out", str(out), "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    assert _step(out) == 12
    for name in ("weights.safetensors", "optimizer.safetensors"):
        _same_weights(ref / name, out / name)


@pytest.mark.parametrize("file, damage, says", [
    ("weights.safetensors", lambda b: b"\0garbage" * 20, "weights.safetensors: not a readable safetensors file"),
    ("weights.safetensors", lambda b: b[: len(b) // 2], "weights.safetensors: not a readable safetensors file"),
    ("optimizer.safetensors", lambda b: b[: len(b) // 2], "optimizer.safetensors: not a readable safetensors file"),
    ("config.json", lambda b: b[:40], "config.json: not valid JSON"),
], ids=["garbage weights", "truncated weights", "truncated optimiser state", "truncated config"])
def test_segment_train_resume_from_a_corrupt_checkpoint(segment_reference, tmp_path, file, damage, says):
    argv, ref = segment_reference
    out = tmp_path / "ck"
    out.mkdir()
    for f in ref.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    (out / file).write_bytes(damage((out / file).read_bytes()))
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    res = cli(*argv, "--out", str(out), "--resume")
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before  # left as it was
