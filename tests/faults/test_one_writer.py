"""One writer per output: a second run of a command on the output of a running one is refused at once,
naming the running one; the lock of a killed run is taken over; nothing is written twice. With real
processes through the CLI: the first run is frozen (SIGSTOP) while it holds its lock, so that the
second always meets it."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
from pathlib import Path

import pytest

from patchvote.errors import OutputLocked
from patchvote.lock import lock_path, output_lock
from tests.faults.cli import CSV, cli, estimate_args, lines, rows, start, wait_until


def _holds(proc, out: Path):
    """Whether ``proc`` holds the lock of ``out`` (its record names it)."""
    def ready() -> bool:
        try:
            return json.loads(lock_path(out).read_text())["pid"] == proc.pid
        except (OSError, ValueError, KeyError):
            return False
    return ready


def _refused(second, first_pid: int, out: Path) -> None:
    assert second.returncode == 2, second.stderr[-2000:]
    assert f"{out}: another run is writing it (pid {first_pid}, started 20" in second.stderr, second.stderr
    assert re.search(r"started \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC: patchvote ", second.stderr), second.stderr
    assert "Traceback" not in second.stderr


def test_lock_records_its_holder_and_refuses_a_second(tmp_path):
    out = tmp_path / "results" / CSV
    with output_lock(out, "patchvote estimate --out x") as path:
        assert path == tmp_path / "results" / (CSV + ".lock")
        held = json.loads(path.read_text())
        assert held["pid"] == os.getpid() and held["host"] == socket.gethostname()
        assert held["command"] == "patchvote estimate --out x"
        with pytest.raises(OutputLocked, match=rf"another run is writing it \(pid {os.getpid()}, started .* UTC: "
                                               r"patchvote estimate --out x\)"):
            with output_lock(out):
                pass
    assert not path.exists()  # released: removed
    with output_lock(out):  # and free again
        pass


def test_second_estimate_is_refused_and_nothing_is_written_twice(copy_of, tiny_checkpoints, reference, tmp_path):
    ds, out = copy_of(), tmp_path / CSV
    done = out.with_name(CSV + ".done")
    first = start(*estimate_args(ds, tiny_checkpoints, out))
    try:
        wait_until(first, lambda: lines(done) >= 2)
        os.kill(first.pid, signal.SIGSTOP)
        before = out.read_bytes(), done.read_bytes()
        second = cli(*estimate_args(ds, tiny_checkpoints, out))
        _refused(second, first.pid, out)
        assert (out.read_bytes(), done.read_bytes()) == before  # the refused run wrote nothing
        os.kill(first.pid, signal.SIGCONT)
        assert first.wait(timeout=600) == 0, first.stderr.read()[-2000:]
    finally:
        first.kill()
    assert rows(out) == reference and lines(done) == 8  # every image once
    assert not lock_path(out).exists()


def test_lock_of_a_killed_run_is_taken_over(copy_of, tiny_checkpoints, reference, tmp_path):
    ds, out = copy_of(), tmp_path / CSV
    first = start(*estimate_args(ds, tiny_checkpoints, out))
    wait_until(first, lambda: lines(out.with_name(CSV + ".done")) >= 2)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    assert json.loads(lock_path(out).read_text())["pid"] == first.pid  # left behind, released by the kernel
    again = cli(*estimate_args(ds, tiny_checkpoints, out))
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"taking over the lock of a run that ended without releasing it (pid {first.pid}, started" in again.stderr
    assert rows(out) == reference and not lock_path(out).exists()


@pytest.fixture(scope="module")
def segment_dataset(tmp_path_factory) -> Path:
    from tests.segment.conftest import write_dataset

    return write_dataset(tmp_path_factory.mktemp("seg") / "tiny", images=2)


@pytest.mark.parametrize("command", ["train", "segment train", "bench"])
def test_second_run_of_each_long_command_is_refused(command, part_models, segment_dataset, tmp_path):
    out = tmp_path / "out"
    argv = {"train": ["train", "--models", str(part_models), "--obj-id", "1", "--out", str(out), "--views", "6",
                      "--epochs", "500", "--quiet"],
            "segment train": ["segment", "train", "--dataset", str(segment_dataset), "--out", str(out), "--epochs", "50",
                              "--backbone", "mobilenet", "--min-size", "120", "--max-size", "160"],
            "bench": ["bench", "--models", str(part_models), "--out", str(out), "--tiny", "--frames", "2",
                      "--methods", "3dpvnet"]}[command]
    first = start(*argv)
    try:
        wait_until(first, _holds(first, out))
        os.kill(first.pid, signal.SIGSTOP)
        listing = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
        resumed = [*argv, "--resume"] if command != "bench" else argv  # a retried job, resuming
        _refused(cli(*resumed), first.pid, out)
        assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == listing  # nothing written
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
