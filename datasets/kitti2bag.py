"""``ogm-prepare kitti2bag``: KITTI raw drives as ROS 2 bags (MCAP or sqlite3), no ROS needed.

    ogm-prepare kitti2bag --root ROOT [--drive 0013 ...] [--date 2011_09_26] --out DIR
                          [--frames N] [--storage mcap|sqlite3] [--sensor-height 1.73]

One bag per drive, ``DIR/<date>_drive_<nnnn>``, holding what a car's recorder would (frame and
topic names in :class:`KittiBagConfig`):

* ``/kitti/velo/pointcloud``: each Velodyne scan as a ``sensor_msgs/PointCloud2`` (x, y, z,
  intensity float32) in ``velo_link``, stamped with the scan's timestamp;
* ``/tf``: ``odom -> base_link``, the OXTS pose (KITTI's IMU is the vehicle's reference frame),
  at each scan's stamp (the synced drive pairs packet ``i`` with scan ``i``); the world frame of
  :mod:`ogm_datasets.kitti` is the odometry frame;
* ``/tf_static``: ``base_link -> velo_link`` (``calib_imu_to_velo``, or ``--sensor-geometry``),
  ``base_link -> base_footprint`` (the road under the IMU, placed so that the Velodyne sits
  ``--sensor-height`` above it: KITTI's documented 1.73 m), and ``velo_link ->
  camera_color_left`` (rectified camera 2, optical axes);
* ``/kitti/oxts/odom``: the same pose as a ``nav_msgs/Odometry`` with OXTS's body velocities;
* ``/kitti/camera_color_left/camera_info``: camera 2's rectified ``P_rect_02`` and image size,
  whose field of view bounds the grids.

``ogm-predict --bag DIR/<drive>`` then replays it with its default topics and frames.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError, InputError
from ogm_infer.scan_to_grid import PreprocessConfig
from .bags import (CAMERA_INFO, ODOMETRY, POINTCLOUD2, STORAGES, TF_MESSAGE, BagError, header,
                   pointcloud2, quaternion_from_rotation, rosbags_modules, seconds_to_ns,
                   transform_stamped, typestore)
from .kitti import KittiDrive, SensorGeometry
from .prepare_args import select_kitti_drives

# OXTS packet fields: forward, leftward, upward velocity (m/s) and angular rates about them (rad/s).
OXTS_VELOCITY = slice(8, 11)
OXTS_ANGULAR_RATE = slice(20, 23)


@dataclass(frozen=True)
class KittiBagConfig(DictConfig):
    """Topics, frames and storage of a converted drive."""

    cloud_topic: str = "/kitti/velo/pointcloud"
    odom_topic: str = "/kitti/oxts/odom"
    camera_info_topic: str = "/kitti/camera_color_left/camera_info"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    sensor_frame: str = "velo_link"
    ground_frame: str = "base_footprint"
    camera_frame: str = "camera_color_left"
    sensor_height: float = PreprocessConfig().sensor_height
    storage: str = "mcap"

    def __post_init__(self) -> None:
        if self.storage not in STORAGES:
            raise ConfigError(f"storage must be one of {STORAGES}, got {self.storage!r}")
        if not self.sensor_height > 0:
            raise ConfigError(f"sensor_height must be positive, got {self.sensor_height}")


class Kitti2BagError(InputError):
    """Arguments of ``ogm-prepare kitti2bag`` that cannot describe a conversion."""


def camera_in_sensor(drive: KittiDrive) -> np.ndarray:
    """4x4 ``T_velo_cam2``: the rectified camera 2 frame in the Velodyne frame. ``P_rect_02 =
    K [I | t]``: camera 2 sits ``t = P[:, 3] / fx`` from rectified camera 0 (along its x)."""
    c = drive.calib
    R_rect = np.eye(4)
    R_rect[:3, :3] = c.R_rect_00
    shift = np.eye(4)
    shift[0, 3] = c.P_rect_02[0, 3] / c.P_rect_02[0, 0]
    return np.linalg.inv(shift @ R_rect @ c.T_cam_velo)


def write_kitti_bag(drive: KittiDrive, out: Path, config: KittiBagConfig = KittiBagConfig(),
                    frames: int | None = None, progress: bool = True) -> Path:
    """The bag of the first ``frames`` scans of ``drive`` (all by default) at ``out``."""
    rosbags = rosbags_modules()
    ts = typestore()
    n = drive.num_frames if frames is None else min(frames, drive.num_frames)
    if out.exists():
        raise BagError(f"{out}: exists; remove it or choose another --out")
    T_world_imu = drive.imu_poses_matrix()
    T_imu_velo = np.linalg.inv(drive.geometry.matrix())
    # The footprint lies sensor_height below the Velodyne, under the IMU.
    T_imu_ground = np.eye(4)
    T_imu_ground[2, 3] = T_imu_velo[2, 3] - config.sensor_height
    stamps = [seconds_to_ns(float(t)) for t in drive.timestamps[:n]]
    c = config
    plugin = {"mcap": rosbags.rosbag2.StoragePlugin.MCAP,
              "sqlite3": rosbags.rosbag2.StoragePlugin.SQLITE3}[c.storage]
    try:
        TFMessage = ts.types[TF_MESSAGE]
        with rosbags.rosbag2.Writer(out, version=9, storage_plugin=plugin) as w:
            conns = {topic: w.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in (
                (c.tf_static_topic, TF_MESSAGE), (c.camera_info_topic, CAMERA_INFO),
                (c.tf_topic, TF_MESSAGE), (c.odom_topic, ODOMETRY), (c.cloud_topic, POINTCLOUD2))}

            def write(topic: str, msg, ns: int) -> None:
                w.write(conns[topic], ns, ts.serialize_cdr(msg, msg.__msgtype__))

            t0 = stamps[0]
            write(c.tf_static_topic, TFMessage(transforms=[
                transform_stamped(ts, T_imu_velo, c.base_frame, c.sensor_frame, t0),
                transform_stamped(ts, T_imu_ground, c.base_frame, c.ground_frame, t0),
                transform_stamped(ts, camera_in_sensor(drive), c.sensor_frame, c.camera_frame, t0)]), t0)
            write(c.camera_info_topic, _camera_info(ts, drive, t0, c.camera_frame), t0)
            for i in tqdm(range(n), desc=f"kitti2bag {drive.name}", unit="scan", disable=not progress):
                ns = stamps[i]
                write(c.tf_topic, TFMessage(transforms=[
                    transform_stamped(ts, T_world_imu[i], c.odom_frame, c.base_frame, ns)]), ns)
                write(c.odom_topic, _odometry(ts, T_world_imu[i], drive.oxts[i], ns, c), ns)
                write(c.cloud_topic, pointcloud2(ts, drive.scan(i), ns, c.sensor_frame), ns)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)   # no half bag that a re-run would refuse
        raise
    return out


def _camera_info(ts, drive: KittiDrive, ns: int, frame: str):
    P = drive.calib.P_rect_02
    width, height = drive.calib.S_rect_02
    return ts.types[CAMERA_INFO](
        header=header(ts, ns, frame), height=int(height), width=int(width),
        distortion_model="plumb_bob", d=np.zeros(5), k=P[:, :3].reshape(-1).copy(),
        r=np.eye(3).reshape(-1), p=P.reshape(-1).copy(), binning_x=0, binning_y=0,
        roi=ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False))


def _odometry(ts, T: np.ndarray, packet: np.ndarray, ns: int, c: KittiBagConfig):
    g = ts.types
    q = quaternion_from_rotation(T[:3, :3])
    v, w = packet[OXTS_VELOCITY], packet[OXTS_ANGULAR_RATE]
    return g[ODOMETRY](
        header=header(ts, ns, c.odom_frame), child_frame_id=c.base_frame,
        pose=g["geometry_msgs/msg/PoseWithCovariance"](
            pose=g["geometry_msgs/msg/Pose"](
                position=g["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]),
                                                      z=float(T[2, 3])),
                orientation=g["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                              z=float(q[2]), w=float(q[3]))),
            covariance=np.zeros(36)),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](
            twist=g["geometry_msgs/msg/Twist"](
                linear=g["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2])),
                angular=g["geometry_msgs/msg/Vector3"](x=float(w[0]), y=float(w[1]), z=float(w[2]))),
            covariance=np.zeros(36)))


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = KittiBagConfig()
    p = subparsers.add_parser("kitti2bag", help="KITTI raw drives -> ROS 2 bags (MCAP)",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True, help="folder holding the <date> folders")
    p.add_argument("--drive", action="append", metavar="DRIVE",
                   help="drive number (0013) or folder name; repeat for several; default: every drive")
    p.add_argument("--date", help="only drives of this date (2011_09_26)")
    p.add_argument("--out", type=Path, required=True, help="folder for the bags, one per drive")
    p.add_argument("--frames", type=int, help="only the first N scans of each drive")
    p.add_argument("--storage", choices=STORAGES, default=defaults.storage,
                   help="rosbag2 storage (default %(default)s)")
    p.add_argument("--sensor-height", type=float, default=defaults.sensor_height,
                   help="the Velodyne above the road, for the base_footprint frame "
                        "(default %(default)s m, KITTI's setup)")
    p.add_argument("--sensor-geometry", type=Path, metavar="JSON",
                   help="SensorGeometry JSON replacing the drives' IMU-to-lidar calibration and "
                        "camera field of view (other cars in KITTI's layout)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.frames is not None and args.frames < 1:
        raise Kitti2BagError(f"--frames must be at least 1, got {args.frames}")
    config = KittiBagConfig(storage=args.storage, sensor_height=args.sensor_height)
    geometry = None
    if args.sensor_geometry is not None:
        try:
            geometry = SensorGeometry.from_dict(json.loads(args.sensor_geometry.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise Kitti2BagError(f"{args.sensor_geometry}: cannot read the sensor geometry: {e}") from None
    drives = select_kitti_drives(args.root, args.date, args.drive)
    rosbags_modules()   # a missing [ros] extra fails before any folder is made
    args.out.mkdir(parents=True, exist_ok=True)
    for d in drives:
        drive = KittiDrive(d, geometry)
        out = write_kitti_bag(drive, args.out / drive.name, config, args.frames,
                              progress=not args.no_progress)
        print(f"{drive.name}: {min(args.frames or drive.num_frames, drive.num_frames)} scans -> "
              f"{out} ({config.storage}); next: ogm-predict --bag {out} --out OUT")
    return 0
