"""Worker processes that end with the process that started them."""
from __future__ import annotations

import signal
import sys

__all__ = ["die_with_parent", "use_threads"]


def die_with_parent() -> None:
    """In a pool's worker: on Linux, have the kernel send it SIGTERM when its parent dies, even by
    SIGKILL (prctl PR_SET_PDEATHSIG), so that no worker goes on writing into a run that is resumed.
    Elsewhere nothing: a parent stopped by Ctrl-C or SIGTERM stops its pool itself (patchvote.cli)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG


def use_threads(threads: int) -> None:
    """In a worker: ``threads`` threads for torch and for the BLAS and OpenMP pools that numpy,
    scipy and Open3D use. Left alone, each process's BLAS starts one thread per core, and two
    processes on two cores run numpy's matrix products at half speed or worse."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(threads)
