"""KITTI raw reader: Velodyne scans, OXTS poses, calibration, timestamps and tracklets.

A drive is read as KITTI ships it::

    <root>/<date>/calib_imu_to_velo.txt, calib_velo_to_cam.txt, calib_cam_to_cam.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/velodyne_points/data/<10 digits>.bin
    <root>/<date>/<date>_drive_<nnnn>_sync/velodyne_points/timestamps.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/oxts/data/<10 digits>.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/tracklet_labels.xml        (optional)
    <root>/<date>/<date>_drive_<nnnn>_sync/calib_imu_to_velo.txt      (optional: the drive's
        own lidar mount, replacing the date's; simulated sensor mixes write it)

Poses follow :mod:`ogm_infer.geometry`: the world frame is the devkit's Mercator frame (x east,
y north, z up) shifted so that the first frame's IMU is at the origin, not rotated; the poses
returned by :meth:`KittiDrive.poses` are the Velodyne's, ``T_world_velo = T_world_imu @
inv(T_velo_imu)``. Every malformed input raises :class:`KittiFormatError` naming the file.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import FormatError
from ogm_infer.geometry import Pose2D
from .tracklets import Box, Tracklet, TrackletFormatError, boxes_at_frame, parse_tracklets

EARTH_RADIUS_M = 6378137.0
OXTS_FIELDS = 30
DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")


class KittiFormatError(FormatError):
    """A KITTI file or folder is missing or malformed; the message names the file."""


# --- calibration --------------------------------------------------------------------------------

def read_calib_file(path: Path) -> dict[str, str]:
    """``key: values`` lines of a KITTI calibration file, values kept as text."""
    if not path.is_file():
        raise KittiFormatError(f"{path}: calibration file missing")
    out: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise KittiFormatError(f"{path}:{n}: expected 'key: values', got {line!r}")
        out[key.strip()] = value.strip()
    return out


def _calib_values(entries: dict[str, str], key: str, count: int, path: Path) -> np.ndarray:
    if key not in entries:
        raise KittiFormatError(f"{path}: entry {key!r} missing")
    try:
        values = np.array([float(v) for v in entries[key].split()], dtype=np.float64)
    except ValueError as e:
        raise KittiFormatError(f"{path}: entry {key!r} is not numeric ({e})") from None
    if values.size != count or not np.all(np.isfinite(values)):
        raise KittiFormatError(f"{path}: entry {key!r} needs {count} finite values, got {values.size}")
    return values


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass(frozen=True, eq=False)
class KittiCalib:
    """The calibration a drive needs. ``T_a_b`` maps frame ``b`` into frame ``a``; ``T_cam_velo``
    is into the unrectified camera 0, ``R_rect_00`` rectifies it, ``P_rect_02`` projects
    rectified coordinates into camera 2 (the left colour camera), ``S_rect_02`` is that image's
    (width, height) in pixels."""

    T_velo_imu: np.ndarray
    T_cam_velo: np.ndarray
    R_rect_00: np.ndarray
    P_rect_02: np.ndarray
    S_rect_02: tuple[float, float]

    @classmethod
    def from_date_dir(cls, date_dir: Path) -> "KittiCalib":
        p_imu = date_dir / "calib_imu_to_velo.txt"
        p_velo = date_dir / "calib_velo_to_cam.txt"
        p_cam = date_dir / "calib_cam_to_cam.txt"
        imu, velo, cam = read_calib_file(p_imu), read_calib_file(p_velo), read_calib_file(p_cam)
        T_velo_imu = _rigid(_calib_values(imu, "R", 9, p_imu).reshape(3, 3),
                            _calib_values(imu, "T", 3, p_imu))
        T_cam_velo = _rigid(_calib_values(velo, "R", 9, p_velo).reshape(3, 3),
                            _calib_values(velo, "T", 3, p_velo))
        size = _calib_values(cam, "S_rect_02", 2, p_cam)
        if not np.all(size > 0):
            raise KittiFormatError(f"{p_cam}: S_rect_02 must be a positive image size, got {size}")
        return cls(T_velo_imu=T_velo_imu, T_cam_velo=T_cam_velo,
                   R_rect_00=_calib_values(cam, "R_rect_00", 9, p_cam).reshape(3, 3),
                   P_rect_02=_calib_values(cam, "P_rect_02", 12, p_cam).reshape(3, 4),
                   S_rect_02=(float(size[0]), float(size[1])))

    def camera_fov(self) -> tuple[float, float]:
        """Horizontal field of view of camera 2 in the Velodyne frame: ``(center_deg, width_deg)``,
        azimuths counter-clockwise from the Velodyne's +x (forward) axis.

        The image's left and right outer pixel edges are back-projected through ``P_rect_02``
        into rays in the rectified frame, rotated into the Velodyne frame and their azimuths on
        the Velodyne's xy plane taken. The camera sits a few decimetres from the lidar; at grid
        ranges that offset moves the edges by well under a cell, so the FOV is a pure angle."""
        P = self.P_rect_02
        R_velo_rect = np.linalg.inv(self.R_rect_00 @ self.T_cam_velo[:3, :3])
        return horizontal_fov(P[0, 0], P[0, 2], self.S_rect_02[0], R_velo_rect)


def horizontal_fov(fx: float, cx: float, width: float, R_sensor_cam: np.ndarray) -> tuple[float, float]:
    """``(center_deg, width_deg)`` in a sensor frame of a pinhole camera (optical frame: z
    forward, x right, y down; focal length ``fx`` and principal point ``cx`` in pixels, image
    ``width`` pixels) whose rotation into the sensor frame is ``R_sensor_cam``: the image's outer
    pixel edges back-projected and their azimuths taken on the sensor's xy plane."""
    azimuths = []
    for u in (-0.5, width - 0.5):
        ray_cam = np.array([(u - cx) / fx, 0.0, 1.0])
        d = np.asarray(R_sensor_cam, dtype=np.float64) @ ray_cam
        azimuths.append(math.degrees(math.atan2(d[1], d[0])))
    left, right = azimuths[0], azimuths[1]  # image column 0 looks left (+y in the sensor frame)
    return (0.5 * (left + right), left - right)


@dataclass(frozen=True)
class SensorGeometry(DictConfig):
    """Sensor extrinsics replacing a drive's calibration files, for recordings from other cars
    written in KITTI's layout. ``T_velo_imu`` is row-major 4x4 (the pose source's frame into the
    lidar frame); the camera field of view is in the lidar frame, degrees. By default a drive
    uses its own KITTI calibration (:meth:`from_calib`)."""

    T_velo_imu: tuple[float, ...]
    fov_center_deg: float
    fov_width_deg: float

    def __post_init__(self) -> None:
        T = np.asarray(self.T_velo_imu, dtype=np.float64)
        if T.size != 16 or not np.all(np.isfinite(T)):
            raise ValueError(f"SensorGeometry.T_velo_imu needs 16 finite values, got {T.size}")
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.allclose(T[3], [0, 0, 0, 1])):
            raise ValueError("SensorGeometry.T_velo_imu must be a rigid transform")
        if not 0.0 < self.fov_width_deg <= 360.0:
            raise ValueError(f"SensorGeometry.fov_width_deg must be in (0, 360], got {self.fov_width_deg}")

    @classmethod
    def from_calib(cls, calib: KittiCalib) -> "SensorGeometry":
        center, width = calib.camera_fov()
        return cls(T_velo_imu=tuple(float(v) for v in calib.T_velo_imu.reshape(-1)),
                   fov_center_deg=center, fov_width_deg=width)

    def matrix(self) -> np.ndarray:
        return np.asarray(self.T_velo_imu, dtype=np.float64).reshape(4, 4)

# --- OXTS -> poses ------------------------------------------------------------------------------


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def oxts_to_imu_poses(packets: np.ndarray) -> np.ndarray:
    """``(T, 4, 4)`` ``T_world_imu`` from ``(T, 30)`` OXTS packets, the devkit's method.

    Mercator projection with the scale of the *first* packet's latitude, rotation
    ``Rz(yaw) Ry(pitch) Rx(roll)``; then shifted (not rotated) so the first IMU is at the origin,
    which keeps the world axes east/north/up (see :mod:`ogm_infer.geometry`)."""
    packets = np.asarray(packets, dtype=np.float64)
    if packets.ndim != 2 or packets.shape[1] < 6 or packets.shape[0] == 0:
        raise ValueError(f"OXTS packets must be (T, 30), got {packets.shape}")
    lat, lon, alt = packets[:, 0], packets[:, 1], packets[:, 2]
    roll, pitch, yaw = packets[:, 3], packets[:, 4], packets[:, 5]
    scale = math.cos(math.radians(lat[0]))
    t = np.stack([scale * lon * math.pi * EARTH_RADIUS_M / 180.0,
                  scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * math.pi / 360.0)),
                  alt], axis=-1)
    T = np.tile(np.eye(4), (len(packets), 1, 1))
    T[:, :3, :3] = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
    T[:, :3, 3] = t - t[0]
    return T


def read_oxts_file(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise KittiFormatError(f"{path}: OXTS packet file missing") from None
    fields = text.split()
    if len(fields) != OXTS_FIELDS:
        raise KittiFormatError(f"{path}: OXTS line needs {OXTS_FIELDS} values, got {len(fields)}")
    try:
        values = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError as e:
        raise KittiFormatError(f"{path}: OXTS line is not numeric ({e})") from None
    if not np.all(np.isfinite(values[:6])):
        raise KittiFormatError(f"{path}: OXTS position or orientation is not finite")
    return values


# --- timestamps ---------------------------------------------------------------------------------

def parse_timestamp(text: str) -> float:
    """KITTI's ``YYYY-MM-DD HH:MM:SS.fffffffff`` (UTC) as float64 seconds since the Unix epoch.
    The fraction is added separately: ``datetime`` keeps only microseconds."""
    head, _, frac = text.strip().partition(".")
    whole = datetime.strptime(head, "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc)
    if frac and not frac.isdigit():
        raise ValueError(f"bad fractional seconds {frac!r}")
    return whole.timestamp() + (float("0." + frac) if frac else 0.0)


def read_timestamps(path: Path) -> np.ndarray:
    if not path.is_file():
        raise KittiFormatError(f"{path}: timestamps file missing")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    out = np.empty(len(lines), dtype=np.float64)
    for n, line in enumerate(lines):
        try:
            out[n] = parse_timestamp(line)
        except ValueError as e:
            raise KittiFormatError(f"{path}:{n + 1}: bad timestamp {line!r} ({e})") from None
    return out


# --- scans --------------------------------------------------------------------------------------

def read_velodyne_bin(path: Path) -> np.ndarray:
    """``(N, 4)`` float32 x, y, z, reflectance from a Velodyne ``.bin`` file."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise KittiFormatError(f"{path}: Velodyne scan missing") from None
    if size % 16:
        raise KittiFormatError(f"{path}: size {size} bytes is not a multiple of 16 "
                               "(4 float32 per point): truncated or not a Velodyne scan")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    bad = ~np.isfinite(points)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise KittiFormatError(f"{path}: {rows.size} points with NaN or infinite values "
                               f"(first at point {rows[0]})")
    return points.astype(np.float32, copy=False)


# --- thinned drives ----------------------------------------------------------------------------

# The record ``ogm-prepare thin`` leaves in a drive it thinned (``ogm_datasets.thin``).
THIN_RECORD = "thin.json"
THIN_KEYS = ("rings", "every", "lasers")


def read_thin_record(drive_dir: Path) -> dict | None:
    """What of its scans a thinned drive kept (``rings``, ``every``, ``lasers``); None for a
    drive as recorded."""
    path = Path(drive_dir) / THIN_RECORD
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise KittiFormatError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(record, dict) or any(k not in record for k in THIN_KEYS):
        raise KittiFormatError(f"{path}: a thin record holds {list(THIN_KEYS)}")
    return record


# --- drives -------------------------------------------------------------------------------------

def _numbered_files(folder: Path, suffix: str) -> list[Path]:
    if not folder.is_dir():
        raise KittiFormatError(f"{folder}: folder missing")
    files = sorted(folder.glob(f"*{suffix}"))
    for i, f in enumerate(files):
        if f.stem != f"{i:010d}":
            raise KittiFormatError(f"{folder}: frame files must be numbered 0000000000{suffix} upwards "
                                   f"without gaps; expected {i:010d}{suffix}, found {f.name}")
    if not files:
        raise KittiFormatError(f"{folder}: no {suffix} files")
    return files


class KittiDrive:
    """One ``<date>_drive_<nnnn>_sync`` folder. Scans are read on demand; OXTS, timestamps and
    calibration when the drive is opened, so format errors surface early."""

    def __init__(self, drive_dir: str | Path, geometry: SensorGeometry | None = None) -> None:
        self.path = Path(drive_dir)
        if not self.path.is_dir():
            raise KittiFormatError(f"{self.path}: drive folder missing")
        self.calib = KittiCalib.from_date_dir(self.path.parent)
        own = self.path / "calib_imu_to_velo.txt"
        if own.is_file():   # a drive of its own mount (the simulator's sensor mixes)
            entries = read_calib_file(own)
            self.calib = replace(self.calib, T_velo_imu=_rigid(
                _calib_values(entries, "R", 9, own).reshape(3, 3), _calib_values(entries, "T", 3, own)))
        self.geometry = geometry if geometry is not None else SensorGeometry.from_calib(self.calib)
        self._scans = _numbered_files(self.path / "velodyne_points" / "data", ".bin")
        ts_path = self.path / "velodyne_points" / "timestamps.txt"
        self.timestamps = read_timestamps(ts_path)
        if len(self.timestamps) != self.num_frames:
            raise KittiFormatError(f"{ts_path}: {len(self.timestamps)} timestamps for "
                                   f"{self.num_frames} Velodyne scans")
        oxts = _numbered_files(self.path / "oxts" / "data", ".txt")
        if len(oxts) != self.num_frames:
            raise KittiFormatError(f"{self.path / 'oxts' / 'data'}: {len(oxts)} OXTS packets for "
                                   f"{self.num_frames} Velodyne scans")
        self.oxts = np.stack([read_oxts_file(p) for p in oxts])
        self.tracklets: list[Tracklet] | None = self._read_tracklets(self.path / "tracklet_labels.xml")

    def _read_tracklets(self, path: Path) -> list[Tracklet] | None:
        if not path.is_file():
            return None
        try:
            tracklets = parse_tracklets(path)
        except TrackletFormatError as e:
            raise KittiFormatError(str(e)) from e
        for n, t in enumerate(tracklets):
            if t.last_frame >= self.num_frames:
                raise KittiFormatError(f"{path}: tracklet {n} runs to frame {t.last_frame} but the "
                                       f"drive has {self.num_frames} frames")
        return tracklets

    @classmethod
    def open(cls, root: str | Path, date: str, drive: str | int,
             geometry: SensorGeometry | None = None) -> "KittiDrive":
        """``drive`` is the 4-digit number (``"0013"`` or ``13``)."""
        name = f"{date}_drive_{int(drive):04d}_sync"
        return cls(Path(root) / date / name, geometry)

    @property
    def name(self) -> str:
        """``<date>_drive_<nnnn>`` (without ``_sync``)."""
        return self.path.name.removesuffix("_sync")

    @property
    def num_frames(self) -> int:
        return len(self._scans)

    def scan(self, i: int) -> np.ndarray:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} outside 0..{self.num_frames - 1} of {self.path}")
        return read_velodyne_bin(self._scans[i])

    def imu_poses_matrix(self) -> np.ndarray:
        """``(T, 4, 4)`` ``T_world_imu``."""
        return oxts_to_imu_poses(self.oxts)

    def poses_matrix(self) -> np.ndarray:
        """``(T, 4, 4)`` ``T_world_velo = T_world_imu @ inv(T_velo_imu)``."""
        return self.imu_poses_matrix() @ np.linalg.inv(self.geometry.matrix())

    def poses(self) -> list[Pose2D]:
        """SE(2) Velodyne poses in the world frame (see :mod:`ogm_infer.geometry`)."""
        return [Pose2D.from_matrix4(T) for T in self.poses_matrix()]

    def camera_fov(self) -> tuple[float, float]:
        """``(center_deg, width_deg)`` of the front camera in the Velodyne frame."""
        return (self.geometry.fov_center_deg, self.geometry.fov_width_deg)

    def object_boxes(self, i: int) -> list[Box]:
        """Labelled boxes at frame ``i`` in that frame's Velodyne frame; empty without labels."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} outside 0..{self.num_frames - 1} of {self.path}")
        return boxes_at_frame(self.tracklets, i) if self.tracklets is not None else []


def find_drives(root: str | Path, date: str | None = None) -> list[Path]:
    """Every ``<root>/<date>/<date>_drive_<nnnn>_sync`` folder, sorted; only ``date`` if given."""
    root = Path(root)
    if not root.is_dir():
        raise KittiFormatError(f"{root}: KITTI root folder missing")
    dates = [root / date] if date else sorted(p for p in root.iterdir() if p.is_dir())
    drives = []
    for d in dates:
        if not d.is_dir():
            raise KittiFormatError(f"{d}: date folder missing")
        drives += [p for p in sorted(d.iterdir())
                   if p.is_dir() and (m := DRIVE_RE.match(p.name)) and m.group(1) == d.name]
    return drives
