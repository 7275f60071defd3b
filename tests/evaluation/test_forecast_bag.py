"""ROS 2 bags in and out: the real sample converted by ``ogm-prepare kitti2bag`` replays to the
very forecasts of the KITTI-folder path, and ``ogm-predict --bag`` writes an MCAP bag whose
grids read back (with rosbags and, independently, with mcap) in the odometry frame, stamped with
their forecast times, origins carried by the t0 pose, -1 where there is no evidence."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import KITTI_DATE, KITTI_DRIVE
from tiny_export import tiny_export, with_metadata

pytest.importorskip("rosbags")
mcap_reader = pytest.importorskip("mcap.reader")

from ogm_datasets import prepare
from ogm_datasets.bags import (BagDrive, BagTopics, OCCUPANCY_GRID, open_reader,
                                 seconds_to_ns, stamp_ns)
from ogm_datasets.kitti import KittiDrive
from ogm_evaluation.forecast_bag import ForecastBagConfig, read_strip
from ogm_evaluation.replay import main, replay
from ogm_infer.exported_model import ExportedModel
from ogm_infer.geometry import Pose2D
from ogm_infer import StreamingPredictor
from ogm_infer.scan_to_grid import SensorLimits

FRAMES = 21        # 12 forecasts (t0 = 9..20), the first 2 of them scored
DRIVE = f"{KITTI_DATE}_drive_{KITTI_DRIVE}"


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


@pytest.fixture(scope="module")
def kitti(kitti_root):
    return KittiDrive(kitti_root / KITTI_DATE / f"{DRIVE}_sync")


def _kitti2bag(kitti_root, out, *extra):
    assert prepare.main(["kitti2bag", "--root", str(kitti_root), "--drive", KITTI_DRIVE,
                         "--out", str(out), "--frames", str(FRAMES), "--no-progress", *extra]) == 0
    return out / DRIVE


@pytest.fixture(scope="module")
def bag(kitti_root, tmp_path_factory):
    return _kitti2bag(kitti_root, tmp_path_factory.mktemp("bags"))


def _forecasts(drive, export_dir):
    seen = []
    run = replay(drive, StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime"), FRAMES, progress=False,
                 on_push=lambda j, frame, fc: seen.append((j, frame, fc)))
    return run, seen


@pytest.fixture(scope="module")
def from_bag(bag, export_dir):
    with BagDrive(bag) as drive:
        return _forecasts(drive, export_dir)


def test_kitti2bag_holds_the_drive_and_its_sensor_setup(bag, kitti):
    with BagDrive(bag) as d:
        assert d.num_frames == FRAMES and d.skipped == {}
        assert (d.cloud_topic, d.sensor_frame, d.odom_frame) == ("/kitti/velo/pointcloud",
                                                                 "velo_link", "odom")
        np.testing.assert_allclose(d.timestamps, kitti.timestamps[:FRAMES], rtol=0, atol=1e-6)
        for i in (0, 7, FRAMES - 1):
            np.testing.assert_array_equal(d.scan(i), kitti.scan(i))
        np.testing.assert_allclose([p.as_array() for p in d.poses()],
                                   [p.as_array() for p in kitti.poses()[:FRAMES]], atol=1e-9)
        setup = d.recorded_setup()
        assert setup.sensor_height == pytest.approx(1.73, abs=1e-9)
        assert setup.fov == pytest.approx(kitti.calib.camera_fov(), abs=1e-5)
    # The odometry topic is the same pose.
    with BagDrive(bag, BagTopics(odom_topic="/kitti/oxts/odom")) as d:
        np.testing.assert_allclose(d.poses_matrix(), kitti.poses_matrix()[:FRAMES], atol=1e-6)


def test_bag_in_forecasts_equal_the_kitti_folder_paths_cell_for_cell(from_bag, kitti, export_dir):
    run_k, seen_k = _forecasts(kitti, export_dir)
    run_b, seen_b = from_bag
    fk = [(j, fc) for j, _, fc in seen_k if fc is not None]
    fb = [(j, fc) for j, _, fc in seen_b if fc is not None]
    assert [j for j, _ in fb] == [j for j, _ in fk] == list(range(9, FRAMES))
    for (_, a), (_, b) in zip(fk, fb):
        for name in ("probs", "raw_probs", "no_evidence", "compensation"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_allclose(a.t0_pose.as_array(), b.t0_pose.as_array(), atol=1e-9)
        np.testing.assert_allclose(a.timestamps, b.timestamps, atol=1e-6)
    assert len(run_b.scored) == len(run_k.scored) == 2
    for a, b in zip(run_k.scored, run_b.scored):
        np.testing.assert_array_equal(a.counts, b.counts)


def _yaw(q) -> float:
    return 2.0 * np.arctan2(q.z, q.w)


@pytest.fixture(scope="module")
def predicted(bag, export_dir, tmp_path_factory):
    """``ogm-predict --bag``'s output folder."""
    out = tmp_path_factory.mktemp("predict") / "out"
    assert main(["--bag", str(bag), "--model-dir", str(export_dir), "--out", str(out),
                 "--images", "0", "--no-progress", "--backend", "onnxruntime"]) == 0
    return out


def _read(path) -> dict[str, list]:
    reader = open_reader(path)
    try:
        by_topic: dict[str, list] = {}
        for conn, log, raw in reader.messages():
            by_topic.setdefault(conn.topic, []).append((log, reader.deserialize(raw, conn.msgtype)))
    finally:
        reader.close()
    return by_topic


def test_the_forecast_bag_reads_back_in_the_odometry_frame(bag, from_bag, predicted):
    doc = json.loads((predicted / "metrics.json").read_text())
    assert doc["drive"]["source"] == "bag" and doc["scored_forecasts"] == 2
    assert doc["sensor_setup"]["fields"]["sensor_height"]["matches_model"] is True
    path = predicted / "forecast_bag"
    assert doc["forecast_bag"]["path"] == str(path)
    cfg = ForecastBagConfig()
    _, seen = from_bag
    with BagDrive(bag) as d:
        kitti_poses, stamps = d.poses_matrix(), d.timestamps
    forecasts = {j: fc for j, _, fc in seen if fc is not None}
    spec = next(iter(forecasts.values())).spec
    H, W = spec.shape

    by_topic = _read(path)
    assert {t: len(m) for t, m in by_topic.items()} == {
        "/tf": FRAMES, cfg.input_topic(): FRAMES, cfg.image_topic(): len(forecasts),
        **{cfg.forecast_topic(k): len(forecasts) for k in range(1, 11)}}

    for j, (log, msg) in enumerate(by_topic["/tf"]):
        (tr,) = msg.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "velo_link")
        assert stamp_ns(tr.header.stamp) == log == seconds_to_ns(float(stamps[j]))
        np.testing.assert_allclose([tr.transform.translation.x, tr.transform.translation.y],
                                   kitti_poses[j][:2, 3], atol=1e-9)
    for j, (log, grid) in enumerate(by_topic[cfg.input_topic()]):
        unseen = (np.asarray(grid.data).reshape(W, H) == -1)
        np.testing.assert_array_equal(unseen, spec.to_ros_layout(~seen[j][1].visible))

    for k in range(1, 11):
        msgs = by_topic[cfg.forecast_topic(k)]
        for (log, grid), (j, fc) in zip(msgs, sorted(forecasts.items())):
            # Logged when made (t0), stamped with the time it predicts, in the fixed frame.
            assert log == seconds_to_ns(fc.t0_timestamp)
            assert stamp_ns(grid.header.stamp) == seconds_to_ns(float(fc.timestamps[k - 1]))
            assert stamp_ns(grid.header.stamp) - log == pytest.approx(k * 1e8, rel=0.1)   # 10 Hz
            assert grid.header.frame_id == "odom"
            info = grid.info
            assert (info.width, info.height) == (H, W)
            assert info.resolution == pytest.approx(spec.resolution)
            # The ROS origin is the grid's corner (x_min, y_min) carried by the t0 pose.
            p = fc.t0_pose
            corner = p.matrix() @ [spec.x_min, spec.y_min, 1.0]
            o = info.origin
            np.testing.assert_allclose([o.position.x, o.position.y], corner[:2], atol=1e-9)
            assert o.position.z == pytest.approx(kitti_poses[j][2, 3] - 1.73)
            assert _yaw(o.orientation) == pytest.approx(p.yaw, abs=1e-12)
            data = np.asarray(grid.data).reshape(W, H)
            np.testing.assert_array_equal(data == -1, spec.to_ros_layout(fc.no_evidence))
            np.testing.assert_array_equal(data, fc.ros_occupancy()[k - 1])
            assert 0 < (data == -1).sum() < data.size and data.max() <= 100
    t0, strip = read_strip(path, 0)
    assert t0 == pytest.approx(forecasts[9].t0_timestamp)
    assert strip.shape[1] == 11 * 192 + 10 * 4     # t0 input + 10 steps, 192-px panels

    # The same file through the mcap package alone, messages decoded with the schemas it holds.
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    with open(path / "forecast_bag.mcap", "rb") as f:
        r = mcap_reader.make_reader(f)
        summary = r.get_summary()
        channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert channels[cfg.forecast_topic(3)].name == OCCUPANCY_GRID
        assert {s.encoding for s in channels.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        for s in summary.schemas.values():
            store.register(get_types_from_msg(s.data.decode(), s.name))
        logs, grids = [], []
        for schema, channel, message in r.iter_messages(topics=[cfg.forecast_topic(10)]):
            logs.append(message.log_time)
            grids.append(store.deserialize_cdr(message.data, schema.name))
    fcs = [fc for _, fc in sorted(forecasts.items())]
    assert logs == sorted(logs) == [seconds_to_ns(fc.t0_timestamp) for fc in fcs]
    assert [stamp_ns(g.header.stamp) for g in grids] == [seconds_to_ns(float(fc.timestamps[-1]))
                                                         for fc in fcs]
    assert {g.header.frame_id for g in grids} == {"odom"}
    assert all((np.asarray(g.data) == -1).sum() == fc.no_evidence.sum() for g, fc in zip(grids, fcs))


def test_grids_placed_by_their_origins_line_up_over_the_drive(predicted, from_bag):
    """What a viewer draws: the occupied cells of the first and last input grid, 20 scans (about
    25 m of driving) apart, each placed in the odometry frame by its message's own origin, line
    up where they are (registering one on the other finds no shift); left in the sensor frame
    (the origin without the pose), the best match is the car's travel away."""
    spec = next(fc for _, _, fc in from_bag[1] if fc is not None).spec
    grids = [g for _, g in _read(predicted / "forecast_bag")[ForecastBagConfig().input_topic()]]

    def cells(grid, origin: Pose2D) -> np.ndarray:
        r, c = np.nonzero(np.asarray(grid.data).reshape(grid.info.height, grid.info.width) == 100)
        res = grid.info.resolution
        world = origin.matrix() @ np.stack([(c + 0.5) * res, (r + 0.5) * res, np.ones(r.size)])
        return np.floor(world[:2].T / spec.resolution).astype(int)

    def placed(grid) -> Pose2D:
        o = grid.info.origin
        return Pose2D(o.position.x, o.position.y, _yaw(o.orientation))

    def best_shift(a: np.ndarray, b: np.ndarray, reach: int = 40) -> np.ndarray:
        """The shift of ``b`` (in cells) that lands most of its cells on ``a``'s."""
        lo = np.minimum(a.min(0), b.min(0)) - reach
        img = np.zeros(tuple(np.maximum(a.max(0), b.max(0)) - lo + reach + 1), bool)
        img[tuple((a - lo).T)] = True
        shifts = [(dx, dy) for dx in range(-reach, reach + 1) for dy in range(-reach, reach + 1)]
        hits = [img[tuple((b - lo + s).T)].sum() for s in shifts]
        return np.array(shifts[int(np.argmax(hits))])

    first, last = grids[0], grids[-1]
    travel = (placed(last).as_array() - placed(first).as_array())[:2] / spec.resolution
    assert np.hypot(*travel) > 10.0 / spec.resolution
    right = best_shift(cells(first, placed(first)), cells(last, placed(last)))
    sensor_frame = Pose2D(spec.x_min, spec.y_min, 0.0)
    wrong = best_shift(cells(first, sensor_frame), cells(last, sensor_frame))
    assert np.abs(right).max() <= 1, right
    assert np.hypot(*wrong) > 0.8 * np.hypot(*travel), (wrong, travel)


def test_a_bag_from_another_sensor_setup_needs_the_setup_and_a_model_that_accepts_it(
        kitti_root, export_dir, tmp_path, capsys):
    high = _kitti2bag(kitti_root, tmp_path / "high", "--sensor-height", "2.3")
    base = ["--bag", str(high), "--out", str(tmp_path / "o"), "--images", "0", "--no-progress"]
    assert main([*base, "--model-dir", str(export_dir)]) == 2
    err = capsys.readouterr().err
    assert ("sensor_height 2.300 (tf base_footprint -> velo_link) vs the model's 1.730" in err
            and "--sensor-height VALUE" in err), err
    assert main([*base, "--model-dir", str(export_dir), "--sensor-height", "2.3"]) == 2
    assert "this model accepts only its own setup" in capsys.readouterr().err
    md = ExportedModel.load(export_dir, backend="onnxruntime").metadata
    limited = with_metadata(export_dir, tmp_path / "limited", dataclasses.replace(
        md, sensor_limits=SensorLimits(sensor_height=(1.5, 2.4), fov_center_deg=(-1.0, 1.0),
                                       fov_width_deg=(80.0, 83.0))))
    assert main([*base, "--model-dir", str(limited), "--sensor-height", "2.3"]) == 0
    doc = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert doc["sensor_setup"]["used"]["sensor_height"] == 2.3
    assert doc["sensor_setup"]["model_limits"]["sensor_height"] == [1.5, 2.4]


def test_the_top_view_draws_a_forecast_and_what_was_observed_from_the_bag(predicted):
    from ogm_datasets.bags import BagError
    from ogm_evaluation.forecast_bag import CANVAS, top_view

    img = top_view(predicted / "forecast_bag")
    left, right = img[:, :img.shape[1] // 2 - 3], img[:, img.shape[1] // 2 + 3:]
    assert img.ndim == 3 and left.shape == right.shape and min(left.shape[:2]) >= 320
    for panel in (left, right):
        drawn = (panel != CANVAS).any(axis=2)
        assert 0.2 < drawn.mean() < 0.9        # a grid, rotated with the car, on the canvas
    assert (right == 255).all(axis=2).any()      # observed occupied cells are white
    with pytest.raises(BagError, match="outside the bag's 1..10"):
        top_view(predicted / "forecast_bag", step=11)
