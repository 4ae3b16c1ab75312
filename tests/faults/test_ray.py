"""A Ray worker killed mid-run (``estimate --ray-address local``): Ray restarts it and its image is
estimated again; every row once."""
from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from tests.faults.cli import CSV, estimate_args, lines, rows, start, wait_until


def _ray_workers() -> list[int]:
    """The pids of the processes running a Ray actor of the runner (Ray titles them ray::_RayWorker)."""
    out = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and (p / "cmdline").read_bytes().startswith(b"ray::_RayWorker"):
                out.append(int(p.name))
        except OSError:
            pass
    return out


@pytest.mark.slow  # a local Ray cluster takes its time to start on two cores
def test_ray_worker_killed_mid_run(data24, tiny_checkpoints, tmp_path):
    pytest.importorskip("ray")
    full, out = tmp_path / "full" / CSV, tmp_path / CSV
    done = out.with_name(CSV + ".done")
    ref = start(*estimate_args(data24, tiny_checkpoints, full, "--ray-address", "local", "--workers", "2"))
    assert ref.wait(timeout=900) == 0, ref.stderr.read()[-2000:]
    proc = start(*estimate_args(data24, tiny_checkpoints, out, "--ray-address", "local", "--workers", "2"))
    try:
        wait_until(proc, lambda: lines(done) >= 2, timeout=600)
        victims = _ray_workers()
        assert victims, "no Ray worker process seen"
        os.kill(victims[0], signal.SIGKILL)
        assert proc.wait(timeout=900) == 0, proc.stderr.read()[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert lines(done) == 24 and rows(out) == rows(full)  # every image once, as the run nothing stopped
