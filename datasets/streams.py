"""Drives -> whole-drive streams in the rolling frame: the training data of the ``rolling``
formulation (``ogm-prepare streams``), beside the 20-frame segments of ``ogm-prepare kitti``.

A stream is ``length`` consecutive scans of one drive (at least 50), taken as one run of the
runtime's ``streaming`` mode from zero state at its first scan. Its frames are decided once from
its poses by :func:`ogm_infer.rolling.plan_stream` (the runtime's own re-anchor schedule); every
grid any anchor needs (its init-phase history, the scans it observes, ``tau_p`` scans past its
last answer as targets) is rasterised straight from the scan's points into that anchor's lattice
cell with :meth:`ogm_infer.scan_to_grid.GridBuilder.build`: the grids the runtime builds, bit for
bit. Nothing is warped.

Stream file (``<drive>_s<start:06d>.npz``, written like a segment file: compressed, atomic,
reproducible):

* ``poses`` ``(L, 3)`` float64, ``timestamps`` ``(L,)`` float64, ``frames`` ``(L,)`` int64 (the
  drive's frame numbers);
* ``anchors`` ``(A, 3)`` float64: anchor poses; ``anchor_started`` ``(A,)`` int64;
* ``raster_anchor``, ``raster_scan`` ``(R,)`` int64 and ``raster_cell`` ``(R, 2)`` int64: which
  anchor, scan and lattice cell each grid belongs to (:meth:`StreamPlan.rasters` order);
* ``ogm`` ``(R, H, W)`` uint8 {0, 1} (``occupied & visible``, the model input) and ``visible``
  ``(R, H, W)`` bool.

The dataset's ``manifest.json`` has the segments' header keys (version, source, grid spec,
preprocessing, Farneback parameters), ``kind: "streams"``, the ``formulation``, ``tau_i``,
``tau_p``, ``stream_length``, the sorted ``streams`` list ``[{file, drive, start_frame}]`` and,
as for segments, ``sensor_setups`` where a drive's setup is not the preprocessing's own (each
drive is rasterised for its own setup, in the vehicle frame under an extrinsic).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ogm_infer.config_dict import DictConfig
from ogm_infer.features import FarnebackParams
from ogm_infer.formulation import Formulation, RollingConfig
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_infer.rolling import StreamPlan, plan_stream
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_infer.sensor_preprocess import preprocess_for_setup
from .drive_setup import drive_sensor_setup
from .files import write_text_whole
from .kitti import KittiDrive
from .prepare_args import (add_grid_arguments, drives_source, grid_from_args, read_json,
                           select_kitti_drives)
from .segments import (MANIFEST_NAME, MANIFEST_VERSION, DatasetError, read_dataset_manifest,
                       write_segment)

KIND = "streams"
MIN_LENGTH = 50
ARRAYS = ("poses", "timestamps", "frames", "anchors", "anchor_started", "raster_anchor",
          "raster_scan", "raster_cell", "ogm", "visible")


@dataclass(frozen=True)
class StreamRecord(DictConfig):
    """One manifest entry."""

    file: str
    drive: str
    start_frame: int


def stream_file_name(drive_name: str, start: int) -> str:
    return f"{drive_name}_s{start:06d}.npz"


def stream_starts(num_frames: int, length: int, stride: int) -> list[int]:
    if length < MIN_LENGTH:
        raise DatasetError(f"a stream needs at least {MIN_LENGTH} scans, got length {length}")
    if stride < 1:
        raise DatasetError(f"stream stride must be positive, got {stride}")
    return list(range(0, num_frames - length + 1, stride))


def build_stream(drive: KittiDrive, builder: GridBuilder, formulation: Formulation, start: int,
                 length: int, tau_i: int, tau_p: int) -> dict[str, np.ndarray]:
    """The arrays of the stream of ``length`` scans from ``start`` (see the module docstring)."""
    rolling = formulation.rolling
    if rolling is None:
        raise DatasetError("streams are the rolling formulation's data; got a segment formulation")
    extrinsic = builder.config.extrinsic
    poses = drive.poses() if extrinsic.is_identity else \
        [extrinsic.vehicle_pose(T) for T in drive.poses_matrix()]
    poses = poses[start:start + length]
    plan = plan_stream(poses, builder.spec, rolling, tau_i, tau_p)
    rasters = plan.rasters()
    by_scan: dict[int, list[int]] = {}
    for r, (_, j) in enumerate(rasters):
        by_scan.setdefault(j, []).append(r)
    H, W = builder.spec.shape
    ogm = np.zeros((len(rasters), H, W), np.uint8)
    visible = np.zeros((len(rasters), H, W), bool)
    cells = np.zeros((len(rasters), 2), np.int64)
    for j, rs in sorted(by_scan.items()):
        points = drive.scan(start + j)     # each scan read once, rasterised in every anchor
        for r in rs:
            m, _ = rasters[r]
            cell = plan.cells[m][j]
            g = builder.build(points, plan.anchors[m].placement(poses[j], cell,
                                                                rolling.stride_cells))
            ogm[r], visible[r], cells[r] = g.occupied & g.visible, g.visible, cell
    return {
        "poses": np.stack([p.as_array() for p in poses]),
        "timestamps": drive.timestamps[start:start + length].astype(np.float64),
        "frames": np.arange(start, start + length, dtype=np.int64),
        "anchors": np.stack([a.pose.as_array() for a in plan.anchors]),
        "anchor_started": np.asarray(plan.started, np.int64),
        "raster_anchor": np.asarray([m for m, _ in rasters], np.int64),
        "raster_scan": np.asarray([j for _, j in rasters], np.int64),
        "raster_cell": cells,
        "ogm": ogm,
        "visible": visible,
    }


@dataclass
class Stream:
    """A stream file read back, with its plan recomputed from its poses (and checked against the
    anchors it was built with) and a lookup from ``(anchor, scan)`` to its grid's index."""

    poses: list[Pose2D]
    timestamps: np.ndarray
    plan: StreamPlan
    index: dict[tuple[int, int], int]
    ogm: np.ndarray
    visible: np.ndarray


def read_stream(path: str | Path, spec: GridSpec, formulation: Formulation, tau_i: int,
                tau_p: int) -> Stream:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"{path}: stream file missing") from None
    except (OSError, ValueError, zipfile.BadZipFile) as e:   # a truncated .npz is a BadZipFile
        raise DatasetError(f"{path}: not a readable stream file ({e})") from None
    missing = set(ARRAYS) - set(data)
    if missing:
        raise DatasetError(f"{path}: stream lacks fields {sorted(missing)}")
    poses = [Pose2D.from_array(p) for p in data["poses"]]
    plan = plan_stream(poses, spec, formulation.rolling, tau_i, tau_p)
    rasters = list(zip(data["raster_anchor"].tolist(), data["raster_scan"].tolist()))
    anchors = np.stack([a.pose.as_array() for a in plan.anchors])
    if rasters != plan.rasters() or not np.array_equal(anchors, data["anchors"]):
        raise DatasetError(f"{path}: its grids were built for another re-anchor schedule than "
                           f"the formulation {formulation.to_dict()} gives")
    if data["ogm"].shape[1:] != spec.shape:
        raise DatasetError(f"{path}: grids {data['ogm'].shape[1:]} differ from the spec {spec.shape}")
    return Stream(poses, data["timestamps"], plan, {k: r for r, k in enumerate(rasters)},
                  data["ogm"], data["visible"])


def build_streams(drive_dirs: list[Path], out_dir: str | Path, spec: GridSpec,
                  config: PreprocessConfig, formulation: Formulation, source: dict[str, Any],
                  length: int, stride: int, tau_i: int = 10, tau_p: int = 10,
                  farneback: FarnebackParams = FarnebackParams(),
                  progress: bool = True) -> dict[str, Any]:
    """Every stream of every drive into ``out_dir`` (existing files are kept), then the
    manifest. Returns it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = {"version": MANIFEST_VERSION, "kind": KIND, "source": source,
              "grid_spec": spec.to_dict(), "preprocess": config.to_dict(),
              "farneback": farneback.to_dict(), "formulation": formulation.to_dict(),
              "tau_i": tau_i, "tau_p": tau_p, "stream_length": length}
    records: list[StreamRecord] = []
    if (out_dir / MANIFEST_NAME).exists():
        old = read_dataset_manifest(out_dir)
        for key in header:
            if key != "source" and old.get(key) != header[key]:
                raise DatasetError(f"{out_dir / MANIFEST_NAME}: built with another {key}; write "
                                   f"into a new folder")
        records = [StreamRecord.from_dict(d) for d in old.get("streams", [])]
    own = config.sensor_setup()
    setups = dict(read_dataset_manifest(out_dir).get("sensor_setups", {})
                  if (out_dir / MANIFEST_NAME).exists() else {})
    builders: dict[str, GridBuilder] = {}
    for d in tqdm(drive_dirs, desc="streams", unit="drive", disable=not progress):
        drive = KittiDrive(d)
        # Each drive's grids for its own sensor setup (a simulated mount, a thinned drive).
        setup = drive_sensor_setup(drive.path, own)
        if setups.get(drive.name, setup.to_dict()) != setup.to_dict():
            raise DatasetError(f"{out_dir / MANIFEST_NAME}: drive {drive.name} was built with "
                               "another sensor setup; write into a new folder")
        setups[drive.name] = setup.to_dict()
        key = json.dumps(setup.to_dict(), sort_keys=True)
        if key not in builders:
            builders[key] = GridBuilder(spec, preprocess_for_setup(config, setup))
        builder = builders[key]
        for s in stream_starts(drive.num_frames, length, stride):
            rec = StreamRecord(stream_file_name(drive.name, s), drive.name, s)
            if not (out_dir / rec.file).exists():
                write_segment(out_dir / rec.file,
                              build_stream(drive, builder, formulation, s, length, tau_i, tau_p))
            records.append(rec)
    unique = {r.file: r for r in records}
    if any(s != own.to_dict() for s in setups.values()):
        header["sensor_setups"] = dict(sorted(setups.items()))
    manifest = dict(header, streams=[unique[f].to_dict() for f in sorted(unique)])
    write_text_whole(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=1) + "\n")
    return manifest


def run(args: Any) -> int:
    """``ogm-prepare streams`` on its parsed arguments."""
    spec, config = grid_from_args(args)
    rolling = (RollingConfig.from_dict(read_json(args.rolling, "rolling configuration"))
               if args.rolling else RollingConfig())
    drives = select_kitti_drives(args.root, args.date, args.drive)
    manifest = build_streams(drives, args.out, spec, config, Formulation(kind="rolling",
                             rolling=rolling), drives_source(args.root, drives),
                             args.length, args.stride)
    print(f"{len(manifest['streams'])} streams of {args.length} scans from {len(drives)} "
          f"drive(s) in {args.out}")
    return 0


def register(subparsers: Any) -> None:
    """``ogm-prepare streams``."""
    p = subparsers.add_parser("streams", help="drives -> whole-drive streams (rolling frame)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, required=True, help="folder holding the <date> folders")
    p.add_argument("--drive", action="append", metavar="DRIVE")
    p.add_argument("--date")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--length", type=int, default=60, help=f"scans per stream (>= {MIN_LENGTH})")
    p.add_argument("--stride", type=int, default=30, help="scans between stream starts")
    p.add_argument("--rolling", type=Path, metavar="JSON",
                   help="RollingConfig as JSON (default: stride 4 cells, 15 deg, lag 2)")
    add_grid_arguments(p)
    p.set_defaults(func=run)
