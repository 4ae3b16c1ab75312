"""The public CLI as the fault tests drive it: in this process (``run``, ``fails``) or as a real
process (``cli``, ``start``), and the rows of a results CSV to compare runs by."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from patchvote.bop.results import read_results
from patchvote.cli import main

REPO = Path(__file__).resolve().parents[2]
CSV = "3dpvnet_part-test.csv"
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "src"), str(REPO), *sys.path]), OMP_NUM_THREADS="1")


def rows(path: Path) -> list:
    """A results CSV's rows, sorted, rounded below the run-to-run noise of one machine."""
    return sorted((r.scene_id, r.im_id, r.obj_id, round(r.score, 5), tuple(np.round(r.R, 5).ravel()),
                   tuple(np.round(r.t, 2))) for r in read_results(path))


def run(capsys, *argv: str) -> tuple[int, str, str]:
    """The CLI in this process (any exception escaping main() fails the test: that is a traceback)."""
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def fails(capsys, *argv: str, says: tuple[str, ...]) -> str:
    code, out, err = run(capsys, *argv)
    assert code != 0, out
    for s in says:
        assert s in err, err
    return err


def cli(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``patchvote ARGV`` as a process of its own, to its end."""
    return subprocess.run([sys.executable, "-m", "patchvote", *argv], capture_output=True, text=True, env=ENV,
                          cwd=REPO, timeout=timeout)


def start(*argv: str) -> subprocess.Popen:
    """``patchvote ARGV`` started in a session of its own (``os.killpg`` reaches its workers too)."""
    return subprocess.Popen([sys.executable, "-m", "patchvote", *argv], env=ENV, cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_until(proc: subprocess.Popen, ready: Callable[[], bool], timeout: float = 300) -> None:
    """Wait until ``ready()`` holds while ``proc`` runs; fail if it ends or the time runs out first."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if ready():
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended first (exit {proc.returncode}): {proc.stderr.read()[-2000:]}")
        time.sleep(0.02)
    raise AssertionError("timed out waiting for the run")


def lines(path: Path) -> int:
    """Lines of a file, 0 while it does not exist."""
    return len(path.read_text().splitlines()) if path.exists() else 0


def estimate_args(dataset: Path, ckpts: Path, out: Path, *more: str) -> list[str]:
    return ["estimate", "--dataset", str(dataset), "--checkpoints", str(ckpts), "--out", str(out), "--quiet", *more]
