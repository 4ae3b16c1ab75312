"""The project's one exception family. Messages name the file, the field and what was expected."""
from __future__ import annotations

from pathlib import Path


class PatchvoteError(Exception):
    """Base of every error patchvote raises on purpose; the CLI prints it without a traceback."""


class BopFormatError(PatchvoteError):
    """A BOP dataset file is missing, unreadable or holds a field of the wrong type or shape."""

    def __init__(self, path: str | Path, message: str, field: str | None = None):
        self.path = Path(path)
        self.message = message
        self.field = field
        where = f"{self.path}" + (f": field '{field}'" if field else "")
        super().__init__(f"{where}: {message}")

    def __reduce__(self):  # picklable, so that one raised in a worker process reaches the parent
        return type(self), (self.path, self.message, self.field)


class MeshError(PatchvoteError):
    """A mesh file is missing, unreadable, empty or lacks what is needed (faces, normals)."""


class CheckpointError(PatchvoteError):
    """A checkpoint is missing, corrupted, of another format version or for another object."""


class ConfigError(PatchvoteError):
    """A configuration value or command-line argument is out of range or inconsistent."""


class EstimationError(PatchvoteError):
    """A single pose-estimation target cannot be processed (empty mask, invalid depth, ...)."""


class OutputLocked(PatchvoteError):
    """Another run is writing the output: its lock (``patchvote.lock``) is held."""


class BagError(PatchvoteError):
    """A ROS bag is missing or unreadable, or lacks a topic, message type, field or encoding asked for."""
