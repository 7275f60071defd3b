"""Test helper: a cheap copy of (part of) the real KITTI sample drive, to corrupt or to label.

Frame files are symlinked; text files are rewritten so a shortened copy stays consistent."""

from __future__ import annotations

import shutil
from pathlib import Path

DATE = "2011_09_26"
DRIVE = f"{DATE}_drive_0013_sync"


def copy_drive(kitti_root: Path, dst_root: Path, frames: int | None = None) -> Path:
    """Copy the sample drive under ``dst_root`` keeping its first ``frames`` frames; returns the
    drive folder."""
    src = kitti_root / DATE / DRIVE
    date_dir = dst_root / DATE
    dst = date_dir / DRIVE
    date_dir.mkdir(parents=True)
    for calib in sorted((kitti_root / DATE).glob("calib_*.txt")):
        shutil.copy(calib, date_dir / calib.name)
    for sub, suffix in (("velodyne_points", ".bin"), ("oxts", ".txt")):
        files = sorted((src / sub / "data").glob(f"*{suffix}"))[:frames]
        (dst / sub / "data").mkdir(parents=True)
        for f in files:
            (dst / sub / "data" / f.name).symlink_to(f)
        n = len(files)
        for ts in sorted((src / sub).glob("timestamps*.txt")):
            (dst / sub / ts.name).write_text("".join(ts.read_text().splitlines(True)[:n]))
    shutil.copy(src / "oxts" / "dataformat.txt", dst / "oxts" / "dataformat.txt")
    return dst
