"""``ogm-prepare thin``: copy KITTI drives with their scans thinned by laser ring, to test a
sparser sensor on real data.

    ogm-prepare thin --root ROOT [--date D] [--drive 0013 ...] --rings 32|16 --out OUT_ROOT

The ring of each point is recovered from the scan's point order: KITTI stores each laser's sweep
in turn, azimuth rising through the sweep, and each sweep ends in one azimuth wrap (the azimuth
drops by more than half a turn to the next point), 64 wraps per HDL-64E scan. Keeping every
``64 / rings``-th sweep (those whose count of wraps before them is a multiple of it) keeps
about half or a quarter of the points. The copy has KITTI's layout (calibration, OXTS,
timestamps, tracklets copied as they are) and a ``thin.json`` per drive saying what was kept;
``ogm-prepare kitti`` records it in the dataset's source. Thinned rings of an HDL-64E are not
another sensor's layout (a VLP-16 spans +-15 degrees): the simulator tests real layouts, this
tests density on real scans. A thinned sample is evaluation data, as its source is; its sensor
setup is :func:`ogm_datasets.drive_setup.thinned_lidar` of the HDL-64E.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ogm_infer.errors import InputError
from .kitti import THIN_RECORD, read_thin_record, read_velodyne_bin
from .prepare_args import select_kitti_drives

KITTI_LASERS = 64


class ThinError(InputError):
    """A ring count that does not divide the sensor's lasers, or an output that exists."""


def laser_rings(points: np.ndarray) -> np.ndarray:
    """``(N,)`` int ring of each point of a KITTI-ordered scan: the number of azimuth wraps
    before it (0 for the first laser's sweep)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    wraps = np.diff(az) < -math.pi
    return np.concatenate([[0], np.cumsum(wraps)]).astype(np.int64)


def thin_scan(points: np.ndarray, every: int) -> np.ndarray:
    """The points of every ``every``-th ring (rings 0, every, 2 every, ...), in their order."""
    return points[laser_rings(points) % every == 0]


def every_for(rings: int, lasers: int = KITTI_LASERS) -> int:
    if not 1 <= rings < lasers or lasers % rings:
        raise ThinError(f"--rings {rings}: keep a whole fraction of the {lasers} lasers "
                        f"(32, 16, 8, ...)")
    return lasers // rings


def thin_drive(drive_dir: Path, out_root: Path, rings: int) -> tuple[Path, float]:
    """Copy one drive under ``out_root/<date>/`` with its scans thinned to ``rings`` rings;
    returns the new drive folder and the fraction of points kept."""
    every = every_for(rings)
    drive_dir = Path(drive_dir)
    date_dir = Path(out_root) / drive_dir.parent.name
    out = date_dir / drive_dir.name
    if out.exists():
        raise ThinError(f"{out}: exists; thin into a new folder")
    if read_thin_record(drive_dir) is not None:
        raise ThinError(f"{drive_dir}: already thinned; thin the full drive instead")
    date_dir.mkdir(parents=True, exist_ok=True)
    for calib in sorted(drive_dir.parent.glob("calib_*.txt")):
        if not (date_dir / calib.name).exists():
            shutil.copy(calib, date_dir / calib.name)
    shutil.copytree(drive_dir, out, ignore=shutil.ignore_patterns("*.bin", THIN_RECORD))
    before = after = 0
    for scan in sorted((drive_dir / "velodyne_points" / "data").glob("*.bin")):
        points = read_velodyne_bin(scan)
        kept = thin_scan(points, every)
        before, after = before + len(points), after + len(kept)
        np.ascontiguousarray(kept, dtype="<f4").tofile(out / "velodyne_points" / "data" / scan.name)
    record = {"rings": rings, "every": every, "lasers": KITTI_LASERS,
              "source": str(drive_dir.resolve()),
              "points_kept": after / max(before, 1)}
    (out / THIN_RECORD).write_text(json.dumps(record, indent=1))
    return out, after / max(before, 1)


def run(args: argparse.Namespace) -> int:
    every_for(args.rings)
    drives = select_kitti_drives(args.root, args.date, args.drive)
    for d in drives:
        out, kept = thin_drive(d, args.out, args.rings)
        print(f"{out}: {args.rings} of {KITTI_LASERS} rings, {100 * kept:.1f} % of the points")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("thin", help="KITTI drives with scans thinned by laser ring",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, required=True, help="folder holding the <date> folders")
    p.add_argument("--drive", action="append", metavar="DRIVE",
                   help="drive number (0013) or folder name; repeat for several; default: every drive")
    p.add_argument("--date", help="only drives of this date")
    p.add_argument("--rings", type=int, required=True, help="rings to keep: 32 or 16 (of 64)")
    p.add_argument("--out", type=Path, required=True, help="root folder of the thinned copy")
    p.set_defaults(func=run)
