"""The output's disk: full while a run writes (a small tmpfs), then resumed once space is freed; read-only.
Mounting needs root (CAP_SYS_ADMIN); elsewhere these tests skip."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from patchvote.runner import read_timings
from tests.faults.cli import CSV, cli, estimate_args, lines, rows, start, wait_until


def _mount(folder: Path, options: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (root needed): {done.stderr.strip()}")


@pytest.fixture
def disk(tmp_path):
    """A 1 MiB tmpfs at tmp_path/disk, unmounted after the test."""
    folder = tmp_path / "disk"
    _mount(folder, "size=1m")
    yield folder
    subprocess.run(["umount", "-l", str(folder)], check=True)


def _fill(folder: Path) -> Path:
    """A file taking every free byte of ``folder``'s disk."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError:
            pass
    return filler


def test_disk_full_mid_run_then_resumed(data24, tiny_checkpoints, disk, tmp_path):
    full = tmp_path / "full" / CSV
    assert cli(*estimate_args(data24, tiny_checkpoints, full)).returncode == 0
    out = disk / CSV
    done = out.with_name(CSV + ".done")
    proc = start(*estimate_args(data24, tiny_checkpoints, out))
    try:
        wait_until(proc, lambda: lines(done) >= 2)
        filler = _fill(disk)  # each file may still fill its last page (4 KiB): the run fails when one needs another
        assert proc.wait(timeout=600) == 2
    finally:
        proc.kill()
    err = proc.stderr.read()
    assert f"patchvote estimate: error: {out}: No space left on device" in err and "Traceback" not in err, err
    assert 2 <= lines(done) < 24, "the disk did not fill mid-run"
    filler.unlink()
    again = cli(*estimate_args(data24, tiny_checkpoints, out))
    assert again.returncode == 0, again.stderr[-2000:]
    assert rows(out) == rows(full) and lines(done) == 24  # every image once, as the uninterrupted run
    assert set(read_timings(out)) == set(read_timings(full))  # the timings file whole again


@pytest.mark.parametrize("command", ["estimate", "train", "segment train", "bench"])
def test_read_only_output_folder(command, data, tiny_checkpoints, part_models, tmp_path):
    folder = tmp_path / "ro"
    _mount(folder, "size=1m")
    try:
        subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)
        out = folder / (CSV if command == "estimate" else "out")
        argv = {"estimate": estimate_args(data, tiny_checkpoints, out),
                "train": ["train", "--models", str(part_models), "--obj-id", "1", "--out", str(out), "--quiet"],
                "segment train": ["segment", "train", "--dataset", str(data), "--out", str(out)],
                "bench": ["bench", "--models", str(part_models), "--out", str(out), "--tiny"]}[command]
        res = cli(*argv)
        assert res.returncode == 2, res.stderr[-2000:]
        assert f"error: {out}.lock: Read-only file system" in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert list(folder.iterdir()) == []
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=True)
