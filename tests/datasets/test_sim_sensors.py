"""The simulator draws each lidar preset on its own mount: the same scene ray-cast from every
mount (never by shifting points), grids of one scene that agree across presets, a mixed set
whose manifest records its setups, and a short drive of each preset forecast through the
runtime."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from tiny_export import tiny_export, with_metadata

from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.kitti import KittiDrive
from ogm_datasets.prepare import main as prepare_main
from ogm_datasets.segments import DriveGrids, read_dataset_manifest, vehicle_poses
from ogm_datasets.sim.drive import SimConfig, simulate_drive
from ogm_datasets.sim.mount import SensorMix
from ogm_infer.exported_model import ExportedModel
from ogm_infer.geometry import GridSpec
from ogm_infer.lidar_presets import HDL_64E, PRESETS
from ogm_infer.scan_to_grid import PreprocessConfig
from ogm_infer.sensor import SensorLimits
from ogm_infer.sensor_preprocess import preprocess_for_setup
# The runtime's stream; one line to repoint when the predictor moves.
from ogm_infer import StreamingPredictor

BASE = PreprocessConfig()
KITTI = BASE.sensor_setup()
SEED, DRIVE = 3, 2


def _mix(name: str, height: float, tilt: float = 0.0) -> SensorMix:
    return SensorMix(sensors=(name,), height_min=height, height_max=height, tilt_max_deg=tilt)


def _drive(tmp_path, mix: SensorMix, frames: int, seed: int = SEED, drive: int = DRIVE):
    tag = "_".join(mix.sensors) or "kitti"
    truth = simulate_drive(SimConfig(frames=frames, sensors=mix), seed, drive,
                           tmp_path / f"{tag}_{mix.height_min}_{mix.tilt_max_deg}_{seed}")
    return truth, KittiDrive(truth.path), drive_sensor_setup(truth.path, KITTI)


def test_a_drives_mount_is_drawn_from_its_own_stream_and_cast_from_where_it_sits(tmp_path):
    kitti, _, kitti_setup = _drive(tmp_path, SensorMix(), 1)
    low_truth, low, low_setup = _drive(tmp_path, _mix("vlp16", 1.0), 1)
    high_truth, high, high_setup = _drive(tmp_path, _mix("vlp16", 2.2, tilt=3.0), 1)
    assert kitti_setup == KITTI                  # no mix: KITTI's drive, nothing recorded
    assert "sensor" not in json.loads((kitti.path / "synth.json").read_text())
    assert (low_setup.lidar, low_setup.sensor_height) == (PRESETS["vlp16"], 1.0)
    assert high_setup.sensor_height == 2.2 and 0 < high_setup.tilt_deg <= 3.0 * 2 ** 0.5
    # The same scene: structure, traffic and the car's path do not depend on the mount.
    assert np.array_equal(low_truth.static.boxes.cx, high_truth.static.boxes.cx)
    assert np.array_equal(low_truth.imu_poses, kitti.imu_poses)
    # The reader's poses put each sensor where it was mounted, 1.2 m apart in height.
    dz = high.poses_matrix()[0][2, 3] - low.poses_matrix()[0][2, 3]
    assert dz == pytest.approx(1.2, abs=0.02)
    # The same road just ahead lies a mounting height below each (levelled) sensor.
    def road_z(drive, setup):
        p = drive.scan(0)[:, :3] @ setup.extrinsic.rotation().T
        road = p[(p[:, 0] > 8) & (p[:, 0] < 12) & (np.abs(p[:, 1]) < 1.5)]
        return float(np.median(road[:, 2]))
    at_kitti = road_z(KittiDrive(kitti.path), kitti_setup)
    for drive, setup in ((low, low_setup), (high, high_setup)):
        assert road_z(drive, setup) - at_kitti == pytest.approx(1.73 - setup.sensor_height, abs=0.03)
    assert len(low.scan(0)) < 0.35 * len(KittiDrive(kitti.path).scan(0))   # 16 of 64 beams


def _iou(a, b) -> float:
    both = a.visible & b.visible
    return float((a.occupied & b.occupied & both).sum() / max(((a.occupied | b.occupied) & both).sum(), 1))


# Occupied IoU over the cells both grids observe, against KITTI's HDL-64E at 1.73 m seeing the
# same scene (seed 3, drive 2, two frames, the paper's 256 x 256 grid). Measured: HDL-64E at
# 2.0 m 0.96 / 0.94; HDL-32E at 1.9 m 0.83 / 0.85; VLP-16 at 1.9 m 0.68 / 0.73, at 1.0 m
# 0.65 / 0.67, at 2.2 m tilted about 2 degrees 0.65 / 0.65; VLP-32C at 2.2 m 0.91 / 0.88;
# OS1-64 at 1.4 m 0.82 / 0.85; OS1-128 at 1.9 m tilted 0.94 / 0.93. Another scene (seed 4)
# seen by the same HDL-64E: 0.04 / 0.05.
AGREEMENT = [("hdl64e", 2.0, 0.0, 0.90), ("hdl32e", 1.9, 0.0, 0.75), ("vlp16", 1.9, 0.0, 0.55),
             ("vlp16", 1.0, 0.0, 0.55), ("vlp16", 2.2, 2.0, 0.55), ("vlp32c", 2.2, 0.0, 0.75),
             ("os1-64", 1.4, 0.0, 0.75), ("os1-128", 1.9, 2.0, 0.85)]
DIFFERENT_SCENE = 0.15


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference")
    _, drive, setup = _drive(tmp, SensorMix(), 2)
    other = _drive(tmp, SensorMix(), 2, seed=4)[1]
    spec = GridSpec()
    return (DriveGrids(drive, spec, BASE).grids(range(2)),
            DriveGrids(other, spec, BASE).grids(range(2)))


@pytest.mark.parametrize("name,height,tilt,threshold", AGREEMENT)
def test_one_scene_seen_by_each_preset_has_the_same_static_structure(reference, tmp_path, name,
                                                                     height, tilt, threshold):
    ref, other = reference
    _, drive, setup = _drive(tmp_path, _mix(name, height, tilt), 2)
    config = preprocess_for_setup(BASE, setup)
    grids = DriveGrids(drive, GridSpec(), config).grids(range(2))
    scores = [_iou(r, g) for r, g in zip(ref, grids)]
    assert min(scores) > threshold, scores
    assert max(_iou(r, o) for r, o in zip(ref, other)) < DIFFERENT_SCENE
    assert all(g.visible.sum() > 0.5 * r.visible.sum() for r, g in zip(ref, grids))


def test_a_mixed_set_records_the_setups_it_mixes(tmp_path):
    root, dataset = tmp_path / "raw", tmp_path / "dataset"
    assert prepare_main(["synth", "--drives", "2", "--frames", "20", "--seed", "1",
                         "--sensors", "vlp16,os1-64", "--heights", "1.4:2.2", "--tilt-deg", "1",
                         "--out", str(root), "--rows", "64", "--cols", "64",
                         "--resolution", "0.8"]) == 0
    assert prepare_main(["kitti", "--root", str(root), "--out", str(dataset),
                         "--rows", "64", "--cols", "64", "--resolution", "0.8"]) == 0
    manifest = read_dataset_manifest(dataset)
    setups = manifest["sensor_setups"]
    assert sorted(setups) == sorted({s["drive"] for s in manifest["segments"]})
    assert len(setups) == 2
    for setup in setups.values():
        assert setup["lidar"]["name"] in ("vlp16", "os1-64")
        assert 1.4 <= setup["sensor_height"] <= 2.2
        assert max(abs(setup["extrinsic"]["roll_deg"]), abs(setup["extrinsic"]["pitch_deg"])) <= 1
    assert manifest["preprocess"] == BASE.to_dict()
    assert prepare_main(["synth", "--drives", "1", "--frames", "1", "--sensors", "vlp64",
                         "--out", str(root)]) == 2


LIMITS = SensorLimits(sensor_height=(1.0, 2.2), fov_center_deg=(-0.49, -0.49),
                      fov_width_deg=(81.43, 81.43), camera_crop=(True,), beams=(16, 128),
                      vertical_fov_deg=(26.0, 46.0), horizontal_fov_deg=(360.0, 360.0),
                      tilt_deg=(0.0, 3.0))


@pytest.fixture(scope="module")
def limited_export(tmp_path_factory):
    src = tiny_export(tmp_path_factory, "diff2", "diff")
    md = dataclasses.replace(ExportedModel.load(src).metadata, sensor_limits=LIMITS)
    return with_metadata(src, tmp_path_factory.mktemp("sensor_limits") / "export", md)


@pytest.mark.parametrize("name,height,tilt", [("hdl64e", 1.73, 0.0), ("hdl32e", 2.0, 1.5),
                                              ("vlp16", 1.9, 1.5), ("vlp32c", 1.5, 1.5),
                                              ("os1-64", 1.2, 1.5), ("os1-128", 2.2, 1.5)])
def test_a_short_drive_of_each_preset_forecasts_through_the_runtime(limited_export, tmp_path,
                                                                    name, height, tilt):
    _, drive, setup = _drive(tmp_path, _mix(name, height, tilt), 11)
    predictor = StreamingPredictor.from_export_dir(limited_export, sensor=setup)
    assert predictor.preprocess == preprocess_for_setup(predictor.model.preprocess, setup)
    poses = vehicle_poses(drive.poses_matrix(), setup.extrinsic)
    forecast = None
    for i in range(drive.num_frames):
        result = predictor.push(drive.scan(i), poses[i], float(drive.timestamps[i]))
        forecast = result.forecast if result.forecast is not None else forecast
    assert forecast is not None
    prob = np.asarray(forecast.probs)
    assert prob.shape[1:] == predictor.model.spec.shape
    assert np.isfinite(prob).all() and (prob >= 0).all() and (prob <= 1).all()
    assert 0 < forecast.no_evidence.mean() < 1
    if name == "hdl64e":                # KITTI's own mount: the model's own preprocessing
        assert setup.lidar == HDL_64E and predictor.preprocess == predictor.model.preprocess
    else:
        assert predictor.preprocess.lidar == PRESETS[name] and setup.tilt_deg > 0


def test_streams_build_each_drive_for_its_own_setup(tmp_path):
    from ogm_datasets.streams import MIN_LENGTH, build_streams
    from ogm_infer.formulation import Formulation, RollingConfig

    _, drive, setup = _drive(tmp_path, _mix("vlp16", 1.9, tilt=2.0), MIN_LENGTH)
    manifest = build_streams([drive.path], tmp_path / "streams", GridSpec.centered(64, 64, 0.8),
                             BASE, Formulation(kind="rolling", rolling=RollingConfig()),
                             {"kind": "test"}, MIN_LENGTH, MIN_LENGTH, progress=False)
    assert manifest["sensor_setups"] == {drive.name: setup.to_dict()}
    assert manifest["preprocess"] == BASE.to_dict() and len(manifest["streams"]) == 1
