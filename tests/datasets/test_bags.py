"""ROS bags without ROS: PointCloud2 read by field name and offset whatever the layout, tf chains
and interpolation, a drive read from a small synthetic bag (sqlite3 and MCAP, poses from tf or
odometry), clear errors listing what a bag holds, and the sensor-setup rule."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from tiny_export import tiny_export, with_metadata

pytest.importorskip("rosbags")

from ogm_datasets.bags import (BagDrive, BagError, BagTopics, PointCloudError, RecordedSetup,
                                 SetupMismatch, TransformTree, cloud_points, matrix, pointcloud2,
                                 quaternion_from_rotation, rotation_from_quaternion, seconds_to_ns,
                                 ns_to_seconds, resolve_setup, transform_stamped, typestore)
from ogm_infer.errors import ConfigMismatch, InputError
from ogm_infer.exported_model import ExportedModel
from ogm_infer.lidar_presets import ouster_lidar_spec
from ogm_infer.lidar_spec import LidarSpec
from ogm_infer.scan_to_grid import SensorLimits, SensorSetup

TS = typestore()
PF = TS.types["sensor_msgs/msg/PointField"]
RNG = np.random.default_rng(7)


def _cloud(records: np.ndarray, fields: list[tuple[str, int, int]], point_step: int,
           height: int = 1, row_pad: int = 0, bigendian: bool = False):
    """A PointCloud2 whose data are ``records`` (a structured array laid out as ``fields``),
    ``height`` rows with ``row_pad`` bytes after each row."""
    width = records.size // height
    raw = records.tobytes()
    row = width * point_step
    data = b"".join(raw[r * row:(r + 1) * row] + b"\xee" * row_pad for r in range(height))
    return TS.types["sensor_msgs/msg/PointCloud2"](
        header=TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](
            sec=1, nanosec=0), frame_id="lidar"),
        height=height, width=width,
        fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=bigendian, point_step=point_step, row_step=row + row_pad,
        data=np.frombuffer(data, np.uint8), is_dense=False)


def _xyz(n: int) -> np.ndarray:
    return RNG.uniform(-40, 40, (n, 3))


def test_an_ouster_like_layout_with_ring_time_and_padding_is_read_by_name_and_offset():
    # x, y, z float32 at 0/4/8, 4 bytes padding, intensity at 16, ring uint16 at 20, t at 24,
    # 32-byte points: fields in any order in the message.
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "t"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<u4"],
                   "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
    rec = np.zeros(500, dt)
    xyz = _xyz(500)
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["intensity"] = RNG.uniform(0, 255, 500)
    rec["ring"] = RNG.integers(0, 128, 500)
    msg = _cloud(rec, [("ring", 20, PF.UINT16), ("t", 24, PF.UINT32), ("intensity", 16, PF.FLOAT32),
                       ("z", 8, PF.FLOAT32), ("x", 0, PF.FLOAT32), ("y", 4, PF.FLOAT32)], 32)
    pts = cloud_points(msg)
    assert pts.dtype == np.float32 and pts.shape == (500, 4)
    np.testing.assert_array_equal(pts[:, :3], xyz.astype(np.float32))
    np.testing.assert_array_equal(pts[:, 3], rec["intensity"])


def test_float64_big_endian_fields_and_a_cloud_without_intensity():
    dt = np.dtype({"names": ["z", "x", "y"], "formats": [">f8", ">f8", ">f8"],
                   "offsets": [0, 8, 16], "itemsize": 24})
    rec = np.zeros(300, dt)
    xyz = _xyz(300)
    rec["x"], rec["y"], rec["z"] = xyz.T
    pts = cloud_points(_cloud(rec, [("z", 0, PF.FLOAT64), ("x", 8, PF.FLOAT64),
                                    ("y", 16, PF.FLOAT64)], 24, bigendian=True))
    np.testing.assert_array_equal(pts[:, :3], xyz.astype(np.float32))
    assert (pts[:, 3] == 0).all()


def test_nan_points_of_an_organised_cloud_with_row_padding_are_dropped():
    dt = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    rows, cols = 16, 64
    rec = np.zeros(rows * cols, dt)
    xyz = _xyz(rows * cols)
    hole = RNG.random(rows * cols) < 0.3
    xyz[hole] = np.nan
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["intensity"] = 0.5
    rec["intensity"][~hole & (RNG.random(rows * cols) < 0.1)] = np.nan
    pts = cloud_points(_cloud(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)],
                              16, height=rows, row_pad=12))
    assert len(pts) == int((~hole).sum())
    np.testing.assert_array_equal(pts[:, :3], xyz[~hole].astype(np.float32))
    assert np.isfinite(pts).all() and set(np.unique(pts[:, 3])) <= {0.0, 0.5}


def test_a_cloud_without_xyz_or_with_a_broken_layout_is_a_clear_typed_error():
    dt = np.dtype({"names": ["x", "y", "intensity"], "formats": ["<f4"] * 3,
                   "offsets": [0, 4, 8], "itemsize": 12})
    rec = np.zeros(10, dt)
    with pytest.raises(PointCloudError, match=r"no z field; its fields are x@0:f4, y@4:f4, "
                                              r"intensity@8:f4") as e:
        cloud_points(_cloud(rec, [("x", 0, 7), ("y", 4, 7), ("intensity", 8, 7)], 12))
    assert isinstance(e.value, InputError)
    with pytest.raises(PointCloudError, match="does not fit in a point of 12 bytes"):
        cloud_points(_cloud(rec, [("x", 0, 7), ("y", 4, 7), ("z", 10, 7)], 12))
    with pytest.raises(PointCloudError, match="unknown datatype 9"):
        cloud_points(_cloud(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 9)], 12))
    short = _cloud(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12)
    short.data = short.data[:-5]
    with pytest.raises(PointCloudError, match="115 bytes of data"):
        cloud_points(short)


def test_our_own_clouds_round_trip_exactly():
    pts = np.concatenate([_xyz(1000), RNG.random((1000, 1))], axis=1).astype(np.float32)
    msg = pointcloud2(TS, pts, 5, "velo")
    back = TS.deserialize_cdr(TS.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    np.testing.assert_array_equal(cloud_points(back), pts)


def test_quaternions_and_stamps_round_trip():
    for yaw, pitch in [(0.3, 0.0), (3.1, 0.2), (-2.0, -1.2), (math.pi, 0.0)]:
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
            [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        np.testing.assert_allclose(rotation_from_quaternion(quaternion_from_rotation(R)), R,
                                   atol=1e-15)
    t = 1317042652.400545
    assert abs(ns_to_seconds(seconds_to_ns(t)) - t) < 1e-9
    assert seconds_to_ns(1.5) == 1_500_000_000


def _tf(parent, child, x, y, yaw, ns):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = [x, y, 0.5]
    return transform_stamped(TS, T, parent, child, ns).transform, T


def test_transform_chains_interpolate_and_refuse_what_they_do_not_cover():
    tree = TransformTree(max_gap_s=0.5)
    static, T_bs = _tf("base", "lidar", 1.0, 0.0, 0.1, 0)
    tree.add("base", "lidar", 0, static.translation, static.rotation, True, "test")
    for k, (x, yaw) in enumerate([(0.0, 0.0), (1.0, 0.2), (2.0, 0.4)]):
        tr, _ = _tf("odom", "base", x, 0.0, yaw, k * 100_000_000)
        tree.add("/odom", "base", k * 100_000_000, tr.translation, tr.rotation, False, "test")
    # Exactly at a stamp, and halfway between two: translation linear, rotation slerped.
    T = tree.lookup("odom", "lidar", 100_000_000)
    _, T_ob = _tf("odom", "base", 1.0, 0.0, 0.2, 0)
    np.testing.assert_allclose(T, T_ob @ T_bs, atol=1e-12)
    T = tree.lookup("odom", "lidar", 150_000_000)
    _, T_ob = _tf("odom", "base", 1.5, 0.0, 0.3, 0)
    np.testing.assert_allclose(T, T_ob @ T_bs, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("lidar", "odom", 150_000_000), np.linalg.inv(T),
                               atol=1e-12)
    with pytest.raises(BagError, match="no extrapolation|cover"):
        tree.lookup("odom", "lidar", 250_000_000)
    with pytest.raises(BagError, match=r"frame 'camera' is not in the bag's transforms; they "
                                       r"hold: odom -> base, base -> lidar \(static\)"):
        tree.lookup("odom", "camera", 0)
    tr, _ = _tf("map", "base", 0, 0, 0, 0)
    with pytest.raises(BagError, match="'base' has two parents, 'odom' and 'map'"):
        tree.add("map", "base", 0, tr.translation, tr.rotation, False, "test")


# --- a synthetic bag ------------------------------------------------------------------------------

def _write_bag(path, storage="sqlite3", frames=6, odom=True, extra_cloud=False,
               metadata: str | None = None):
    """A drive of ``frames`` scans at 10 Hz: the car drives along x at 5 m/s turning slowly;
    tf odom -> base_link and a static base_link -> lidar; an Odometry topic; scans of random
    points; the tf starts one scan late so the first scan has no pose. ``storage``: sqlite3 or
    mcap (ROS 2), or ros1. ``metadata``: a std_msgs/String on /ouster/metadata, as ouster-ros
    publishes the unit's metadata JSON (once, latched, before the first scan)."""
    from rosbags import rosbag1, rosbag2
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if storage == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        # Noetic's store lacks tf2_msgs; its one message is a list of transforms.
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                       "tf2_msgs/msg/TFMessage"))
        writer, serialize = rosbag1.Writer(path), ts.serialize_ros1
    else:
        ts = TS
        plugin = rosbag2.StoragePlugin.MCAP if storage == "mcap" else rosbag2.StoragePlugin.SQLITE3
        writer, serialize = rosbag2.Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    scans, truth = [], []
    T_bl = matrix(np.array([0.5, 0.0, 1.8]), quaternion_from_rotation(np.eye(3)))
    with writer as w:
        c_cloud = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_st = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_od = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts) if odom else None
        if extra_cloud:
            w.add_connection("/other_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        TF = ts.types["tf2_msgs/msg/TFMessage"]
        if metadata is not None:
            c_md = w.add_connection("/ouster/metadata", "std_msgs/msg/String", typestore=ts)
            String = ts.types["std_msgs/msg/String"]
            w.write(c_md, 0, serialize(String(data=metadata), String.__msgtype__))
        w.write(c_st, 0, serialize(TF(transforms=[
            transform_stamped(ts, T_bl, "base_link", "lidar", 0)]), TF.__msgtype__))
        for k in range(frames):
            ns = 1_000_000_000 + k * 100_000_000
            yaw = 0.05 * k
            T = np.eye(4)
            T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            T[:3, 3] = [0.5 * k, 0.02 * k * k, 0.0]
            if k >= 1:
                w.write(c_tf, ns, serialize(TF(transforms=[
                    transform_stamped(ts, T, "odom", "base_link", ns)]), TF.__msgtype__))
                truth.append(T @ T_bl)
                if c_od is not None:
                    tr = transform_stamped(ts, T, "odom", "base_link", ns)
                    g = ts.types
                    msg = g["nav_msgs/msg/Odometry"](
                        header=tr.header, child_frame_id="base_link",
                        pose=g["geometry_msgs/msg/PoseWithCovariance"](
                            pose=g["geometry_msgs/msg/Pose"](
                                position=g["geometry_msgs/msg/Point"](
                                    x=tr.transform.translation.x, y=tr.transform.translation.y,
                                    z=tr.transform.translation.z),
                                orientation=tr.transform.rotation), covariance=np.zeros(36)),
                        twist=g["geometry_msgs/msg/TwistWithCovariance"](
                            twist=g["geometry_msgs/msg/Twist"](
                                linear=g["geometry_msgs/msg/Vector3"](x=5.0, y=0.0, z=0.0),
                                angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.5)),
                            covariance=np.zeros(36)))
                    w.write(c_od, ns, serialize(msg, msg.__msgtype__))
            pts = np.concatenate([_xyz(200), RNG.random((200, 1))], axis=1).astype(np.float32)
            scans.append(pts)
            cloud = pointcloud2(ts, pts, ns, "lidar")
            w.write(c_cloud, ns + 1000, serialize(cloud, cloud.__msgtype__))
    return scans[1:], truth


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "ros1"])
def test_a_drive_is_read_from_a_bag_with_poses_from_tf_or_odometry(tmp_path, storage):
    bag = tmp_path / ("drive.bag" if storage == "ros1" else "bag")
    scans, truth = _write_bag(bag, storage)
    with BagDrive(bag) as d:
        assert d.num_frames == 5 and d.skipped == {
            "no pose: odom -> base_link outside the time span of the transforms (no extrapolation)": 1}
        assert d.sensor_frame == "lidar" and d.cloud_topic == "/points"
        np.testing.assert_allclose(d.poses_matrix(), np.stack(truth), atol=1e-12)
        np.testing.assert_allclose(d.timestamps, 1.1 + 0.1 * np.arange(5), atol=1e-9)
        for i in (0, 1, 2, 4, 3, 0):     # in order, skipping ahead and going back
            np.testing.assert_array_equal(d.scan(i), scans[i])
        assert d.recorded_setup().sensor_height is None
        assert "no frame 'base_footprint'" in d.recorded_setup().height_source
    with BagDrive(bag, BagTopics(odom_topic="/odom", tf_topic="/nothing")) as d:
        assert d.pose_source == "odometry /odom"
        np.testing.assert_allclose(d.poses_matrix(), np.stack(truth), atol=1e-12)


def test_names_that_do_not_match_get_an_error_listing_the_bags_topics_and_frames(tmp_path):
    _write_bag(tmp_path / "bag", frames=3, extra_cloud=True)
    with pytest.raises(BagError, match=r"2 sensor_msgs/msg/PointCloud2 topics \(/other_points, "
                                       r"/points\); choose one with --cloud-topic; the bag's "
                                       r"topics: /odom \(nav_msgs/msg/Odometry, 2 messages\); "
                                       r"/other_points .*; /points \(sensor_msgs/msg/PointCloud2, "
                                       r"3 messages\); /tf \(tf2_msgs/msg/TFMessage, 2 messages\)"):
        BagDrive(tmp_path / "bag")
    with pytest.raises(BagError, match=r"topic '/tf' carries tf2_msgs/msg/TFMessage, not "
                                       r"sensor_msgs/msg/PointCloud2 \(--cloud-topic\)"):
        BagDrive(tmp_path / "bag", BagTopics(cloud_topic="/tf"))
    with pytest.raises(BagError, match=r"no topic '/velodyne_points' \(--cloud-topic\); the bag's "
                                       r"topics: /odom"):
        BagDrive(tmp_path / "bag", BagTopics(cloud_topic="/velodyne_points"))
    with pytest.raises(BagError, match=r"frame 'map' \(--odom-frame\) is not in the bag's "
                                       r"transforms \(tf /tf \+ /tf_static\); they hold: odom -> "
                                       r"base_link, base_link -> lidar \(static\)"):
        BagDrive(tmp_path / "bag", BagTopics(cloud_topic="/points", odom_frame="map"))
    with pytest.raises(BagError, match="no topic '/gps'"):
        BagDrive(tmp_path / "bag", BagTopics(cloud_topic="/points", odom_topic="/gps"))
    with pytest.raises(BagError, match="bag missing"):
        BagDrive(tmp_path / "nothing")


MODEL = SensorSetup(sensor_height=1.73, fov_center_deg=-0.49, fov_width_deg=81.43)


def test_a_bag_from_another_sensor_setup_is_refused_naming_the_mismatch():
    recorded = RecordedSetup(2.05, "tf base_footprint -> lidar", (10.0, 81.0), "/cam/info")
    with pytest.raises(SetupMismatch, match=r"sensor_height 2\.050 \(tf base_footprint -> lidar\) "
                                            r"vs the model's 1\.730; fov_center_deg 10\.000 "
                                            r"\(/cam/info\) vs the model's -0\.490\. .*"
                                            r"--sensor-height VALUE, --fov-center-deg VALUE") as e:
        resolve_setup(MODEL, recorded, {})
    assert isinstance(e.value, ConfigMismatch)
    # Given on the command line, the setup is passed on for the runtime (and the model) to judge.
    setup, report = resolve_setup(MODEL, recorded, {"sensor_height": 2.05, "fov_center_deg": 10.0})
    assert setup == SensorSetup(2.05, 10.0, 81.43)
    assert report["sensor_height"]["source"] == "command line"
    # The model's own values override a wrong tf; values within tolerance are the model's.
    setup, report = resolve_setup(MODEL, recorded, {"sensor_height": 1.73, "fov_center_deg": -0.49})
    assert setup is None and "the bag says 2.050" in report["sensor_height"]["source"]
    close = RecordedSetup(1.76, "tf", (-0.2, 81.0), "cam")
    assert resolve_setup(MODEL, close, {}) == (None, resolve_setup(MODEL, close, {})[1])
    unknown = RecordedSetup(None, "no frame 'base_footprint'", None, "no CameraInfo topic")
    setup, report = resolve_setup(MODEL, unknown, {})
    assert setup is None and report["sensor_height"]["matches_model"] is None


# --- the lidar an Ouster driver records ---------------------------------------------------------
# An OS1-64 of early hardware (beams over +-16.6 degrees, not the preset's +-22.5) in the layout
# of current firmware's metadata, as ouster-ros publishes it: the fields ouster_lidar_spec reads.
OUSTER_ANGLES = [16.6 - 33.2 * i / 63 for i in range(64)]
OUSTER_METADATA = {"sensor_info": {"prod_line": "OS-1-64", "prod_sn": "992109000123"},
                   "beam_intrinsics": {"beam_altitude_angles": OUSTER_ANGLES,
                                       "beam_azimuth_angles": [3.1, 0.9, -1.1, -3.1] * 16},
                   "config_params": {"lidar_mode": "2048x10", "udp_port_lidar": 7502}}


@pytest.mark.parametrize("storage", ["mcap", "ros1"])
def test_an_ouster_drivers_metadata_topic_gives_the_lidar(tmp_path, storage):
    bag = tmp_path / ("drive.bag" if storage == "ros1" else "bag")
    _write_bag(bag, storage, frames=3, metadata=json.dumps(OUSTER_METADATA))
    with BagDrive(bag) as d:
        recorded = d.recorded_lidar()
    assert recorded.lidar == ouster_lidar_spec(OUSTER_METADATA)
    assert recorded.lidar.beams.count == 64 and recorded.lidar.name == "os-1-64"
    assert recorded.lidar.beams.vertical_fov_deg == pytest.approx(33.2)
    assert recorded.lidar.azimuth_resolution_deg == pytest.approx(360 / 2048)
    assert "/ouster/metadata" in recorded.source
    # A Velodyne driver records none; another topic name is a flag.
    _write_bag(tmp_path / "velodyne", frames=3)
    with BagDrive(tmp_path / "velodyne") as d:
        assert d.recorded_lidar() is None
    with BagDrive(bag, BagTopics(lidar_metadata_topic="/os_node/metadata")) as d:
        assert d.recorded_lidar() is None


@pytest.mark.parametrize("text,words", [
    ("{not json", ["/ouster/metadata", "not an Ouster metadata JSON", "--sensor"]),
    (json.dumps([1, 2]), ["/ouster/metadata", "JSON object"]),
    (json.dumps({"config_params": {"lidar_mode": "1024x10"}}),
     ["/ouster/metadata", "beam_altitude_angles", "--sensor-metadata"]),
])
def test_unreadable_ouster_metadata_is_an_error_naming_the_topic(tmp_path, text, words):
    _write_bag(tmp_path / "bag", frames=3, metadata=text)
    with BagDrive(tmp_path / "bag") as d, pytest.raises(BagError) as e:
        d.recorded_lidar()
    assert all(w in str(e.value) for w in words), e.value


@pytest.fixture(scope="module")
def ouster_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("ouster_bags")
    _write_bag(root / "ouster", "mcap", frames=22, metadata=json.dumps(OUSTER_METADATA))
    _write_bag(root / "velodyne", "mcap", frames=22)
    return root


@pytest.fixture(scope="module")
def ouster_model(tmp_path_factory):
    """The tiny model, with sensor limits spanning its own lidar and the bag's Ouster."""
    src = tiny_export(tmp_path_factory)
    md = ExportedModel.load(src, backend="onnxruntime").metadata
    own = md.preprocess.sensor_setup()
    limits = SensorLimits.spanning([own, dataclasses.replace(
        own, lidar=ouster_lidar_spec(OUSTER_METADATA))])
    return with_metadata(src, tmp_path_factory.mktemp("ouster_model") / "export",
                         dataclasses.replace(md, sensor_limits=limits))


def _predict(bag, model, out, *extra) -> int:
    from ogm_evaluation.replay import main
    return main(["--bag", str(bag), "--model", str(model), "--out", str(out), "--images", "0",
                 "--no-progress", "--backend", "onnxruntime", *extra])


def test_ogm_predict_takes_the_lidar_from_the_bags_metadata_unless_a_flag_names_one(
        ouster_bags, ouster_model, tmp_path, capsys):
    assert _predict(ouster_bags / "ouster", ouster_model, tmp_path / "meta") == 0
    doc = json.loads((tmp_path / "meta" / "metrics.json").read_text())
    lidar = doc["sensor_setup"]["lidar"]
    assert lidar == {"name": "os-1-64", "beams": 64,
                     "source": "the bag's Ouster metadata (/ouster/metadata)"}
    used = LidarSpec.from_dict(doc["sensor_setup"]["used"]["lidar"])
    assert used == ouster_lidar_spec(OUSTER_METADATA)
    assert "lidar os-1-64 (64 beams) from the bag's Ouster metadata" in capsys.readouterr().err
    # A flag wins over the metadata.
    assert _predict(ouster_bags / "ouster", ouster_model, tmp_path / "flag", "--sensor",
                    "hdl64e") == 0
    doc = json.loads((tmp_path / "flag" / "metrics.json").read_text())
    assert doc["sensor_setup"]["lidar"] == {"name": "hdl64e", "beams": 64,
                                            "source": "command line --sensor hdl64e"}
    # A bag without metadata (a Velodyne driver's): the model's own lidar, unless a flag says.
    assert _predict(ouster_bags / "velodyne", ouster_model, tmp_path / "velo") == 0
    doc = json.loads((tmp_path / "velo" / "metrics.json").read_text())
    assert doc["sensor_setup"]["lidar"]["source"] == "the model's own"
    assert doc["sensor_setup"]["used"]["lidar"]["name"] == "hdl64e"


def test_a_bags_ouster_lidar_outside_the_models_limits_is_refused_naming_it(
        ouster_bags, tmp_path_factory, tmp_path, capsys):
    plain = tiny_export(tmp_path_factory)   # no sensor limits: only its own HDL-64E
    assert _predict(ouster_bags / "ouster", plain, tmp_path / "o") == 2
    err = capsys.readouterr().err
    assert "lidar" in err and "os-1-64" in err, err
