"""The driving-scene simulator: determinism, KITTI round trip, geometry of what the lidar sees."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from ogm_datasets.prepare import main
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig
from ogm_datasets.segments import read_dataset_manifest, read_segment
from ogm_datasets.sim.agents import TrafficConfig, plan_traffic
from ogm_datasets.sim.cli import SynthArgumentError, register, resolve
from ogm_datasets.sim.drive import SIMULATOR_VERSION, SimConfig, simulate_drive
from ogm_datasets.sim.ego import EGO_BOX_VELO, EgoConfig, plan_ego
from ogm_datasets.sim.kitti_writer import kitti_T_velo_imu
from ogm_datasets.sim.lidar import Lidar, LidarConfig
from ogm_datasets.sim.paths import Path as SimPath
from ogm_datasets.sim.primitives import MATERIAL_VEGETATION, MATERIAL_WALL, BoxSet, CylinderSet
from ogm_datasets.sim.roads import Road, RoadConfig, RoadNetwork, build_network
from ogm_datasets.sim.scene import SceneConfig, build_static
from ogm_datasets.sim.surface import Ground, build_surface
from ogm_datasets.sim.terrain import Terrain, TerrainConfig
from ogm_datasets.tracklets import boxes_to_mask
from ogm_infer.warp import NEAREST, warp_to_frame

FAST_LIDAR = LidarConfig(columns=1024)
FLAT = Terrain(np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def _files(drive: Path) -> dict[str, bytes]:
    return {str(p.relative_to(drive)): p.read_bytes() for p in sorted(drive.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def traffic_drive(tmp_path_factory):
    """A short drive with traffic, written and read back: on a road of two lanes a way with
    traffic keeping pace a lane over, so that moving cars are seen whole."""
    out = tmp_path_factory.mktemp("sim")
    cfg = SimConfig(frames=12, lidar=FAST_LIDAR, road=RoadConfig(p_two_lanes=1.0),
                    traffic=TrafficConfig(alongside=2.0), ego=EgoConfig(p_start_standing=0.0))
    truth = simulate_drive(cfg, seed=7, drive=1, out_root=out)
    return cfg, truth, KittiDrive(truth.path)


def test_same_seed_same_files_other_seed_other_drive(tmp_path, traffic_drive):
    cfg, truth, _ = traffic_drive
    # ... whatever OpenCV thread count the calling process has (one thread made other bytes).
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1 if previous != 1 else 4)
    try:
        again = simulate_drive(cfg, seed=7, drive=1, out_root=tmp_path / "a")
    finally:
        cv2.setNumThreads(previous)
    assert _files(again.path) == _files(truth.path)
    other = simulate_drive(cfg, seed=8, drive=1, out_root=tmp_path / "b")
    a = np.fromfile(truth.path / "velodyne_points/data/0000000000.bin", dtype=np.float32)
    b = np.fromfile(other.path / "velodyne_points/data/0000000000.bin", dtype=np.float32)
    assert a.shape != b.shape or not np.array_equal(a, b)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, cos)))


def test_reader_recovers_the_oxts_poses(traffic_drive):
    _, truth, drive = traffic_drive
    assert drive.num_frames == 12
    P = drive.poses_matrix()
    assert np.abs(P[:, :3, 3] - truth.oxts_velo_poses[:, :3, 3]).max() < 0.01
    for got, want in zip(P, truth.oxts_velo_poses):
        assert _angle_deg(got, want) < 0.01
    for got, want in zip(drive.poses(), truth.oxts_velo_poses):
        w = Pose2D.from_matrix4(want)
        assert abs(math.remainder(got.yaw - w.yaw, 2 * math.pi)) < math.radians(0.01)
    # Timestamps at 10 Hz; the lidar sits 1.73 m above the road like KITTI's.
    assert np.allclose(np.diff(drive.timestamps), 0.1, atol=1e-6)
    x, y, z = truth.velo_poses[0, :3, 3] + truth.origin
    assert float(z - truth.terrain.height(x, y)) == pytest.approx(1.73, abs=0.01)


def test_oxts_poses_err_by_packet_timing_and_drift_only():
    """The pose the OXTS files give a scan is the true one up to the packet's timing (at most
    half a 100 Hz period off the scan) and a slow drift; without either it is the true pose."""
    ego = EgoConfig(p_start_standing=0.0, speed_min_kmh=40.0, p_traffic_stop=0.0,
                    p_stop_at_intersection=0.0)
    cfg = SimConfig(frames=6, lidar=FAST_LIDAR, ego=ego)
    truth = simulate_drive(cfg, seed=7, drive=1, out_root=None)
    steps = lambda T: np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    true_steps, oxts_steps = steps(truth.velo_poses), steps(truth.oxts_velo_poses)
    speed = true_steps / 0.1
    assert speed.min() > 5.0, "the ego must move for the timing error to show"
    # A step spans two packets, each up to 5 ms off; the drift adds a few mm per frame.
    bound = 2 * 0.005 * (speed + 1.0) + 6 * ego.oxts_drift_m
    err = np.abs(oxts_steps - true_steps)
    assert (err <= bound).all()
    assert err.max() > 0.01, "with 100 Hz packets the pose steps must jitter"
    exact = SimConfig(frames=6, lidar=FAST_LIDAR,
                      ego=dataclasses.replace(ego, oxts_rate_hz=0.0, oxts_drift_m=0.0,
                                              oxts_drift_deg=0.0))
    t = simulate_drive(exact, seed=7, drive=1, out_root=None)
    assert np.abs(t.velo_poses - truth.velo_poses).max() < 1e-9     # the same drive
    assert np.abs(t.oxts_velo_poses - t.velo_poses).max() < 1e-9


def test_oxts_velocity_and_gravity_are_consistent_with_the_poses(traffic_drive):
    _, truth, drive = traffic_drive
    vf = drive.oxts[:, 8]
    step = np.linalg.norm(np.diff(truth.imu_poses[:, :2, 3], axis=0), axis=1) / 0.1
    assert np.allclose(0.5 * (vf[1:] + vf[:-1]), step, atol=0.15)
    assert np.allclose(drive.oxts[:, 13], 9.81, atol=0.5)          # az: gravity, car upright


def test_every_agent_has_a_tracklet_in_the_velodyne_frame(traffic_drive):
    _, truth, drive = traffic_drive
    assert drive.tracklets is not None
    assert len(drive.tracklets) == sum(1 for a in truth.agents if a.present.any())
    assert len(truth.agents) > 0
    for tr, agent in zip(drive.tracklets, [a for a in truth.agents if a.present.any()]):
        assert tr.object_type == agent.label
        assert (tr.length, tr.width) == pytest.approx((agent.length, agent.width), abs=1e-5)
        k = tr.first_frame
        T_velo_world = np.linalg.inv(truth.velo_poses[k])
        ground = float(truth.terrain.height(agent.x[k], agent.y[k]))
        p = T_velo_world @ np.append(np.array([agent.x[k], agent.y[k], ground]) - truth.origin, 1.0)
        assert tr.poses[0, :3] == pytest.approx(p[:3], abs=1e-4)


def test_no_points_inside_the_ego_car(traffic_drive):
    cfg, _, drive = traffic_drive
    (x0, x1), (y0, y1), (z0, z1) = EGO_BOX_VELO
    for i in range(drive.num_frames):
        p = drive.scan(i)
        assert len(p) > 0.6 * cfg.lidar.columns * cfg.lidar.beams   # a full turn less sky, dropout
        inside = ((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
                  & (p[:, 2] > z0) & (p[:, 2] < z1))
        assert not inside.any(), f"frame {i}: {int(inside.sum())} points inside the ego car"


def test_moving_agent_box_and_its_occupied_cells_coincide(traffic_drive):
    _, truth, drive = traffic_drive
    spec = GridSpec()
    builder = GridBuilder(spec, PreprocessConfig())
    ring = np.ones((11, 11), np.uint8)          # 1 m around a box
    checked = 0
    for i in range(drive.num_frames):
        grid = builder(drive.scan(i))
        boxes = drive.object_boxes(i)
        for b in boxes:
            agent_moving = [a for a in truth.agents if a.present.any()][b.track_id].moving
            if not agent_moving or b.object_type != "Car" or b.occlusion != 0 or b.truncation != 0:
                continue            # only cars seen whole by the lidar, inside the camera's view
            fp = b.footprint()
            if not ((fp[:, 0] > 4.0).all() and (fp[:, 0] < spec.x_max - 1.0).all()
                    and (np.abs(fp[:, 1]) < spec.y_max - 1.0).all()):
                continue            # whole box in the grid, clear of the blind ring
            mask = boxes_to_mask([b], spec)
            near = cv2.dilate(mask.view(np.uint8), ring).astype(bool)
            # Cells next to another labelled object are that object's to explain.
            others = boxes_to_mask([o for o in boxes if o.track_id != b.track_id], spec)
            others = cv2.dilate(others.view(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            on_box = grid.occupied & cv2.dilate(mask.view(np.uint8),
                                                np.ones((3, 3), np.uint8)).astype(bool)
            around = grid.occupied & near & ~others
            assert on_box.sum() >= 3, f"frame {i}: a visible car with no occupied cells"
            assert (on_box & ~others).sum() >= 0.9 * around.sum(), \
                f"frame {i}: occupied cells near the car lie off its box"
            checked += 1
    assert checked >= 3, "the drive must show moving cars for this test to mean anything"


def test_turning_drive_static_structure_stays_put_after_the_warp(tmp_path):
    """The rotation test the real sample cannot give: through a 90-degree turn, static
    structure seen earlier lands on the same cells once warped into the last frame."""
    cfg = SimConfig(
        frames=50, lidar=FAST_LIDAR,
        road=RoadConfig(p_intersection=1.0, p_curve=0.0, p_turn_at_intersection=1.0,
                        straight_min=10.0, straight_max=10.0, p_parking=0.0),
        ego=EgoConfig(start_s=95.0, p_stop_at_intersection=0.0, p_start_standing=0.0,
                      p_traffic_stop=0.0, speed_min_kmh=30.0),
        traffic=TrafficConfig(oncoming=0, same_direction=0, overtakers=0, cross_per_intersection=0,
                              cyclists=0, walkers=0, crossers=0),
        scene=SceneConfig(frontage_weights=(1.0, 0.0, 0.0, 0.0)))
    truth = simulate_drive(cfg, seed=3, drive=1, out_root=tmp_path)
    drive = KittiDrive(truth.path)
    poses = drive.poses()
    turned = abs(math.degrees(math.remainder(poses[-1].yaw - poses[0].yaw, 2 * math.pi)))
    assert turned > 30.0, f"the drive must turn for this test to mean anything ({turned:.1f} deg)"
    # All around the car (the camera's view would hardly overlap across a 90-degree turn).
    spec = GridSpec(rows=128, cols=128, resolution=0.4, x_min=-25.6, y_min=-25.6)
    builder = GridBuilder(spec, PreprocessConfig(fov_width_deg=360.0))
    last = builder(drive.scan(drive.num_frames - 1))
    target = cv2.dilate(last.occupied.view(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    for i in (0, 15, 30):
        g = builder(drive.scan(i))
        for pose, should_match in ((poses[i], True), (Pose2D(poses[i].x, poses[i].y, poses[-1].yaw), False)):
            moved = warp_to_frame(g.occupied, spec, pose, poses[-1], NEAREST)
            seen = moved & last.visible
            if should_match:
                assert seen.sum() > 30
            share = (seen & target).sum() / max(seen.sum(), 1)
            if should_match:
                assert share > 0.85, f"frame {i}: only {share:.0%} of warped structure matches"
            elif abs(math.remainder(poses[i].yaw - poses[-1].yaw, 2 * math.pi)) > math.radians(15):
                assert share < 0.6, f"frame {i}: the wrong rotation matches too well ({share:.0%})"


def test_ray_caster_geometry_wall_left_and_pole_ahead():
    """A wall 10 m to the left and a pole 20 m ahead on flat ground, sensor 1.73 m up."""
    cfg = LidarConfig(columns=720, range_noise=0.0, dropout=0.0, rolling_shutter=False)
    lidar = Lidar(cfg)
    T = np.eye(4)
    T[2, 3] = 1.73
    poses = np.repeat(T[None], cfg.columns, axis=0)
    wall = BoxSet.of([(0.0, 10.2, 0.0, 30.0, 0.4, 0.0, 3.0, 0.0, 0.4, MATERIAL_WALL)])
    pole = CylinderSet.of([(20.0, 0.0, 0.2, 0.0, 6.0, 0.0, 0.5, MATERIAL_WALL)])
    flat = Terrain(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    p = lidar.scan(poses, wall, pole, flat, np.random.default_rng(0))
    on_wall = (np.abs(p[:, 1] - 10.0) < 0.01) & (np.abs(p[:, 0]) < 15) & (p[:, 2] > -1.7)
    assert on_wall.sum() > 100
    assert not ((p[:, 1] > 10.01) & (np.abs(p[:, 0]) < 14) & (p[:, 2] < 1.2)).any()  # shadowed
    on_pole = np.hypot(p[:, 0] - 20.0, p[:, 1]) < 0.21
    assert on_pole.sum() > 20 and (p[on_pole, 0] < 20.0).all()   # the near side
    ground = (p[:, 2] < -1.6) & (p[:, 1] < 9.9) & ~on_pole
    assert np.allclose(p[ground, 2], -1.73, atol=1e-5)
    r_ground = np.hypot(p[ground, 0], p[ground, 1])
    assert r_ground.min() == pytest.approx(1.73 / math.tan(math.radians(24.33)), rel=0.01)


def _straight_road(lanes: int = 1) -> RoadNetwork:
    """A road along +x through the origin, 200 m each way."""
    return RoadNetwork(Road(SimPath.from_pieces(-200.0, 0.0, 0.0, [(400.0, 0.0)]), lanes, 3.5, False),
                       (), ())


def _sensor_poses(cfg: LidarConfig, y: float = -1.75) -> np.ndarray:
    T = np.eye(4)
    T[1, 3], T[2, 3] = y, 1.73
    return np.repeat(T[None], cfg.columns, axis=0)


def test_kerb_and_verge_lift_the_ground_beside_the_road():
    """Seen from the right-hand lane of a flat road: returns on the road at -1.73 m (less the
    camber), on the pavement a kerb higher, and only on the verge does low vegetation reach
    past the obstacle threshold, making occupied cells where the flat road made none."""
    net = _straight_road()
    track = np.array([[-60.0, -1.75], [60.0, -1.75]])
    cfg = LidarConfig(columns=720, range_noise=0.0, dropout=0.0, rolling_shutter=False)
    lidar = Lidar(cfg)
    kerb, sidewalk, half = 0.12, 3.0, 3.5
    plain = build_surface(np.random.default_rng(0), net, track, sidewalk, camber=0.02, kerb=kerb,
                          relief=0.0, relief_scale=10.0, cover=0.0, cover_height=0.5,
                          cover_band=8.0, roughness=0.0)
    p = lidar.scan(_sensor_poses(cfg), BoxSet.empty(), CylinderSet.empty(), Ground(FLAT, plain),
                   np.random.default_rng(0))
    y_world = p[:, 1] - 1.75
    near = (np.abs(p[:, 0]) < 15.0)
    gutter = -1.73 - 0.02 * half
    on_road = near & (np.abs(y_world) < 1.0)
    assert np.allclose(p[on_road, 2], -1.73 - 0.02 * np.abs(y_world[on_road]), atol=0.01)
    pavement = near & (y_world > half + 0.3) & (y_world < half + sidewalk - 0.3)
    assert pavement.sum() > 20
    # The ray caster meets the ground on a profile sampled every 0.36 m near the car, so rays
    # by the kerb land on its ramp.
    assert (np.abs(p[pavement, 2] - (gutter + kerb)) < 0.01).mean() > 0.8

    spec = GridSpec(rows=128, cols=128, resolution=0.4, x_min=-25.6, y_min=-25.6)
    builder = GridBuilder(spec, PreprocessConfig(fov_width_deg=360.0))
    assert not builder(p).occupied.any()
    grassy = build_surface(np.random.default_rng(0), net, track, sidewalk, camber=0.02, kerb=kerb,
                           relief=0.0, relief_scale=10.0, cover=0.5, cover_height=0.5,
                           cover_band=8.0, roughness=0.0)
    q = lidar.scan(_sensor_poses(cfg), BoxSet.empty(), CylinderSet.empty(), Ground(FLAT, grassy),
                   np.random.default_rng(0))
    qy = q[:, 1] - 1.75
    grid = builder(q)
    assert grid.occupied.sum() > 10
    xc, yc = spec.cell_centers()
    on_verge = np.abs(yc - 1.75) > half + sidewalk - 0.5
    assert not (grid.occupied & ~on_verge).any()
    tall = q[:, 2] > gutter + kerb + 0.2
    assert tall.any() and (np.abs(qy[tall]) > half + sidewalk).all()
    assert (np.abs(qy[tall]) < half + sidewalk + 8.0 + 2.5).all()    # within the cover band


def test_porous_shapes_keep_their_holes_from_scan_to_scan():
    """A hedge lets the same rays through on every turn, about as many as its porosity says."""
    # A long reach: no return is lost to range, so the two turns differ only where rays pass.
    cfg = LidarConfig(columns=720, range_noise=0.0, dropout=0.0, rolling_shutter=False,
                      max_range=1000.0)
    lidar = Lidar(cfg)
    hedge = BoxSet.of([(10.0, 0.0, 0.0, 1.0, 20.0, 0.0, 2.0, 0.4, 0.5, MATERIAL_VEGETATION)])
    wall = BoxSet.of([(20.0, 0.0, 0.0, 1.0, 40.0, 0.0, 4.0, 0.0, 0.5, MATERIAL_WALL)])
    both = BoxSet.concat([hedge, wall])
    scans = [lidar.scan(_sensor_poses(cfg, 0.0), both, CylinderSet.empty(), FLAT,
                        np.random.default_rng(k)) for k in (1, 2)]
    near = [q[np.linalg.norm(q[:, :3], axis=1) < 50.0, :3] for q in scans]
    assert np.array_equal(near[0], near[1])
    p = scans[0]
    # Rays that meet the hedge (2 m tall at 10 m) and, passing, the wall (4 m tall at 20 m).
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    ahead = (np.abs(np.degrees(np.arctan2(p[:, 1], p[:, 0]))) < 30) & (el > -2.4) & (el < -0.1)
    assert ahead.sum() > 300
    through = (p[ahead, 0] > 19.0).mean()
    assert 0.3 < through < 0.5


def test_calibration_residuals_part_the_rings_of_neighbouring_lasers():
    """On flat ground every laser's ring lies at -1.73 m without residuals; with them, rings
    20 m out sit centimetres apart (the real sample's rings do), and the same rng gives the
    same sensor."""
    cfg = LidarConfig(columns=360, range_noise=0.0, dropout=0.0, rolling_shutter=False,
                      beam_elevation_sigma_deg=0.05, beam_range_sigma=0.01)
    poses = _sensor_poses(cfg, 0.0)
    ideal = Lidar(cfg).scan(poses, BoxSet.empty(), CylinderSet.empty(), FLAT, np.random.default_rng(0))
    assert np.allclose(ideal[:, 2], -1.73, atol=1e-5)
    real_like = [Lidar(cfg, np.random.default_rng(5)).scan(poses, BoxSet.empty(), CylinderSet.empty(),
                                                         FLAT, np.random.default_rng(0)) for _ in (0, 1)]
    assert np.array_equal(real_like[0], real_like[1])
    p = real_like[0]
    r = np.hypot(p[:, 0], p[:, 1])
    far = (r > 15) & (r < 30)
    assert 0.01 < np.std(p[far, 2]) < 0.1
    assert np.abs(p[:, 2] + 1.73).max() < 0.3


def test_alongside_traffic_keeps_pace_a_lane_over():
    """On a road of two lanes a way, traffic of the ``alongside`` kind stays within a few car
    lengths of the ego in the neighbouring lane for most of a drive."""
    rng = np.random.default_rng(3)
    road = RoadConfig(p_two_lanes=1.0, p_intersection=0.0, p_curve=0.0, p_parking=0.0)
    ego_cfg = EgoConfig(p_start_standing=0.0, p_traffic_stop=0.0, speed_min_kmh=30.0,
                        p_inner_lane=0.0)
    times = 0.05 + 0.1 * np.arange(60)
    net = build_network(rng, road, 400.0)
    ego = plan_ego(rng, net, FLAT, kitti_T_velo_imu(), 6.1, ego_cfg)
    track = ego.imu_poses(np.linspace(0, 6.1, 25))[:, :2, 3]
    static = build_static(rng, net, FLAT, track, SceneConfig())
    none = dict(oncoming=0, same_direction=0, overtakers=0, cross_per_intersection=0, cyclists=0,
                walkers=0, crossers=0, density_min=1.0, density_max=1.0)
    agents = plan_traffic(rng, net, static, ego, times, TrafficConfig(alongside=3.0, **none))
    moving = [a for a in agents if a.moving]
    assert moving, "the alongside generator must place someone"
    ex, ey, eyaw = ego.footprint_at(times)
    for a in moving:
        dx, dy = a.x - ex, a.y - ey
        ahead = np.cos(eyaw) * dx + np.sin(eyaw) * dy
        left = -np.sin(eyaw) * dx + np.cos(eyaw) * dy
        assert np.allclose(left[a.present], 3.5, atol=0.5)    # the sensor is 0.3 m off the IMU
        assert (np.abs(ahead[a.present]) < 25.0).mean() > 0.8


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="frames"):
        SimConfig(frames=0)
    with pytest.raises(ValueError, match="date"):
        SimConfig(date="26-09-2011")
    with pytest.raises(ValueError, match="seed"):
        simulate_drive(SimConfig(frames=1), seed=-1, drive=1, out_root=None)
    with pytest.raises(ValueError, match="drive"):
        simulate_drive(SimConfig(frames=1), seed=0, drive=0, out_root=None)
    with pytest.raises(ValueError, match="columns"):
        LidarConfig(columns=4)
    with pytest.raises(ValueError, match="elevation"):
        LidarConfig(upper_top_deg=-30.0)
    with pytest.raises(ValueError, match="turn_radius_min"):
        RoadConfig(turn_radius_min=3.0)
    with pytest.raises(ValueError, match="max_slope"):
        TerrainConfig(max_slope=0.5)
    with pytest.raises(ValueError, match="speed_max_kmh"):
        EgoConfig(speed_max_kmh=200.0)
    with pytest.raises(ValueError, match="column poses"):
        Lidar(LidarConfig(columns=64)).scan(np.zeros((10, 4, 4)), BoxSet.empty(),
                                            CylinderSet.empty(), Terrain.random(
                                                np.random.default_rng(0), TerrainConfig()),
                                            np.random.default_rng(0))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    for argv, message in ((["synth", "--out", str(tmp_path)], "--drives"),
                          (["synth", "--out", str(tmp_path), "--drives", "0", "--frames", "5"], "--drives"),
                          (["synth", "--out", str(tmp_path), "--demo", "--frames", "-1"], "--frames"),
                          (["synth", "--out", str(tmp_path), "--demo", "--workers", "0"], "--workers"),
                          (["synth", "--out", str(tmp_path), "--demo", "--config",
                            str(tmp_path / "missing.json")], "missing")):
        with pytest.raises(SynthArgumentError, match=message):
            resolve(parser.parse_args(argv))


def test_config_round_trips_through_dict():
    cfg = SimConfig(frames=33, lidar=FAST_LIDAR, scene=SceneConfig(frontage_weights=(1.0, 2.0, 0.0, 1.0)))
    assert SimConfig.from_dict(cfg.to_dict()) == cfg


def test_realism_figures_on_small_numbers(tmp_path, kitti_root):
    """ogm-prepare realism on a few frames: simulated scans and grids in the real sample's
    range (the cut of the real sample applied to the simulated scans)."""
    from ogm_datasets.sim import realism as rc
    for d in (1, 2):
        simulate_drive(SimConfig(frames=4), seed=11, drive=d, out_root=tmp_path)
    spec, config = GridSpec(), PreprocessConfig()
    real = rc.collect(find_drives(kitti_root), False, spec, config, max_frames=4)
    sim = rc.collect(find_drives(tmp_path), True, spec, config, max_frames=None)
    assert sim.frames == 8 and len(sim.changed) == 6
    assert 0.7 < np.mean(sim.points) / np.mean(real.points) < 1.3
    assert 0.3 < np.mean(sim.occupied) / np.mean(real.occupied) < 3.0
    assert 0.3 < np.mean(sim.visible) / np.mean(real.visible) < 2.0
    share_real = np.sum(real.ranges, axis=0) / np.sum(real.ranges)
    share_sim = np.sum(sim.ranges, axis=0) / np.sum(sim.ranges)
    assert np.abs(share_sim - share_real).max() < 0.15
    table = rc.table(real, sim)
    assert table.startswith("| measure | real KITTI sample | simulated | simulated / real")
    rows = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines()}
    assert rows["points per scan (x >= -5 m)"].endswith("| yes |")


def test_synth_command_builds_segments_and_drops_the_scans(tmp_path):
    config = tmp_path / "sim.json"
    config.write_text(json.dumps(SimConfig(lidar=FAST_LIDAR).to_dict()))
    argv = ["synth", "--drives", "1", "--frames", "20", "--seed", "4", "--out", str(tmp_path / "raw"),
            "--segments", str(tmp_path / "ds"), "--config", str(config), "--rows", "64",
            "--cols", "64", "--resolution", "0.4"]
    assert main(argv) == 0
    manifest = read_dataset_manifest(tmp_path / "ds")
    assert [s["drive"] for s in manifest["segments"]] == ["2001_01_01_drive_0001"]
    assert manifest["source"]["seed"] == 4
    assert manifest["source"]["simulator_version"] == SIMULATOR_VERSION
    seg = read_segment(tmp_path / "ds" / manifest["segments"][0]["file"])
    assert seg["ogm"].shape == (20, 64, 64) and seg["objects"].shape == (20, 64, 64)
    assert not (tmp_path / "raw" / "2001_01_01" / "2001_01_01_drive_0001_sync").exists()
    assert main(argv) == 0                      # a re-run finds the drive done
    assert read_dataset_manifest(tmp_path / "ds")["segments"] == manifest["segments"]
    assert main(["synth", "--out", str(tmp_path), "--drives", "0", "--frames", "5"]) == 2
    # A dataset of another simulator version takes no segments of this one.
    old = dict(manifest, source=dict(manifest["source"], simulator_version=SIMULATOR_VERSION - 1))
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps(old))
    assert main(argv + ["--drives", "2"]) == 2
    assert read_dataset_manifest(tmp_path / "ds")["segments"] == manifest["segments"]


def test_calibration_files_are_replaced_whole_and_left_alone_when_current(tmp_path):
    """Every drive's worker writes its date folder's calibration while the parent reads it to
    segment finished drives: a stale file is replaced by a rename (no part file left behind) and
    a current one is not rewritten, so a reader never meets a truncated file."""
    from ogm_datasets.sim.kitti_calib import CALIB_CAM_TO_CAM
    from ogm_datasets.sim.kitti_writer import write_calib

    (tmp_path / "calib_cam_to_cam.txt").write_text("calib_time: stale\n")
    write_calib(tmp_path)
    path = tmp_path / "calib_cam_to_cam.txt"
    assert path.read_text() == CALIB_CAM_TO_CAM
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"]
    inode = path.stat().st_ino
    write_calib(tmp_path)
    assert path.stat().st_ino == inode
