"""Drives -> 20-frame training segments in the common frame of their 10th frame, and the dataset.

A segment is frames ``start .. start + length - 1`` of one drive; every frame's grid is built in
its own sensor frame (:mod:`ogm_infer.scan_to_grid`) and warped once, straight into the frame of
frame ``start + t0_index`` (:mod:`ogm_infer.warp`, nearest neighbour: the grids are masks). The
same :func:`frames_to_common_frame` serves ``ogm-prepare`` and the runtime's exact mode.

Segment file (``<drive>_<start:06d>.npz``, compressed, byte-for-byte reproducible):

* ``ogm`` ``(T, H, W)`` uint8 {0, 1}: ``occupied & visible``, the model's input encoding;
* ``visible`` ``(T, H, W)`` bool: observed cells (the loss and metric mask);
* ``poses`` ``(T, 3)`` float64: Velodyne ``x, y, yaw`` in the world frame (:mod:`ogm_infer.geometry`);
* ``timestamps`` ``(T,)`` float64 seconds; ``frames`` ``(T,)`` int64: the drive's frame numbers;
* ``t0_index`` int64 scalar; ``objects`` ``(T, H, W)`` bool only when the drive has tracklets:
  labelled box footprints, rasterised per frame and warped like the grids.

The dataset folder holds the segments and ``manifest.json`` (:data:`MANIFEST_VERSION`, source,
grid spec, preprocessing and Farneback configuration, segment length, t0 index and the sorted
segment list). Each drive's grids are built for its own sensor setup
(:mod:`.drive_setup`: a simulated mount, a thinned drive); where any drive's setup is not the
preprocessing's own, ``sensor_setups`` maps every drive to its setup. With an extrinsic, grids,
poses and object boxes are the vehicle frame's (:mod:`ogm_infer.sensor`). A re-run into the same folder skips segments whose file exists (files are written
atomically) and refuses a folder built with another configuration.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import os
import math
import warnings
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterable, Protocol

import cv2
import numpy as np
from tqdm import tqdm

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import FormatError, InputError
from ogm_infer.features import FarnebackParams
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_infer.scan_to_grid import GridBuilder, GridFrame, PreprocessConfig
from ogm_infer.sensor import Extrinsic
from ogm_infer.sensor_preprocess import preprocess_for_setup
from ogm_infer.warp import NEAREST, frames_to_common_frame, warp_to_frame
from .drive_setup import drive_sensor_setup
from .files import write_text_whole
from .kitti import KittiDrive, SensorGeometry
from .tracklets import Box, Tracklet, boxes_to_mask

MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"
SEGMENT_LENGTH = 20
T0_INDEX = 9
# A fixed zip member date keeps segment files byte-identical across runs.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
# Consecutive segments handed to one worker: they share the grid of overlapping frames.
_CHUNK = 8


class DatasetError(FormatError):
    """A dataset folder or segment file is inconsistent; the message names the file."""


def segment_starts(num_frames: int, length: int = SEGMENT_LENGTH, stride: int = SEGMENT_LENGTH) -> list[int]:
    """First frames of every complete segment; ``stride = length`` (the paper) does not overlap."""
    if length < 1 or stride < 1:
        raise InputError(f"segment length and stride must be positive, got {length} and {stride}")
    return list(range(0, num_frames - length + 1, stride))


def segment_file_name(drive_name: str, start: int) -> str:
    return f"{drive_name}_{start:06d}.npz"


@dataclass(frozen=True)
class SegmentRecord(DictConfig):
    """One manifest entry."""

    file: str
    drive: str
    start_frame: int

# --- segment files ------------------------------------------------------------------------------


def write_segment(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as a compressed ``.npz`` that ``np.load`` reads, atomically (a temporary
    file renamed into place, so an existing file is always complete) and reproducibly (sorted
    members, fixed member dates)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key in sorted(arrays):
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
                zf.writestr(info, buf.getvalue())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_segment(path: str | Path) -> dict[str, np.ndarray]:
    """Load a segment file and check its fields against each other."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"{path}: segment file missing") from None
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path}: not a readable .npz segment ({e})") from None
    missing = {"ogm", "visible", "poses", "timestamps", "t0_index"} - set(data)
    if missing:
        raise DatasetError(f"{path}: segment lacks fields {sorted(missing)}")
    ogm = data["ogm"]
    if ogm.ndim != 3 or ogm.dtype != np.uint8:
        raise DatasetError(f"{path}: ogm must be (T, H, W) uint8, got {ogm.dtype} {ogm.shape}")
    T = ogm.shape[0]
    expected = {"visible": ((T, *ogm.shape[1:]), bool), "poses": ((T, 3), np.float64),
                "timestamps": ((T,), np.float64), "objects": ((T, *ogm.shape[1:]), bool)}
    for key, (shape, dtype) in expected.items():
        if key in data and (data[key].shape != shape or data[key].dtype != dtype):
            raise DatasetError(f"{path}: {key} must be {np.dtype(dtype)} {shape}, got "
                               f"{data[key].dtype} {data[key].shape}")
    if not 0 <= int(data["t0_index"]) < T:
        raise DatasetError(f"{path}: t0_index {int(data['t0_index'])} outside 0..{T - 1}")
    return data


# --- building -----------------------------------------------------------------------------------

class DriveSource(Protocol):
    """What the segment builder and ``ogm-predict`` read of a drive: a KITTI folder
    (:class:`~ogm_datasets.kitti.KittiDrive`) or a ROS bag (:class:`~ogm_datasets.bags.BagDrive`)."""

    path: Path
    timestamps: np.ndarray
    tracklets: list[Tracklet] | None

    @property
    def name(self) -> str: ...

    @property
    def num_frames(self) -> int: ...

    def scan(self, i: int) -> np.ndarray: ...

    def poses(self) -> list[Pose2D]: ...

    def poses_matrix(self) -> np.ndarray: ...

    def object_boxes(self, i: int) -> list[Box]: ...


class DriveGrids:
    """Per-frame grids (and object masks) of one drive, each built once even when consecutive
    segments overlap; frames before the current segment are dropped to bound memory."""

    def __init__(self, drive: DriveSource, spec: GridSpec, config: PreprocessConfig) -> None:
        self.drive, self.spec = drive, spec
        self.builder = GridBuilder(spec, config)
        self.extrinsic = config.extrinsic
        self.poses = drive.poses() if self.extrinsic.is_identity else \
            vehicle_poses(drive.poses_matrix(), self.extrinsic)
        self._grids: dict[int, GridFrame] = {}

    def object_boxes(self, k: int) -> list[Box]:
        boxes = self.drive.object_boxes(k)
        return boxes if self.extrinsic.is_identity else \
            [box_in_vehicle(b, self.extrinsic) for b in boxes]

    def grids(self, frames: range) -> list[GridFrame]:
        for k in [k for k in self._grids if k < frames.start]:
            del self._grids[k]
        for k in frames:
            if k not in self._grids:
                self._grids[k] = self.builder(self.drive.scan(k))
        return [self._grids[k] for k in frames]


def build_segment(grids: DriveGrids, start: int, length: int = SEGMENT_LENGTH,
                  t0_index: int = T0_INDEX) -> dict[str, np.ndarray]:
    """The arrays of the segment of ``length`` frames from ``start`` (see the module docstring)."""
    drive, spec = grids.drive, grids.spec
    frames = range(start, start + length)
    poses = [grids.poses[k] for k in frames]
    t0_pose = poses[t0_index]
    occupied, visible = frames_to_common_frame(grids.grids(frames), poses, t0_pose, spec)
    arrays = {
        "ogm": occupied.astype(np.uint8),
        "visible": visible,
        "poses": np.stack([p.as_array() for p in poses]),
        "timestamps": drive.timestamps[start:start + length].astype(np.float64),
        "frames": np.arange(start, start + length, dtype=np.int64),
        "t0_index": np.int64(t0_index),
    }
    if drive.tracklets is not None:
        arrays["objects"] = np.stack([
            warp_to_frame(boxes_to_mask(grids.object_boxes(k), spec), spec, p, t0_pose, NEAREST)
            for k, p in zip(frames, poses)])
    return arrays


def vehicle_poses(sensor_poses: np.ndarray, extrinsic: Extrinsic) -> list[Pose2D]:
    """SE(2) poses of the vehicle frame from ``(T, 4, 4)`` ``T_world_sensor``."""
    return [extrinsic.vehicle_pose(T) for T in sensor_poses]


def box_in_vehicle(box: Box, extrinsic: Extrinsic) -> Box:
    """A box labelled in the sensor frame, in the vehicle frame."""
    R = extrinsic.rotation()
    x, y, z = R @ np.array([box.x, box.y, box.z]) + (extrinsic.x, extrinsic.y, extrinsic.z)
    heading = R @ np.array([math.cos(box.yaw), math.sin(box.yaw), 0.0])
    return replace(box, x=float(x), y=float(y), z=float(z),
                   yaw=math.atan2(heading[1], heading[0]))


def build_drive_segments(drive: KittiDrive, spec: GridSpec, config: PreprocessConfig,
                         out_dir: str | Path, length: int = SEGMENT_LENGTH, t0_index: int = T0_INDEX,
                         stride: int = SEGMENT_LENGTH, starts: Iterable[int] | None = None,
                         progress: bool = True) -> list[SegmentRecord]:
    """Write every segment of ``drive`` (or those starting at ``starts``) into ``out_dir``,
    skipping segments whose file already exists. Returns their manifest records."""
    if not 0 <= t0_index < length:
        raise ValueError(f"t0_index {t0_index} outside 0..{length - 1}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    starts = segment_starts(drive.num_frames, length, stride) if starts is None else sorted(starts)
    for s in starts:
        if not 0 <= s <= drive.num_frames - length:
            raise ValueError(f"segment start {s} does not leave {length} frames in {drive.path}")
    grids = DriveGrids(drive, spec, config)
    records = []
    for s in tqdm(starts, desc=drive.name, unit="segment", disable=not progress):
        record = SegmentRecord(file=segment_file_name(drive.name, s), drive=drive.name, start_frame=s)
        if not (out_dir / record.file).exists():
            write_segment(out_dir / record.file, build_segment(grids, s, length, t0_index))
        records.append(record)
    return records


# --- datasets -----------------------------------------------------------------------------------

def manifest_header(source: dict[str, Any], spec: GridSpec, config: PreprocessConfig,
                    farneback: FarnebackParams, length: int, t0_index: int) -> dict[str, Any]:
    return {"version": MANIFEST_VERSION, "source": source, "grid_spec": spec.to_dict(),
            "preprocess": config.to_dict(), "farneback": farneback.to_dict(),
            "segment_length": length, "t0_index": t0_index}


def read_dataset_manifest(out_dir: str | Path) -> dict[str, Any]:
    path = Path(out_dir) / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: dataset manifest missing") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    if manifest.get("version") != MANIFEST_VERSION:
        raise DatasetError(f"{path}: manifest version {manifest.get('version')!r}, this code reads "
                           f"version {MANIFEST_VERSION}")
    return manifest


def _existing_records(out_dir: Path, header: dict[str, Any]) -> list[SegmentRecord]:
    """Segments of an earlier run into ``out_dir``; refuses one made with other settings, whose
    segments could not be mixed with new ones."""
    if not (out_dir / MANIFEST_NAME).exists():
        return []
    old = read_dataset_manifest(out_dir)
    for key in ("grid_spec", "preprocess", "farneback", "segment_length", "t0_index"):
        if old.get(key) != header[key]:
            raise DatasetError(f"{out_dir / MANIFEST_NAME}: built with another {key} "
                               f"({old.get(key)} vs {header[key]}); write into a new folder")
    return [SegmentRecord.from_dict(d) for d in old.get("segments", [])]


def _existing_setups(out_dir: Path) -> dict[str, Any]:
    """The sensor setup of each drive an earlier run into ``out_dir`` recorded."""
    if not (out_dir / MANIFEST_NAME).exists():
        return {}
    return read_dataset_manifest(out_dir).get("sensor_setups", {})


def write_manifest(out_dir: Path, header: dict[str, Any], records: Iterable[SegmentRecord]) -> dict[str, Any]:
    """Write ``manifest.json`` (segments sorted by file, one entry per file) atomically."""
    unique = {r.file: r for r in records}
    manifest = dict(header, segments=[unique[f].to_dict() for f in sorted(unique)])
    write_text_whole(out_dir / MANIFEST_NAME,
                     json.dumps(manifest, indent=1, sort_keys=False) + "\n")
    return manifest


@dataclass(frozen=True)
class _Chunk:
    drive_dir: Path
    geometry: SensorGeometry | None
    starts: tuple[int, ...]
    config: PreprocessConfig        # the preprocessing of this drive's sensor setup


def _init_worker() -> None:
    # Worker processes already run in parallel; OpenCV's own threads would oversubscribe the cores.
    cv2.setNumThreads(1)


def _run_chunk(chunk: _Chunk, spec: GridSpec, out_dir: Path, length: int,
               t0_index: int) -> list[SegmentRecord]:
    drive = KittiDrive(chunk.drive_dir, chunk.geometry)
    return build_drive_segments(drive, spec, chunk.config, out_dir, length, t0_index,
                                starts=chunk.starts, progress=False)


def build_dataset(drive_dirs: list[Path], out_dir: str | Path, spec: GridSpec,
                  config: PreprocessConfig, source: dict[str, Any], stride: int = SEGMENT_LENGTH,
                  workers: int = 1, length: int = SEGMENT_LENGTH, t0_index: int = T0_INDEX,
                  geometry: SensorGeometry | None = None,
                  farneback: FarnebackParams = FarnebackParams(), progress: bool = True) -> dict[str, Any]:
    """Segments of every drive into ``out_dir`` with ``workers`` processes, then the manifest
    (merged with an earlier run's). Returns the manifest."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = manifest_header(source, spec, config, farneback, length, t0_index)
    records = _existing_records(out_dir, header)
    own = config.sensor_setup()
    setups = dict(_existing_setups(out_dir))
    chunks = []
    for d in drive_dirs:
        drive = KittiDrive(d, geometry)   # opened here too: format errors stop the run early
        setup = drive_sensor_setup(drive.path, own)
        if setups.get(drive.name, setup.to_dict()) != setup.to_dict():
            raise DatasetError(f"{out_dir / MANIFEST_NAME}: drive {drive.name} was built with "
                               "another sensor setup; write into a new folder")
        setups[drive.name] = setup.to_dict()
        drive_config = preprocess_for_setup(config, setup)
        center, width = drive.camera_fov()
        if config.camera_crop and (abs(center - config.fov_center_deg) > 1.0
                                   or abs(width - config.fov_width_deg) > 1.0):
            warnings.warn(f"{drive.path}: camera field of view from the calibration "
                          f"({center:.2f} +- {width / 2:.2f} deg) differs from the preprocessing "
                          f"configuration's ({config.fov_center_deg:.2f} +- {config.fov_width_deg / 2:.2f} "
                          "deg); the configuration is used", stacklevel=2)
        starts = segment_starts(drive.num_frames, length, stride)
        chunks += [_Chunk(drive.path, geometry, tuple(starts[i:i + _CHUNK]), drive_config)
                   for i in range(0, len(starts), _CHUNK)]
    if any(s != own.to_dict() for s in setups.values()):
        header["sensor_setups"] = dict(sorted(setups.items()))
    total = sum(len(c.starts) for c in chunks)
    with tqdm(total=total, desc="segments", unit="segment", disable=not progress) as bar:
        if workers <= 1:
            for c in chunks:
                records += _run_chunk(c, spec, out_dir, length, t0_index)
                bar.update(len(c.starts))
        else:
            # spawn, not fork: a forked child inherits OpenCV's thread pool in an undefined state
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
                futures = {pool.submit(_run_chunk, c, spec, out_dir, length, t0_index): c
                           for c in chunks}
                try:
                    for f in as_completed(futures):
                        records += f.result()
                        bar.update(len(futures[f].starts))
                except BaseException:
                    # finished segments stay on disk (a re-run skips them); queued work is dropped
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    return write_manifest(out_dir, header, records)
