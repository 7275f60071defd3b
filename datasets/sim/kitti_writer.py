"""Write a simulated drive in KITTI raw's layout, readable by :mod:`ogm_datasets.kitti`::

    <root>/<date>/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/velodyne_points/data/<10 digits>.bin
    <root>/<date>/<date>_drive_<nnnn>_sync/velodyne_points/timestamps{,_start,_end}.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/oxts/data/<10 digits>.txt, timestamps.txt,
        dataformat.txt
    <root>/<date>/<date>_drive_<nnnn>_sync/tracklet_labels.xml

OXTS packets are the inverse of the devkit's pose conversion: positions go through the inverse
Mercator projection with the scale of the first packet's latitude, orientations are the
roll/pitch/yaw of ``Rz(yaw) Ry(pitch) Rx(roll)``. Velocities, accelerations (with gravity, as
the unit measures them) and angular rates come from finite differences of the IMU pose.
"""

from __future__ import annotations

import math
from datetime import datetime, timezone
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from ..files import write_text_whole
from ..kitti import EARTH_RADIUS_M
from ..tracklets import Tracklet
from .ego import rpy_from_matrix
from .kitti_calib import CALIB_CAM_TO_CAM, CALIB_IMU_TO_VELO, CALIB_VELO_TO_CAM, OXTS_DATAFORMAT

GRAVITY = 9.81


def kitti_T_velo_imu() -> np.ndarray:
    """``T_velo_imu`` exactly as the reader parses it from :data:`CALIB_IMU_TO_VELO`."""
    entries = dict(line.split(":", 1) for line in CALIB_IMU_TO_VELO.splitlines() if ":" in line)
    T = np.eye(4)
    T[:3, :3] = np.array([float(v) for v in entries["R"].split()]).reshape(3, 3)
    T[:3, 3] = [float(v) for v in entries["T"].split()]
    return T


def write_calib(date_dir: Path) -> None:
    """The date folder's three calibration files. Every drive's worker writes them, while the
    parent may be reading them to segment a finished drive: each file is written whole under a
    name of its own and renamed over the old one (:func:`~ogm_datasets.files.write_text_whole`),
    and left alone when it is current."""
    date_dir.mkdir(parents=True, exist_ok=True)
    for name, text in (("calib_cam_to_cam.txt", CALIB_CAM_TO_CAM),
                       ("calib_imu_to_velo.txt", CALIB_IMU_TO_VELO),
                       ("calib_velo_to_cam.txt", CALIB_VELO_TO_CAM)):
        path = date_dir / name
        if not (path.is_file() and path.read_text() == text):
            write_text_whole(path, text)


def format_timestamp(t: float) -> str:
    """Seconds since the Unix epoch (UTC) as KITTI's ``YYYY-MM-DD HH:MM:SS.fffffffff``."""
    ns = int(round(t * 1e9))
    sec, frac = divmod(ns, 1_000_000_000)
    return datetime.fromtimestamp(sec, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S") + f".{frac:09d}"


def write_timestamps(path: Path, times: np.ndarray) -> None:
    path.write_text("".join(format_timestamp(float(t)) + "\n" for t in times))


def oxts_packets(T_imu: np.ndarray, T_before: np.ndarray, T_after: np.ndarray, dt: float,
                 lat0: float, lon0: float, alt0: float) -> np.ndarray:
    """``(n, 30)`` packets for IMU poses ``T_imu (n, 4, 4)`` (world frame with the first IMU at
    the origin), given the poses ``dt`` seconds before and after each (for the derivatives).
    The first packet lies at ``lat0, lon0, alt0``."""
    scale = math.cos(math.radians(lat0))
    mx0 = scale * lon0 * math.pi * EARTH_RADIUS_M / 180.0
    my0 = scale * EARTH_RADIUS_M * math.log(math.tan((90.0 + lat0) * math.pi / 360.0))
    t = T_imu[:, :3, 3]
    lon = (mx0 + t[:, 0]) * 180.0 / (math.pi * EARTH_RADIUS_M * scale)
    lat = 360.0 / math.pi * np.arctan(np.exp((my0 + t[:, 1]) / (scale * EARTH_RADIUS_M))) - 90.0
    alt = alt0 + t[:, 2]
    R = T_imu[:, :3, :3]
    roll, pitch, yaw = rpy_from_matrix(R)

    p_b, p_a = T_before[:, :3, 3], T_after[:, :3, 3]
    vel = (p_a - p_b) / (2 * dt)
    acc = (p_a - 2 * t + p_b) / dt ** 2 + np.array([0.0, 0.0, GRAVITY])
    c, s = np.cos(yaw), np.sin(yaw)

    def level(v: np.ndarray) -> np.ndarray:     # world -> heading-aligned, earth-level frame
        return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], -1)

    def body(v: np.ndarray) -> np.ndarray:
        return np.einsum("nji,nj->ni", R, v)

    W = np.einsum("nji,njk->nik", R, (T_after[:, :3, :3] - T_before[:, :3, :3]) / (2 * dt))
    w_body = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    w_world = np.einsum("nij,nj->ni", R, w_body)
    vl, ab, al, wl = level(vel), body(acc), level(acc), level(w_world)
    n = len(T_imu)
    status = np.tile([0.15, 0.03, 4, 8, 4, 4, 0], (n, 1))
    return np.column_stack([lat, lon, alt, roll, pitch, yaw, vel[:, 1], vel[:, 0], vl[:, 0],
                            vl[:, 1], vl[:, 2], ab, al, w_body, wl, status])


def _oxts_line(p: np.ndarray) -> str:
    # Latitude and longitude to 1e-14 degrees (nanometres), the rest to 1e-12: the devkit
    # conversion must give back the simulated poses, not just KITTI's 1e-11.
    head = [f"{p[0]:.14f}", f"{p[1]:.14f}", f"{p[2]:.10f}"]
    body = [f"{v:.12f}" for v in p[3:25]]
    tail = [str(int(v)) for v in p[25:]]
    return " ".join(head + body + tail) + "\n"


def tracklets_xml(records: list[Tracklet]) -> str:
    """The devkit's boost-serialisation XML (class ids on the first item of each kind only)."""
    out = ['<?xml version="1.0" encoding="UTF-8" standalone="yes" ?>',
           "<!DOCTYPE boost_serialization>",
           '<boost_serialization signature="serialization::archive" version="9">',
           '<tracklets class_id="0" tracking_level="0" version="0">',
           f"\t<count>{len(records)}</count>", "\t<item_version>1</item_version>"]
    for n, r in enumerate(records):
        out.append('\t<item class_id="1" tracking_level="0" version="1">' if n == 0 else "\t<item>")
        out += [f"\t\t<objectType>{escape(r.object_type)}</objectType>",
                f"\t\t<h>{r.height:.6f}</h>", f"\t\t<w>{r.width:.6f}</w>", f"\t\t<l>{r.length:.6f}</l>",
                f"\t\t<first_frame>{r.first_frame}</first_frame>",
                '\t\t<poses class_id="2" tracking_level="0" version="0">' if n == 0 else "\t\t<poses>",
                f"\t\t\t<count>{len(r.poses)}</count>", "\t\t\t<item_version>2</item_version>"]
        for k, (pose, trunc, occ) in enumerate(zip(r.poses, r.truncation, r.occlusion)):
            first = n == 0 and k == 0
            out.append('\t\t\t<item class_id="3" tracking_level="0" version="2">' if first
                       else "\t\t\t<item>")
            out += [f"\t\t\t\t<{tag}>{v:.6f}</{tag}>" for tag, v in
                    zip(("tx", "ty", "tz", "rx", "ry", "rz"), pose)]
            out += ["\t\t\t\t<state>1</state>", f"\t\t\t\t<occlusion>{int(occ)}</occlusion>",
                    "\t\t\t\t<occlusion_kf>0</occlusion_kf>",
                    f"\t\t\t\t<truncation>{int(trunc)}</truncation>",
                    "\t\t\t\t<amt_occlusion>-1</amt_occlusion>",
                    "\t\t\t\t<amt_occlusion_kf>-1</amt_occlusion_kf>",
                    "\t\t\t\t<amt_border_l>-1</amt_border_l>",
                    "\t\t\t\t<amt_border_r>-1</amt_border_r>",
                    "\t\t\t\t<amt_border_kf>-1</amt_border_kf>", "\t\t\t</item>"]
        out += ["\t\t</poses>", "\t\t<finished>1</finished>", "\t</item>"]
    out += ["</tracklets>", "</boost_serialization>", ""]
    return "\n".join(out)


class DriveWriter:
    """Writes one drive frame by frame (scans are large: nothing is kept in memory)."""

    def __init__(self, root: Path, date: str, drive: int) -> None:
        self.date_dir = Path(root) / date
        self.path = self.date_dir / f"{date}_drive_{drive:04d}_sync"
        self.velo = self.path / "velodyne_points"
        self.oxts = self.path / "oxts"
        for d in (self.velo / "data", self.oxts / "data"):
            d.mkdir(parents=True, exist_ok=True)
        write_calib(self.date_dir)

    def own_calibration(self, T_velo_imu: np.ndarray) -> None:
        """This drive's own IMU-to-lidar calibration (another mount than KITTI's), in the drive
        folder, where :class:`ogm_datasets.kitti.KittiDrive` reads it before the date's."""
        R, t = T_velo_imu[:3, :3], T_velo_imu[:3, 3]
        (self.path / "calib_imu_to_velo.txt").write_text(
            "calib_time: simulated\n"
            f"R: {' '.join(f'{v:.12e}' for v in R.reshape(-1))}\n"
            f"T: {' '.join(f'{v:.12e}' for v in t)}\n")

    def scan(self, frame: int, points: np.ndarray) -> None:
        np.ascontiguousarray(points, dtype="<f4").tofile(self.velo / "data" / f"{frame:010d}.bin")

    def finish(self, frame_times: np.ndarray, half_turn: float, packets: np.ndarray,
               tracklets: list[Tracklet]) -> None:
        write_timestamps(self.velo / "timestamps.txt", frame_times)
        write_timestamps(self.velo / "timestamps_start.txt", frame_times - half_turn)
        write_timestamps(self.velo / "timestamps_end.txt", frame_times + half_turn)
        write_timestamps(self.oxts / "timestamps.txt", frame_times)
        (self.oxts / "dataformat.txt").write_text(OXTS_DATAFORMAT)
        for i, p in enumerate(packets):
            (self.oxts / "data" / f"{i:010d}.txt").write_text(_oxts_line(p))
        (self.path / "tracklet_labels.xml").write_text(tracklets_xml(tracklets))
