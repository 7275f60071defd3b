"""``ogm-prepare``: turn recorded or simulated drives into a dataset of 20-frame segments
(``kitti``), or of whole-drive streams in the rolling frame (``streams``).

    ogm-prepare kitti --root ROOT [--drive 0013 ...] [--date 2011_09_26] --out DIR
                      [--stride 20] [--workers N] [--rows 256 --cols 256 --resolution 0.2]
                      [--preprocess CONFIG.json] [--sensor-geometry GEOMETRY.json]
                      [--sensor vlp16 --sensor-height 1.9 --extrinsic X,Y,Z,R,P,Y]

``kitti`` is defined here; every further subcommand (the simulator's ``synth`` and ``realism``,
``kitti2bag``, ``streams``, ``thin``) lives in its own module with a ``register(subparsers)``
function that adds its parser and sets ``func``. What they share is in :mod:`.prepare_args`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from ogm_infer.errors import OGMError
from . import kitti2bag, streams, thin
from .kitti import SensorGeometry
from ogm_infer.sensor_preprocess import preprocess_for_setup
from .prepare_args import (add_grid_arguments, add_sensor_arguments, drives_source,
                           grid_from_args, read_json, select_kitti_drives, sensor_from_args)
from .segments import SEGMENT_LENGTH, build_dataset
from .sim import cli as synth, realism

# The subcommands beyond ``kitti``, each adding its parser with ``register(subparsers)``.
SUBCOMMANDS = (synth, realism, kitti2bag, streams, thin)


def _run_kitti(args: argparse.Namespace) -> int:
    spec, config = grid_from_args(args)
    config = preprocess_for_setup(config, sensor_from_args(args, config.sensor_setup()))
    geometry = (SensorGeometry.from_dict(read_json(args.sensor_geometry, "sensor geometry"))
                if args.sensor_geometry else None)
    drives = select_kitti_drives(args.root, args.date, args.drive)
    source = drives_source(args.root, drives)
    if geometry is not None:
        source["sensor_geometry"] = geometry.to_dict()
    manifest = build_dataset(drives, args.out, spec, config, source, stride=args.stride,
                             workers=args.workers, geometry=geometry)
    print(f"{len(manifest['segments'])} segments from {len(drives)} drive(s) in {args.out}")
    return 0


def register_kitti(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("kitti", help="KITTI raw drives -> segments",
                              description="KITTI raw drives (<root>/<date>/<date>_drive_<nnnn>_sync) "
                                          "to 20-frame segments in the frame of their 10th frame.")
    p.add_argument("--root", type=Path, required=True, help="folder holding the <date> folders")
    p.add_argument("--drive", action="append", metavar="DRIVE",
                   help="drive number (0013) or folder name; repeat for several; default: every drive")
    p.add_argument("--date", help="only drives of this date (2011_09_26)")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (re-runs skip finished segments)")
    p.add_argument("--stride", type=int, default=SEGMENT_LENGTH,
                   help="frames between segment starts (default %(default)s: no overlap, as the paper)")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--sensor-geometry", type=Path, metavar="JSON",
                   help="SensorGeometry JSON replacing the drives' IMU-to-lidar calibration and "
                        "camera field of view (other cars)")
    add_grid_arguments(p)
    add_sensor_arguments(p)
    p.set_defaults(func=_run_kitti)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ogm-prepare", description=__doc__.split("\n\n")[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    register_kitti(subparsers)
    for command in SUBCOMMANDS:
        command.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    # Our typed errors (bad arguments, drives, datasets, configurations; the [ros] extra missing)
    # are the caller's to fix: one line. Anything else is a bug and keeps its traceback.
    except OGMError as e:
        print(f"ogm-prepare: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
