"""What a sensor setup decides: setups and limits as data (format 1.5), the check of a setup
against a model's limits, the preprocessing derived from a setup, and the extrinsic applied
before gridding."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from ogm_infer.errors import ConfigError, ConfigMismatch
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_infer.lidar_presets import HDL_64E, OS1_64, OS1_128, PRESETS, VLP_16
from ogm_infer.lidar_spec import LidarSpec
from ogm_infer.scan_to_grid import GridBuilder, GridPlacement, PreprocessConfig
from ogm_infer.sensor import (EvaluationOverride, Extrinsic, SensorLimits, SensorSetup,
                              SetupOutsideLimits, check_setup)
from ogm_infer.sensor_preprocess import (REFERENCE, accept_setup, derive,
                                         preprocess_for_setup)

KITTI = PreprocessConfig().sensor_setup()


def _setup(lidar: LidarSpec = HDL_64E, height: float = 1.73, **kw) -> SensorSetup:
    return dataclasses.replace(KITTI, sensor_height=height, lidar=lidar, **kw)


# --- the setup as data ---------------------------------------------------------------------------

def test_kittis_setup_is_the_default_and_its_records_keep_their_old_keys():
    assert KITTI.lidar == HDL_64E and KITTI.extrinsic.is_identity and KITTI.camera_crop
    # The format 1.5 fields are not written for KITTI's setup: manifests and metadata of KITTI
    # models stay byte for byte what they were.
    assert set(PreprocessConfig().to_dict()) == {
        "azimuth_bins", "blind_radius", "fov_center_deg", "fov_width_deg", "ground_block_size",
        "ground_margin", "ground_max_step", "ground_median_size", "ground_method",
        "ground_step_passes", "height_max", "height_min", "max_range", "min_points_per_cell",
        "ray_dilation_bins", "sensor_height"}
    assert PreprocessConfig(ground_fill_radius=2).to_dict()["ground_fill_radius"] == 2
    other = PreprocessConfig().with_sensor(_setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=2.0)))
    d = json.loads(json.dumps(other.to_dict()))
    assert d["lidar"]["name"] == "vlp16" and d["extrinsic"]["pitch_deg"] == 2.0
    assert PreprocessConfig.from_dict(d) == other
    assert other.sensor_setup() == _setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=2.0))


def test_the_extrinsic_is_rz_ry_rx_and_reads_back_from_a_matrix():
    e = Extrinsic(x=1.2, y=-0.3, z=0.8, roll_deg=2.0, pitch_deg=-3.0, yaw_deg=90.0)
    R = e.rotation()
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # yaw 90: the sensor's +x is the vehicle's +y.
    assert np.allclose(Extrinsic(yaw_deg=90.0).rotation() @ [1, 0, 0], [0, 1, 0])
    # pitch down (positive about y) tips the sensor's +x below the horizon.
    assert (Extrinsic(pitch_deg=5.0).rotation() @ [1, 0, 0])[2] < 0
    back = Extrinsic.from_matrix(e.matrix())
    assert all(math.isclose(getattr(back, f), getattr(e, f), abs_tol=1e-9)
               for f in ("x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg"))
    assert Extrinsic(roll_deg=3.0, pitch_deg=4.0).tilt_deg == pytest.approx(
        math.degrees(math.acos(math.cos(math.radians(3)) * math.cos(math.radians(4)))))
    with pytest.raises(ConfigError, match="within \\+-90"):
        Extrinsic(pitch_deg=120.0)


# --- limits --------------------------------------------------------------------------------------

LIMITS = SensorLimits(sensor_height=(1.4, 2.2), fov_center_deg=(-1.0, 1.0),
                      fov_width_deg=(80.0, 82.0), camera_crop=(True,), beams=(16, 64),
                      vertical_fov_deg=(26.0, 46.0), horizontal_fov_deg=(360.0, 360.0),
                      tilt_deg=(0.0, 3.0))


def test_limits_accept_a_setup_inside_and_name_each_limit_and_value_outside():
    assert check_setup(_setup(VLP_16, 1.9), KITTI, LIMITS) == ()
    assert check_setup(_setup(OS1_64, 2.1, extrinsic=Extrinsic(pitch_deg=2.5)), KITTI, LIMITS) == ()
    with pytest.raises(SetupOutsideLimits) as e:
        check_setup(_setup(OS1_128, 2.5, extrinsic=Extrinsic(roll_deg=4.0)), KITTI, LIMITS)
    assert isinstance(e.value, ConfigMismatch)
    assert [v.limit for v in e.value.violations] == ["sensor_height", "beams", "tilt_deg"]
    msg = str(e.value)
    assert "sensor_height 2.5 outside the model's [1.4, 2.2]" in msg
    assert "beams 128 outside the model's [16, 64]" in msg and "tilt_deg 4 outside" in msg
    with pytest.raises(SetupOutsideLimits, match=r"camera_crop False outside the model's \[True\]"):
        check_setup(_setup(camera_crop=False), KITTI, LIMITS)


def test_limits_of_format_1_2_leave_the_lidar_at_the_models_own():
    old = SensorLimits(sensor_height=(1.4, 2.2), fov_center_deg=(-1.0, 1.0), fov_width_deg=(80, 82))
    assert old.to_dict() == {"sensor_height": [1.4, 2.2], "fov_center_deg": [-1.0, 1.0],
                             "fov_width_deg": [80, 82]}
    assert check_setup(_setup(height=2.0), KITTI, old) == ()
    with pytest.raises(SetupOutsideLimits, match="beams 16 is not the model's own 64 .*"
                                                 "vertical_fov_deg 30 is not"):
        check_setup(_setup(VLP_16, 2.0), KITTI, old)
    with pytest.raises(SetupOutsideLimits, match="this model accepts only its own setup"):
        check_setup(_setup(VLP_16), KITTI, None)


def test_the_evaluation_override_builds_a_refused_setup_and_records_what_was_outside():
    vlp = _setup(VLP_16, 1.9)
    override = EvaluationOverride("per-setup evaluation of the shipped default")
    accepted = accept_setup(REFERENCE, None, vlp, override)
    assert accepted.override == override
    assert {v.limit for v in accepted.outside_limits} == {"sensor_height", "lidar"}
    assert accepted.preprocess == preprocess_for_setup(REFERENCE, vlp)
    assert accept_setup(REFERENCE, None, KITTI, override).override is None
    with pytest.raises(ConfigError, match="says why"):
        EvaluationOverride("  ")


def test_limits_spanning_a_training_mix():
    mix = [_setup(VLP_16, 1.4), _setup(OS1_64, 2.2, extrinsic=Extrinsic(pitch_deg=-2.0))]
    span = SensorLimits.spanning(mix)
    assert span.sensor_height == (1.4, 2.2) and span.beams == (16, 64)
    assert span.vertical_fov_deg == (30.0, 45.0) and span.tilt_deg[1] == pytest.approx(2.0)
    assert all(check_setup(s, mix[0], span) == () for s in mix)
    assert span.simulated_only == () and "simulated_only" not in span.to_dict()


def test_limits_widened_only_by_simulated_setups_are_marked_and_travel_with_the_limits():
    recorded = [KITTI, _setup(VLP_16, 1.6)]
    simulated = [_setup(OS1_64, 2.2), _setup(VLP_16, 1.5)]
    span = SensorLimits.spanning(recorded, simulated)
    assert span.sensor_height == (1.5, 2.2) and span.beams == (16, 64)
    # Beams 16..64 were seen on recorded drives; heights and the 45-degree OS1 only simulated.
    assert span.simulated_only == ("sensor_height", "vertical_fov_deg")
    assert SensorLimits.from_dict(json.loads(json.dumps(span.to_dict()))) == span
    assert span.to_dict()["simulated_only"] == ["sensor_height", "vertical_fov_deg"]
    # The mark changes nothing the limits accept.
    assert check_setup(_setup(OS1_64, 2.0), KITTI, span) == ()
    assert dataclasses.replace(span, simulated_only=()).outside(_setup(OS1_64, 2.0)) == {}
    with pytest.raises(ConfigError, match="besides the simulated ones"):
        SensorLimits.spanning([], simulated)
    with pytest.raises(ConfigError, match="names each stated limit once"):
        dataclasses.replace(span, simulated_only=("range",))
    with pytest.raises(ConfigError, match="names each stated limit once"):
        dataclasses.replace(span, tilt_deg=None, simulated_only=("tilt_deg",))


# --- derived preprocessing -----------------------------------------------------------------------

def test_kittis_setup_derives_exactly_todays_constants():
    d = derive(KITTI)
    assert d.to_dict() == {k: getattr(REFERENCE, k) for k in d.to_dict()}
    assert preprocess_for_setup(REFERENCE, KITTI) is REFERENCE


@pytest.mark.parametrize("name,height,expected", [
    # blind radius: height / tan(lowest beam), down to half a metre
    ("vlp16", 1.9, dict(blind_radius=7.0, azimuth_bins=1440, ground_fill_radius=4)),
    ("vlp16", 1.0, dict(blind_radius=3.5, azimuth_bins=1440, ground_fill_radius=4)),
    ("hdl64e", 1.9, dict(blind_radius=4.0, azimuth_bins=1440, ground_fill_radius=0)),
    ("hdl32e", 1.9, dict(blind_radius=3.0, azimuth_bins=1440, ground_fill_radius=3)),
    ("vlp32c", 2.2, dict(blind_radius=4.5, azimuth_bins=1440, ground_fill_radius=0)),
    ("os1-64", 1.9, dict(blind_radius=4.5, azimuth_bins=1024, ground_fill_radius=1)),
    ("os1-64", 1.2, dict(blind_radius=2.5, azimuth_bins=1024, ground_fill_radius=3)),
    ("os1-128", 1.9, dict(blind_radius=4.5, azimuth_bins=1024, ground_fill_radius=0)),
])
def test_each_setup_derives_its_blind_ring_bins_and_ground_fill(name, height, expected):
    # the ground fill: min(4, ceil(2 (ring gap ratio - 1))), the ratio of (median spacing of
    # the beams below the horizon / height) to the HDL-64E's at 1.73 m
    d = derive(_setup(PRESETS[name], height))
    assert {k: getattr(d, k) for k in expected} == expected
    lowest = -PRESETS[name].beams.lowest_deg
    assert d.blind_radius <= height / math.tan(math.radians(lowest)) < d.blind_radius + 0.5
    assert (d.ray_dilation_bins, d.min_points_per_cell, d.max_range) == (1, 1, 80.0)


def test_a_tilt_lifts_the_lowest_beam_and_widens_the_blind_ring():
    level = derive(_setup(VLP_16, 1.9)).blind_radius
    tilted = derive(_setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=3.0))).blind_radius
    assert tilted == 8.5 > level
    with pytest.raises(ConfigError, match="does not reach the road"):
        derive(_setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=-15.0)))


def test_a_denser_sensor_needs_more_returns_per_cell():
    dense = LidarSpec(name="dense", beams=HDL_64E.beams, azimuth_resolution_deg=0.06,
                      max_range=120.0)
    assert derive(_setup(dense)).min_points_per_cell == 3


def test_a_knob_the_trainer_set_by_hand_stays_for_another_setup():
    vlp = _setup(VLP_16, 1.9)
    derived = preprocess_for_setup(REFERENCE, vlp)
    assert (derived.blind_radius, derived.ground_fill_radius) == (7.0, 4)
    assert derived.sensor_setup() == vlp and derived.height_min == REFERENCE.height_min
    tuned = dataclasses.replace(REFERENCE, blind_radius=3.0)
    assert preprocess_for_setup(tuned, vlp).blind_radius == 3.0
    assert preprocess_for_setup(tuned, vlp).ground_fill_radius == 4


# --- the extrinsic and the field of view in the grid builder ---------------------------------------

SPEC = GridSpec.centered(rows=100, cols=100, resolution=0.2)    # 20 m ahead, +-10 m
ALL = PreprocessConfig(camera_crop=False)


def _world_scan(rng, sensor_xy=(0.0, 0.0)) -> np.ndarray:
    """A flat road 1.73 m below the sensor, a wall and a post, in the vehicle frame, sampled
    on rings around ``sensor_xy``."""
    sx, sy = sensor_xy
    r, az = np.meshgrid(np.arange(4.0, 30.0, 0.3), np.radians(np.arange(-180, 180, 0.25)))
    ground = np.stack([sx + (r * np.cos(az)).ravel(), sy + (r * np.sin(az)).ravel(),
                       np.full(r.size, -1.73)], 1)
    wall = np.stack([np.full(3000, 15.1), rng.uniform(-6, 2, 3000), rng.uniform(-1.7, 0.5, 3000)], 1)
    a = rng.uniform(0, 2 * np.pi, 800)
    post = np.stack([8 + 0.3 * np.cos(a), 4 + 0.3 * np.sin(a), rng.uniform(-1.7, 0.3, 800)], 1)
    return np.concatenate([ground, wall, post])


def _points(xyz: np.ndarray) -> np.ndarray:
    return np.column_stack([xyz, np.zeros(len(xyz))]).astype(np.float32)


def _in_sensor_frame(xyz_vehicle: np.ndarray, e: Extrinsic) -> np.ndarray:
    T = np.linalg.inv(e.matrix())
    return xyz_vehicle @ T[:3, :3].T + T[:3, 3]


def test_a_tilted_and_yawed_sensor_gives_the_level_sensors_grid():
    xyz = _world_scan(np.random.default_rng(1))
    level = GridBuilder(SPEC, ALL)(_points(xyz))
    e = Extrinsic(roll_deg=1.5, pitch_deg=-2.5, yaw_deg=180.0)
    mounted = GridBuilder(SPEC, dataclasses.replace(ALL, extrinsic=e))
    tilted = mounted(_points(_in_sensor_frame(xyz, e)))
    # The same grid but for a handful of cells on float32 rounding edges.
    assert (tilted.occupied != level.occupied).sum() <= 3
    assert (tilted.visible != level.visible).sum() <= 10
    assert level.occupied.sum() > 40
    # Read without its extrinsic, the tilted scan's road turns into obstacles.
    wrong = GridBuilder(SPEC, ALL)(_points(_in_sensor_frame(xyz, e)))
    assert (wrong.occupied != level.occupied).sum() > 50


def test_an_offset_sensor_grids_in_the_vehicle_frame_and_casts_rays_from_itself():
    rng = np.random.default_rng(2)
    e = Extrinsic(x=1.5, y=0.5, z=0.3)
    xyz = _world_scan(rng, sensor_xy=(1.5, 0.5))
    xyz[:, 2] += 0.3                            # the sensor sits 0.3 m above the vehicle origin
    mounted = GridBuilder(SPEC, dataclasses.replace(ALL, extrinsic=e))
    frame = mounted(_points(_in_sensor_frame(xyz, e)))
    row, col = SPEC.metric_to_cell(np.array([15.1, 15.1 + 1.5]), np.array([0.0, 0.0]))
    assert frame.occupied[row[0], col[0]]           # the wall at vehicle x = 15.1 m
    assert not frame.occupied[row[1], col[1]]
    # The blind ring is centred on the sensor: 3 m from the vehicle origin is 1.5 m from it.
    r, c = SPEC.metric_to_cell(np.array([1.5 + 3.0, 1.5 + 4.0]), np.array([0.5, 0.5]))
    assert not frame.visible[r[0], c[0]] and frame.visible[r[1], c[1]]
    # The rolling frame's placements compose with the mount: a whole-cell shift of the lattice
    # shifts the grid by whole cells.
    pts = _points(_in_sensor_frame(xyz, e))
    a = mounted.build(pts, GridPlacement(Pose2D(0.0, 0.0, 0.0), row_offset=0, col_offset=0))
    b = mounted.build(pts, GridPlacement(Pose2D(0.0, 0.0, 0.0), row_offset=5, col_offset=0,
                                         raster_row_offset=0))
    assert np.array_equal(a.occupied, frame.occupied)
    assert np.array_equal(b.occupied[5:], a.occupied[:-5])


def test_the_flat_ground_lies_at_the_extrinsics_z_less_the_height():
    cfg = PreprocessConfig(ground_method="flat", camera_crop=False, extrinsic=Extrinsic(z=1.0))
    assert cfg.road_z == pytest.approx(-0.73) and PreprocessConfig().road_z == -1.73
    road = _points(np.array([[6.0, 0.1, -1.73], [6.0, 0.3, -1.2]]))    # sensor frame
    frame = GridBuilder(SPEC, cfg)(road)
    r, c = SPEC.metric_to_cell(np.array([6.0, 6.0]), np.array([0.1, 0.3]))
    assert not frame.occupied[r[0], c[0]] and frame.occupied[r[1], c[1]]


def test_the_observed_wedge_is_the_camera_within_the_lidars_own_field_of_view():
    assert PreprocessConfig().observed_wedge() == (-0.49, 81.43)
    assert ALL.observed_wedge() == (0.0, 360.0)
    front = dataclasses.replace(HDL_64E, name="front", horizontal_fov_deg=120.0)
    yawed = PreprocessConfig(lidar=front, extrinsic=Extrinsic(yaw_deg=30.0))
    centre, width = yawed.observed_wedge()        # camera -41.205..40.225, lidar -30..90
    assert (centre, width) == pytest.approx(((-30 + 40.225) / 2, 70.225))
    assert PreprocessConfig(lidar=front, camera_crop=False,
                            extrinsic=Extrinsic(yaw_deg=30.0)).observed_wedge() == (30.0, 120.0)
    with pytest.raises(ConfigError, match="do not overlap"):
        PreprocessConfig(lidar=front, extrinsic=Extrinsic(yaw_deg=180.0))
    # Cells outside the lidar's wedge are unknown.
    frame = GridBuilder(SPEC, PreprocessConfig(lidar=front, camera_crop=False,
                                               extrinsic=Extrinsic(yaw_deg=30.0)))(
        _points(_in_sensor_frame(_world_scan(np.random.default_rng(3)), Extrinsic(yaw_deg=30.0))))
    r, c = SPEC.metric_to_cell(np.array([10.0, 10.0]), np.array([-7.0, 7.0]))   # -35 and +35 deg
    assert not frame.visible[r[0], c[0]] and frame.visible[r[1], c[1]]


def test_the_ground_fill_keeps_an_obstacle_between_sparse_rings_an_obstacle():
    # Two rings of road 8 m apart, and between them a car's flank hit by one ring only, 0.75 m
    # above the road: its block holds no road return.
    az = np.radians(np.arange(-30, 30, 0.2))
    rings = [np.stack([r * np.cos(az), r * np.sin(az), np.full(az.size, -1.73)], 1) for r in (8.0, 16.0)]
    y = np.arange(-1.0, 1.0, 0.05)
    flank = np.stack([np.full(y.size, 12.1), y, np.full(y.size, -0.98)], 1)
    scan = _points(np.concatenate(rings + [flank]))
    r, c = SPEC.metric_to_cell(np.array([12.1]), np.array([0.0]))
    nearest = GridBuilder(SPEC, ALL)(scan)
    lowest = GridBuilder(SPEC, dataclasses.replace(ALL, ground_fill_radius=4))(scan)
    assert not nearest.occupied[r[0], c[0]]         # the flank lent its height: ground
    assert lowest.occupied[r[0], c[0]]


def test_a_model_of_another_setup_and_its_limits_travel_in_export_format_1_5(tmp_path_factory):
    from tiny_export import tiny_export

    from ogm_infer.export_format import FORMAT_VERSION, ModelMetadata
    from ogm_infer.exported_model import ExportedModel

    assert FORMAT_VERSION == "1.5"
    md = ExportedModel.load(tiny_export(tmp_path_factory, "diff2", "diff")).metadata
    vlp = preprocess_for_setup(md.preprocess, _setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=1.0)))
    md = dataclasses.replace(md, preprocess=vlp, sensor_limits=LIMITS)
    props = {g.name: md.to_props(g.name) for g in md.graphs}
    back = ModelMetadata.from_props(props, "x")
    assert back == md and back.preprocess.lidar == VLP_16 and back.sensor_limits.tilt_deg == (0.0, 3.0)
    assert ModelMetadata.from_dict(json.loads(json.dumps(md.to_dict()))) == md
    # A KITTI model's records hold no key a format 1.4 reader does not know.
    kitti_props = ExportedModel.load(tiny_export(tmp_path_factory, "diff2", "diff")).metadata \
        .to_props("diff_learner")
    assert set(json.loads(kitti_props["ogm.preprocess"])) == set(PreprocessConfig().to_dict())


def test_an_api_request_names_a_preset_or_an_ousters_metadata_and_the_mount():
    vlp = SensorSetup.from_request(KITTI, {"preset": "vlp16", "sensor_height": 1.9,
                                           "extrinsic": {"pitch_deg": 2.0}})
    assert vlp == _setup(VLP_16, 1.9, extrinsic=Extrinsic(pitch_deg=2.0))
    meta = {"lidar_mode": "1024x10", "beam_altitude_angles": [10.0, 0.0, -10.0]}
    assert SensorSetup.from_request(KITTI, {"ouster_metadata": meta}).lidar.beams.count == 3
    assert SensorSetup.from_request(KITTI, {}) == KITTI
    with pytest.raises(ConfigError, match=r"unknown keys \['height'\]"):
        SensorSetup.from_request(KITTI, {"height": 1.9})
    with pytest.raises(ConfigError, match="both name the lidar"):
        SensorSetup.from_request(KITTI, {"preset": "vlp16", "lidar": HDL_64E.to_dict()})
    with pytest.raises(ConfigError, match="no lidar preset 'vlp64'"):
        SensorSetup.from_request(KITTI, {"preset": "vlp64"})


def test_a_vehicle_pose_from_a_sensor_pose():
    e = Extrinsic(x=1.5, yaw_deg=90.0)
    T_world_vehicle = Pose2D(10.0, 5.0, 0.3)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0], [0, 0, 1]]
    T[:3, 3] = (10.0, 5.0, 0.0)
    got = e.vehicle_pose(T @ e.matrix())
    assert np.allclose(got.as_array(), T_world_vehicle.as_array())
