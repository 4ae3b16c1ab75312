"""The BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time``; R row-major as 9 space-separated
values, t in mm as 3, time in seconds for the whole image (the same for all of an image's rows; -1 if
unknown). The file name is ``METHOD_DATASET-SPLIT.csv`` (METHOD without underscores)."""
from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchvote.bop.io import atomic_write
from patchvote.errors import BopFormatError

__all__ = ["ResultRow", "parse_result_name", "read_results", "write_results", "ResultsAppender"]

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
_NAME = re.compile(r"^(?P<method>[^_/]+)_(?P<dataset>[A-Za-z0-9]+)-(?P<split>[A-Za-z0-9]+)(-(?P<split_type>[A-Za-z0-9]+))?\.csv$")


@dataclass(frozen=True)
class ResultRow:
    """One pose estimate. R (3, 3); t (3,) mm; score higher = more confident; time s (whole image)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    @property
    def T_m2c(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


def parse_result_name(path: str | Path) -> dict[str, str]:
    """Returns: {method, dataset, split, split_type?}. Raises BopFormatError if the name breaks the rule."""
    m = _NAME.match(Path(path).name)
    if not m:
        raise BopFormatError(path, "expected a file name METHOD_DATASET-SPLIT.csv (METHOD without '_'), "
                                   "e.g. 3dpvnet_lmo-test.csv")
    return {k: v for k, v in m.groupdict().items() if v is not None}


def _format(r: ResultRow) -> list[str]:
    return [str(int(r.scene_id)), str(int(r.im_id)), str(int(r.obj_id)), f"{float(r.score):.6f}",
            " ".join(f"{x:.8f}" for x in np.asarray(r.R, float).reshape(-1)),
            " ".join(f"{x:.6f}" for x in np.asarray(r.t, float).reshape(-1)), f"{float(r.time):.6f}"]


def _check_times(rows: list[ResultRow], path: Path) -> None:
    times: dict[tuple[int, int], float] = {}
    for r in rows:
        key = (r.scene_id, r.im_id)
        if times.setdefault(key, r.time) != r.time:
            raise BopFormatError(path, f"scene {key[0]} image {key[1]} has estimates with different times "
                                       f"({times[key]} and {r.time}); BOP requires one time per image", "time")


def write_results(path: str | Path, rows: list[ResultRow]) -> None:
    """Write a whole results file atomically, after checking the name and the one-time-per-image rule."""
    path = Path(path)
    parse_result_name(path)
    _check_times(rows, path)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(HEADER)
            w.writerows(_format(r) for r in rows)

    atomic_write(path, write)


def read_results(path: str | Path, check_name: bool = True) -> list[ResultRow]:
    """Read and validate a results CSV. Raises BopFormatError naming the line and column."""
    path = Path(path)
    if check_name:
        parse_result_name(path)
    if not path.is_file():
        raise BopFormatError(path, "results file not found")
    rows = []
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != HEADER:
            raise BopFormatError(path, f"expected the header {','.join(HEADER)}, got {header}", "line 1")
        for n, line in enumerate(reader, start=2):
            if not line:
                continue
            if len(line) != len(HEADER):
                raise BopFormatError(path, f"expected {len(HEADER)} columns, got {len(line)}", f"line {n}")
            try:
                ids = [int(x) for x in line[:3]]
                score, time = float(line[3]), float(line[6])
                R = np.array([float(x) for x in line[4].split()])
                t = np.array([float(x) for x in line[5].split()])
            except ValueError as e:
                raise BopFormatError(path, f"unparsable value ({e})", f"line {n}") from None
            if R.size != 9:
                raise BopFormatError(path, f"expected 9 values, got {R.size}", f"line {n} column R")
            if t.size != 3:
                raise BopFormatError(path, f"expected 3 values, got {t.size}", f"line {n} column t")
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.isfinite(score)):
                raise BopFormatError(path, "non-finite value", f"line {n}")
            rows.append(ResultRow(*ids, score, R.reshape(3, 3), t, time))
    _check_times(rows, path)
    return rows


class ResultsAppender:
    """Append one image's rows at a time, so that a killed run loses nothing and a re-run skips the
    images already done (``done``).

    After an image's rows are flushed to disk, the image and its row count are recorded in
    ``RESULTS.csv.done`` (``SCENE IMAGE ROWS`` per line). On opening, an image counts as done only
    when the CSV holds exactly its recorded rows; the rows of any other image (a run killed
    mid-image, a CSV cut short) are dropped, so the file never holds a partial image or a duplicate
    row and every image it lacks is estimated again. A CSV without its record (another tool's file)
    is refused rather than rewritten; a record without its CSV is started afresh.

    ``run`` (JSON-able) says what produces the rows. It is written to ``RESULTS.csv.run.json``
    while no image is done; ``begun_with`` is the run of the images done (None when unknown: a file
    older than that record), so that the caller can refuse to mix two runs in one file.
    """

    def __init__(self, path: str | Path, run: dict | None = None):
        self.path = Path(path)
        parse_result_name(self.path)
        self.log = self.path.with_name(self.path.name + ".done")
        self.run_file = self.path.with_name(self.path.name + ".run.json")
        self.done: set[tuple[int, int]] = set()
        self.begun_with = run
        if not self.path.exists():
            atomic_write(self.log, lambda tmp: tmp.write_text(""))
            self._keep_run(run)
            write_results(self.path, [])
            return
        text = self.path.read_text()
        if not text.endswith("\n"):  # torn last line
            text = text[: text.rfind("\n") + 1]
            atomic_write(self.path, lambda tmp: tmp.write_text(text))
        rows = read_results(self.path)
        if not self.log.exists():
            if rows:
                raise BopFormatError(self.path, f"holds {len(rows)} rows but has no {self.log.name} record of the "
                                                f"images done (not written by 'patchvote estimate'); move it away "
                                                f"or choose another --out")
            atomic_write(self.log, lambda tmp: tmp.write_text(""))
        counts: dict[tuple[int, int], int] = {}
        for r in rows:
            counts[(r.scene_id, r.im_id)] = counts.get((r.scene_id, r.im_id), 0) + 1
        recorded = {k: counts.get(k, 0) if n is None else n for k, n in self._read_log().items()}
        self.done = {k for k, n in recorded.items() if counts.get(k, 0) == n}
        kept = [r for r in rows if (r.scene_id, r.im_id) in self.done]
        if len(kept) != len(rows):
            write_results(self.path, kept)
        if len(self.done) != len(recorded):
            lines = "".join(f"{s} {i} {recorded[(s, i)]}\n" for s, i in sorted(self.done))
            atomic_write(self.log, lambda tmp: tmp.write_text(lines))
        if not self.done:
            self._keep_run(run)
        elif not self.run_file.exists():
            self.begun_with = None
        else:
            try:
                self.begun_with = json.loads(self.run_file.read_text())
            except json.JSONDecodeError:
                raise BopFormatError(self.run_file, f"not JSON; delete it, {self.log.name} and {self.path.name} "
                                                    f"to start afresh") from None

    def _keep_run(self, run: dict | None) -> None:
        if run is not None:
            atomic_write(self.run_file, lambda tmp: tmp.write_text(json.dumps(run, indent=1) + "\n"))

    def _read_log(self) -> dict[tuple[int, int], int | None]:
        """(scene_id, im_id) -> rows recorded (None in the older 'SCENE IMAGE' lines); a torn last
        line is ignored."""
        text = self.log.read_text()
        lines = text.splitlines()
        if lines and not text.endswith("\n"):
            lines.pop()
        out = {}
        for n, line in enumerate(lines, start=1):
            try:
                scene_id, im_id, *rows = (int(x) for x in line.split())
                if len(rows) > 1:
                    raise ValueError
            except ValueError:
                raise BopFormatError(self.log, f"expected 'SCENE IMAGE ROWS' (three integers), got {line!r}; "
                                               f"delete {self.log.name} and {self.path.name} to start afresh",
                                     f"line {n}") from None
            out[(scene_id, im_id)] = rows[0] if rows else None
        return out

    def append(self, scene_id: int, im_id: int, rows: list[ResultRow]) -> None:
        """Write all rows of one image (possibly none), then mark the image done."""
        _check_times(rows, self.path)
        for f, lines in ((self.path, [",".join(_format(r)) for r in rows]), (self.log, [f"{scene_id} {im_id} {len(rows)}"])):
            with open(f, "a") as fh:
                fh.write("".join(line + "\n" for line in lines))
                fh.flush()
                os.fsync(fh.fileno())
        self.done.add((scene_id, im_id))
