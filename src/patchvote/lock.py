"""One writer per output: the exclusive lock every command that appends or resumes takes on its output.

The lock is ``OUT.lock`` beside the output ``OUT`` (a results CSV, a checkpoints or work folder): an
``flock`` held while the command runs, the file holding ``{"pid", "host", "started", "command"}`` of
the holder. A second run on the same output is refused at once with a message naming the first. The
kernel releases an flock when its process dies, however it dies, so the lock of a killed run is simply
taken over (with a warning naming the run that left it); a run that ends removes its lock file.
Under torchrun only rank 0 locks: the ranks of one run share its output."""
from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import socket
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from patchvote.errors import OutputLocked

__all__ = ["lock_path", "output_lock"]

log = logging.getLogger(__name__)


def lock_path(output: str | Path) -> Path:
    """The lock file of an output: ``OUT.lock`` beside it (``--out .`` too: beside the folder)."""
    output = Path(os.path.abspath(output))
    return output.with_name(output.name + ".lock")


def _describe(holder: dict) -> str:
    host = f" on {holder['host']}" if holder.get("host") not in (None, socket.gethostname()) else ""
    return (f"pid {holder.get('pid', '?')}{host}, started {holder.get('started', '?')}"
            + (f": {holder['command']}" if holder.get("command") else ""))


def _read(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    try:
        holder = json.loads(os.read(fd, 1 << 16) or b"{}")
    except ValueError:  # torn by a kill between truncate and write
        return {}
    return holder if isinstance(holder, dict) else {}


@contextmanager
def output_lock(output: str | Path, command: str = "") -> Iterator[Path]:
    """Hold the exclusive lock of ``output`` (see the module) for the ``with`` block; ``command``
    (the command line) is recorded for whoever is refused. Raises OutputLocked naming the holder, at
    once; OSError when the lock cannot be created (a read-only or missing folder)."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield lock_path(output)
        return
    path = lock_path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            raise OutputLocked(f"{output}: another run is writing it ({_describe(holder)}); wait for it to end or "
                               f"stop it, or choose another --out (its lock: {path})") from None
        try:  # the file may have been removed by a holder ending meanwhile: lock the one now at the path
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        stale = _read(fd)
        if stale:
            log.warning("%s: taking over the lock of a run that ended without releasing it (%s)", output,
                        _describe(stale))
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
                  "command": command}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        os.fsync(fd)
        yield path
    finally:
        path.unlink(missing_ok=True)  # while still held: a run waiting on it then retries on a new file
        os.close(fd)
