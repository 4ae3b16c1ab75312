"""Processes seen from /proc (Linux), for the tests that stop a run and check that no worker outlives it."""
from __future__ import annotations

from pathlib import Path


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state, ppid, pgrp, ...); None once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def alive(pid: int) -> bool:
    """Whether the process runs (zombies count as ended)."""
    st = _stat(pid)
    return st is not None and st[0] not in "ZX"


def children(ppid: int) -> list[int]:
    """The pids whose parent is ``ppid``."""
    return [pid for pid in _pids() if (st := _stat(pid)) and int(st[1]) == ppid]


def group_alive(pgid: int) -> bool:
    """Whether a process of the group ``pgid`` runs (zombies left out)."""
    return any((st := _stat(pid)) and int(st[2]) == pgid and st[0] not in "ZX" for pid in _pids())
