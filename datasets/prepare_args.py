"""What the subcommands of ``ogm-prepare`` share: the grid options, the choice of drives under a
KITTI raw root, the dataset's ``source`` record, and reading a configuration file.

Each subcommand's module imports these from here, so that :mod:`.prepare` can import the
subcommands without any of them importing it back.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from ogm_infer.errors import InputError
from ogm_infer.geometry import GridSpec
from ogm_infer.lidar_presets import PRESETS, lidar_preset, ouster_lidar_spec
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_infer.sensor import Extrinsic, SensorSetup
from .kitti import THIN_KEYS, find_drives, read_thin_record
from .sim.record import SOURCE_KEYS, SynthRecordError, read_synth_record, synthetic_source


class CommandLineError(InputError):
    """Arguments that name nothing to do, or a configuration file that cannot be read."""


def read_json(path: Path, what: str) -> dict[str, Any]:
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
    config = (PreprocessConfig.from_dict(read_json(args.preprocess, "preprocess configuration"))
              if args.preprocess else PreprocessConfig())
    return spec, config


def add_sensor_arguments(parser: argparse.ArgumentParser, height: bool = True) -> None:
    """The sensor setup options (``ogm-prepare kitti``, ``ogm-predict``): a lidar preset or an
    Ouster unit's metadata, the extrinsic, the camera crop, and with ``height`` the mounting
    height."""
    g = parser.add_argument_group("sensor setup (default: KITTI's HDL-64E at 1.73 m with the "
                                  "camera crop, or what a drive records)")
    g.add_argument("--sensor", metavar="PRESET", help=f"lidar preset: {', '.join(PRESETS)}")
    g.add_argument("--sensor-metadata", type=Path, metavar="JSON",
                   help="an Ouster unit's metadata JSON (its own beam angles and lidar mode)")
    g.add_argument("--extrinsic", metavar="X,Y,Z,ROLL,PITCH,YAW",
                   help="the sensor's pose in the vehicle frame (m, degrees; Rz Ry Rx): the "
                        "grids are the vehicle's, level and along its heading")
    g.add_argument("--no-camera-crop", action="store_true",
                   help="bound the grids by the lidar's own field of view, not the camera's")
    if height:
        g.add_argument("--sensor-height", type=float, help="lidar above the road, m")


def sensor_from_args(args: argparse.Namespace, base: SensorSetup) -> SensorSetup:
    """``base`` with what :func:`add_sensor_arguments`' options give replaced."""
    if args.sensor and args.sensor_metadata:
        raise CommandLineError("--sensor and --sensor-metadata both name the lidar: give one")
    lidar = (lidar_preset(args.sensor) if args.sensor else
             ouster_lidar_spec(args.sensor_metadata) if args.sensor_metadata else base.lidar)
    extrinsic = base.extrinsic
    if args.extrinsic:
        try:
            values = [float(v) for v in args.extrinsic.split(",")]
        except ValueError:
            values = []
        if len(values) != 6:
            raise CommandLineError(f"--extrinsic {args.extrinsic!r}: give six numbers, "
                                   "X,Y,Z,ROLL,PITCH,YAW")
        extrinsic = Extrinsic(*values)
    height = getattr(args, "sensor_height", None)
    return replace(base, lidar=lidar, extrinsic=extrinsic,
                   camera_crop=base.camera_crop and not args.no_camera_crop,
                   sensor_height=base.sensor_height if height is None else height)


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
        source = {"kind": "kitti_raw", "root": str(root.resolve())}
        thinned = {json.dumps({k: r[k] for k in THIN_KEYS}) if r else None
                   for r in map(read_thin_record, drives)}
        if len(thinned) > 1:
            raise CommandLineError(f"{root}: some drives are thinned otherwise than others "
                                   "(ogm-prepare thin); prepare them into separate datasets")
        if thinned != {None}:
            source["thinned"] = json.loads(thinned.pop())
        return source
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
