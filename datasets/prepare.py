"""``ogm-prepare``: turn recorded or simulated drives into a dataset of 20-frame segments
(``kitti``), or of whole-drive streams in the rolling frame (``streams``).

    ogm-prepare kitti --root ROOT [--drive 0013 ...] [--date 2011_09_26] --out DIR
                      [--stride 20] [--workers N] [--rows 256 --cols 256 --resolution 0.2]
                      [--preprocess CONFIG.json] [--sensor-geometry GEOMETRY.json]

Every subcommand lives in its own module with a ``register(subparsers)`` function that adds its
parser and sets ``func``; :data:`SUBCOMMAND_MODULES` lists them, imported only when the command
runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from ogm_infer.errors import InputError, OGMError
from ogm_infer.geometry import GridSpec
from .kitti import SensorGeometry, find_drives
from ogm_infer.scan_to_grid import PreprocessConfig
from .segments import SEGMENT_LENGTH, build_dataset
from .sim.record import SOURCE_KEYS, SynthRecordError, read_synth_record, synthetic_source

# Further subcommands (the simulator's ``synth``, ``kitti2bag``, ``streams``): modules with a
# ``register(subparsers)``.
SUBCOMMAND_MODULES = ("ogm_datasets.sim.cli", "ogm_datasets.kitti2bag", "ogm_datasets.streams")


class CommandLineError(InputError):
    """Arguments that name nothing to do, or a configuration file that cannot be read."""


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CommandLineError(f"{path}: {what} file missing") from None
    except json.JSONDecodeError as e:
        raise CommandLineError(f"{path}: {what} file is not valid JSON ({e})") from None


def add_grid_arguments(parser: argparse.ArgumentParser) -> None:
    """Grid size options shared by the subcommands (defaults: the paper's 256 x 256 x 0.2 m)."""
    default = GridSpec()
    g = parser.add_argument_group("grid (sensor at the middle of the bottom edge)")
    g.add_argument("--rows", type=int, default=default.rows, help="cells ahead of the sensor")
    g.add_argument("--cols", type=int, default=default.cols, help="cells across")
    g.add_argument("--resolution", type=float, default=default.resolution, help="cell size in metres")
    g.add_argument("--preprocess", type=Path, metavar="JSON",
                   help="PreprocessConfig as JSON (missing keys take KITTI's defaults)")


def grid_from_args(args: argparse.Namespace) -> tuple[GridSpec, PreprocessConfig]:
    spec = GridSpec.centered(args.rows, args.cols, args.resolution)
    config = (PreprocessConfig.from_dict(_read_json(args.preprocess, "preprocess configuration"))
              if args.preprocess else PreprocessConfig())
    return spec, config


def drives_source(root: Path, drives: list[Path]) -> dict[str, Any]:
    """The ``source`` record of a dataset built from ``drives``: recorded KITTI, or, when every
    drive carries the simulator's ``synth.json``, the simulator version, seed and configuration
    they share (so the manifest says which simulator made its data). Drives of several
    versions, seeds or configurations are refused: they would pass for one dataset."""
    records = []
    for d in drives:
        try:
            records.append(read_synth_record(d))
        except SynthRecordError as e:
            raise CommandLineError(str(e)) from None
    if all(r is None for r in records):
        return {"kind": "kitti_raw", "root": str(root.resolve())}
    kinds = {tuple(json.dumps(r.get(k), sort_keys=True) for k in SOURCE_KEYS) if r else None
             for r in records}
    if len(kinds) > 1:
        raise CommandLineError(f"{root}: the drives come from several simulator versions, seeds or "
                               "configurations (or some are recorded, some simulated); prepare "
                               "them into separate datasets")
    return synthetic_source(root.resolve(), records[0])


def select_kitti_drives(root: Path, dates: str | None, drives: list[str] | None) -> list[Path]:
    found = find_drives(root, dates)
    if not drives:
        if not found:
            raise CommandLineError(f"{root}: no <date>/<date>_drive_<nnnn>_sync folders")
        return found
    chosen = []
    for want in drives:
        number = want.removesuffix("_sync").rsplit("_", 1)[-1]
        if not number.isdigit():
            raise CommandLineError(f"--drive {want!r}: give the drive number (0013) or its folder name")
        hits = [d for d in found if d.name.endswith(f"_drive_{int(number):04d}_sync")
                and (want.isdigit() or d.name.startswith(want.removesuffix("_sync")))]
        if not hits:
            raise CommandLineError(f"drive {want!r} not found under {root}"
                                   + (f"/{dates}" if dates else ""))
        if len(hits) > 1:
            raise CommandLineError(f"drive {want!r} exists on several dates "
                                   f"({', '.join(h.parent.name for h in hits)}); add --date")
        chosen += [h for h in hits if h not in chosen]
    return chosen


def _run_kitti(args: argparse.Namespace) -> int:
    spec, config = grid_from_args(args)
    geometry = (SensorGeometry.from_dict(_read_json(args.sensor_geometry, "sensor geometry"))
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
    p.set_defaults(func=_run_kitti)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ogm-prepare", description=__doc__.split("\n\n")[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    register_kitti(subparsers)
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:      # the module exists but one of its imports is missing
                raise
            continue                # that part is not installed in this checkout
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    # CommandLineError, KittiFormatError, DatasetError, bad configs; RosSupportMissing (an ImportError)
    except (ValueError, OGMError) as e:
        print(f"ogm-prepare: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
