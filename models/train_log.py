"""A run's ``train_log.csv``: one row per logged step, appended to across resumes, and read
back across them."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LOG_FIELDS = ("step", "epoch", "loss", "ce", "l2", "msssim", "difference", "lr",
              "samples_per_s", "val_loss", "elapsed_s", "dynamic")


class LogWriter:
    """``<out>/train_log.csv``: a new file with its header, or (``append``, a resumed run) the
    rows added to the one there, under that file's own header (a log begun by an earlier
    version may have other columns)."""

    def __init__(self, path: Path, append: bool) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fields: list[str] | None = None
        if append and path.is_file():
            with open(path, newline="") as f:
                fields = next(csv.reader(f), None)
        self._fields = fields or list(LOG_FIELDS)
        self._file = open(path, "a" if fields else "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self._fields)
        if not fields:
            self._writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow({k: row.get(k, "") for k in self._fields})
        self._file.flush()

    def close(self) -> None:
        self._file.close()


@dataclass(frozen=True)
class TrainLog:
    """A run's ``train_log.csv`` read across resumes. A resumed run restarts from its last
    checkpoint, so steps logged after it are logged again and ``elapsed_s`` restarts at 0:
    ``rows`` keeps the rows of the attempt that went on, ``wall_s`` adds up every attempt's time."""

    rows: list[dict[str, str]]
    wall_s: float
    attempts: int


def read_train_log(path: str | Path) -> TrainLog:
    with open(path, newline="") as f:
        raw = list(csv.DictReader(f))
    by_step: dict[int, dict[str, str]] = {}
    wall, attempts, last = 0.0, 1 if raw else 0, 0.0
    for r in raw:
        elapsed = float(r["elapsed_s"])
        if elapsed < last:  # a new attempt: what the last one logged past its checkpoint is void
            wall, attempts = wall + last, attempts + 1
            by_step = {k: v for k, v in by_step.items() if k < int(r["step"])}
        last = elapsed
        by_step[int(r["step"])] = r
    return TrainLog(rows=[by_step[k] for k in sorted(by_step)], wall_s=wall + last, attempts=attempts)
