import math

import numpy as np
import pytest

from kitti_copy import copy_drive
from ogm_datasets.kitti import (KittiDrive, KittiFormatError, SensorGeometry, find_drives,
                             oxts_to_imu_poses, parse_timestamp, read_timestamps)


@pytest.fixture(scope="module")
def drive(kitti_root):
    return KittiDrive.open(kitti_root, "2011_09_26", "0013")


def test_reads_the_sample(drive, kitti_root):
    assert find_drives(kitti_root) == [drive.path]
    assert drive.num_frames == 64 and drive.name == "2011_09_26_drive_0013"
    scan = drive.scan(0)
    assert scan.dtype == np.float32 and scan.ndim == 2 and scan.shape[1] == 4
    raw = (drive.path / "velodyne_points" / "data" / "0000000000.bin").read_bytes()
    assert scan.tobytes() == raw                       # bit-exact round trip
    assert 70_000 < len(scan) < 130_000
    assert drive.tracklets is None and drive.object_boxes(5) == []
    with pytest.raises(IndexError):
        drive.scan(64)


def test_timestamps_are_10hz_seconds(drive):
    ts = drive.timestamps
    assert ts.dtype == np.float64 and ts.shape == (64,)
    assert parse_timestamp("2011-09-26 13:10:51.158069617") == pytest.approx(ts[0], abs=1e-6)
    assert parse_timestamp("1970-01-01 00:00:01.5") == 1.5
    dt = np.diff(ts)
    assert np.all(dt > 0.09) and np.all(dt < 0.12)


def test_car_moves_about_1_2_m_per_frame_straight_ahead(drive):
    poses = np.array([p.as_array() for p in drive.poses()])
    step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    assert 1.05 < step.mean() < 1.3 and step[:5].mean() == pytest.approx(1.22, abs=0.04)
    # speed from the Mercator positions agrees with the OXTS forward velocity (vf, field 8);
    # positions are sampled at the OXTS times, which jitter against the Velodyne's
    speed = step / np.diff(read_timestamps(drive.path / "oxts" / "timestamps.txt"))
    vf = 0.5 * (drive.oxts[1:, 8] + drive.oxts[:-1, 8])
    assert np.median(np.abs(speed / vf - 1.0)) < 0.02
    assert 40 < 3.6 * vf[0] < 45                      # about 42 km/h at the start
    # the car drives along its own heading: yaw is counter-clockwise from east, as the motion
    heading = np.arctan2(np.diff(poses[:, 1]), np.diff(poses[:, 0]))
    assert np.degrees(np.abs(np.angle(np.exp(1j * (heading - poses[1:, 2]))))).max() < 3.0
    yaw = np.degrees(poses[:, 2])
    assert abs(yaw[-1] - yaw[0]) < 1.0 and np.ptp(yaw) < 5.0


def test_world_frame_is_shifted_not_rotated(drive):
    T_imu = drive.imu_poses_matrix()
    assert np.allclose(T_imu[0, :3, 3], 0.0)
    # the first IMU orientation is the OXTS roll/pitch/yaw, not the identity
    assert math.degrees(math.atan2(T_imu[0, 1, 0], T_imu[0, 0, 0])) == pytest.approx(
        math.degrees(drive.oxts[0, 5]))


def test_poses_are_the_velodynes(drive):
    T_imu, T_velo = drive.imu_poses_matrix(), drive.poses_matrix()
    lever = np.linalg.inv(drive.calib.T_velo_imu)[:3, 3]     # Velodyne origin in the IMU frame
    assert lever == pytest.approx([0.81, -0.31, 0.80], abs=0.01)
    for k in (0, 31, 63):
        in_imu = T_imu[k, :3, :3].T @ (T_velo[k, :3, 3] - T_imu[k, :3, 3])
        assert in_imu == pytest.approx(lever, abs=1e-9)
    poses = drive.poses()
    assert (poses[0].x, poses[0].y) == pytest.approx((T_velo[0, 0, 3], T_velo[0, 1, 3]))
    assert math.hypot(poses[0].x, poses[0].y) > 0.8           # not the IMU's origin


def test_camera_fov_is_about_81_degrees(drive):
    center, width = drive.calib.camera_fov()
    assert width == pytest.approx(81.4, abs=0.5)
    assert abs(center) < 2.0
    # an image-edge ray projects onto the image edge through the full calibration chain
    P, R, T = drive.calib.P_rect_02, drive.calib.R_rect_00, drive.calib.T_cam_velo
    for az, u_expected in ((center + width / 2, -0.5), (center - width / 2, 1241.5)):
        p = 1000.0 * np.array([math.cos(math.radians(az)), math.sin(math.radians(az)), 0.0, 1.0 / 1000.0])
        cam = np.eye(4)
        cam[:3, :3] = R
        uvw = P @ cam @ T @ p
        assert uvw[0] / uvw[2] == pytest.approx(u_expected, abs=1.0)


def test_sensor_geometry_overrides_the_calibration(kitti_root, drive):
    T = np.eye(4)
    geometry = SensorGeometry(T_velo_imu=tuple(T.reshape(-1)), fov_center_deg=5.0, fov_width_deg=90.0)
    other = KittiDrive.open(kitti_root, "2011_09_26", 13, geometry=geometry)
    assert other.camera_fov() == (5.0, 90.0)
    assert np.allclose(other.poses_matrix(), drive.imu_poses_matrix())
    assert SensorGeometry.from_dict(geometry.to_dict()) == geometry
    with pytest.raises(ValueError, match="rigid"):
        SensorGeometry(T_velo_imu=tuple(2 * T.reshape(-1)), fov_center_deg=0.0, fov_width_deg=90.0)


def test_devkit_mercator_on_known_packets():
    packets = np.zeros((2, 30))
    packets[:, 0] = 49.0
    packets[1, 1] = 0.001                     # 0.001 deg further east at 49 deg north
    packets[1, 5] = math.pi / 2
    T = oxts_to_imu_poses(packets)
    east = math.cos(math.radians(49.0)) * 0.001 * math.pi * 6378137.0 / 180.0
    assert T[1, :3, 3] == pytest.approx([east, 0.0, 0.0], abs=1e-6)
    assert T[1, :3, :3] @ np.array([1.0, 0, 0]) == pytest.approx([0, 1.0, 0], abs=1e-12)


# --- bad files ----------------------------------------------------------------------------------

@pytest.fixture()
def short_copy(kitti_root, tmp_path):
    return copy_drive(kitti_root, tmp_path, frames=4)


def _replace(path, data: bytes):
    path.unlink()
    path.write_bytes(data)


def test_short_copy_reads(short_copy):
    d = KittiDrive(short_copy)
    assert d.num_frames == 4 and d.scan(3).shape[1] == 4


def test_missing_folder(tmp_path, short_copy):
    with pytest.raises(KittiFormatError, match="drive folder missing"):
        KittiDrive(tmp_path / "2011_09_26" / "2011_09_26_drive_0099_sync")
    with pytest.raises(KittiFormatError, match="KITTI root folder missing"):
        find_drives(tmp_path / "nowhere")
    import shutil
    shutil.rmtree(short_copy / "oxts")
    with pytest.raises(KittiFormatError, match=r"oxts/data: folder missing"):
        KittiDrive(short_copy)


def test_missing_calibration(short_copy):
    (short_copy.parent / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(KittiFormatError, match="calib_imu_to_velo.txt: calibration file missing"):
        KittiDrive(short_copy)


def test_bin_size_not_multiple_of_16(short_copy):
    f = short_copy / "velodyne_points" / "data" / "0000000002.bin"
    _replace(f, f.read_bytes()[:-6])
    d = KittiDrive(short_copy)
    with pytest.raises(KittiFormatError, match=r"0000000002.bin: size \d+ bytes is not a multiple of 16"):
        d.scan(2)


def test_nan_coordinates(short_copy):
    f = short_copy / "velodyne_points" / "data" / "0000000001.bin"
    pts = np.fromfile(f, dtype="<f4").reshape(-1, 4).copy()
    pts[10, 1] = np.nan
    _replace(f, pts.tobytes())
    with pytest.raises(KittiFormatError, match=r"0000000001.bin: 1 points with NaN .*point 10\)"):
        KittiDrive(short_copy).scan(1)


def test_timestamps_disagree_with_frames(short_copy):
    ts = short_copy / "velodyne_points" / "timestamps.txt"
    ts.write_text("".join(ts.read_text().splitlines(True)[:3]))
    with pytest.raises(KittiFormatError, match="timestamps.txt: 3 timestamps for 4 Velodyne scans"):
        KittiDrive(short_copy)


def test_bad_timestamp_line(short_copy):
    ts = short_copy / "velodyne_points" / "timestamps.txt"
    lines = ts.read_text().splitlines(True)
    lines[1] = "2011-09-26 13:10:xx.2\n"
    ts.write_text("".join(lines))
    with pytest.raises(KittiFormatError, match=r"timestamps.txt:2: bad timestamp"):
        read_timestamps(ts)


def test_malformed_oxts_line(short_copy):
    f = short_copy / "oxts" / "data" / "0000000003.txt"
    fields = f.read_text().split()
    _replace(f, " ".join(fields[:-2]).encode())
    with pytest.raises(KittiFormatError, match="0000000003.txt: OXTS line needs 30 values, got 28"):
        KittiDrive(short_copy)
    fields[4] = "abc"
    _replace(f, " ".join(fields).encode())
    with pytest.raises(KittiFormatError, match="0000000003.txt: OXTS line is not numeric"):
        KittiDrive(short_copy)


def test_gap_in_frame_numbers(short_copy):
    (short_copy / "velodyne_points" / "data" / "0000000001.bin").unlink()
    with pytest.raises(KittiFormatError, match="expected 0000000001.bin, found 0000000002.bin"):
        KittiDrive(short_copy)


def test_oxts_count_disagrees(short_copy):
    (short_copy / "oxts" / "data" / "0000000003.txt").unlink()
    with pytest.raises(KittiFormatError, match="3 OXTS packets for 4 Velodyne scans"):
        KittiDrive(short_copy)
