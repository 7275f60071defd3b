"""One simulated drive end to end: roads, terrain, ego, structure, traffic, scans, KITTI files.

Everything random in a drive comes from ``numpy.random.default_rng([seed, drive, stream])``, so
a drive is the same whichever process builds it and however many others are built beside it.
The scene is stream 0; the scans' noise, the ground's small-scale surface, the lidar's
calibration, the OXTS unit's errors and the drawn sensor mount (:mod:`.mount`) have streams of
their own, so that the scene does not depend on the sensor's settings nor the sensor on the
surface's: the same seed and drive seen by another lidar or from another mount is the same
scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ogm_infer.config_dict import DictConfig
from ..kitti import KittiCalib
from ..tracklets import Tracklet
from .agents import Agent, TrafficConfig, plan_traffic, shapes_at
from .ego import EgoConfig, EgoTrack, max_distance, plan_ego
from .kitti_writer import DriveWriter, kitti_T_velo_imu, oxts_packets
from .lidar import Lidar, LidarConfig
from .mount import SensorMix, draw_mount
from .primitives import BoxSet, CylinderSet
from .record import write_synth_record
from .roads import RoadConfig, RoadNetwork, build_network
from .scene import SceneConfig, StaticScene, build_static
from .surface import Ground, Surface, build_surface
from .terrain import Terrain, TerrainConfig

# Drives of different versions differ for the same seed and configuration: a dataset must come
# from one. 2: kerbs, cambered roads, verges with low vegetation (surface.py); lidar calibration
# residuals; OXTS packet timing and drift; more open streets; traffic alongside the ego.
SIMULATOR_VERSION = 2
# Karlsruhe, where KITTI was recorded; each drive starts somewhere within a few km.
BASE_LAT, BASE_LON, BASE_ALT = 49.01, 8.42, 115.0
# Drive d starts at 08:00 UTC on the date plus d times (its length + this gap).
DRIVE_GAP_S = 10.0
# Moving traffic is re-placed this many times per turn (every 22.5 degrees, 6.25 ms: a car at
# 50 km/h steps 9 cm between sectors).
TRAFFIC_SECTORS = 16


@dataclass(frozen=True)
class SimConfig(DictConfig):
    """Everything that shapes a simulated drive except the seed and the drive number."""

    frames: int = 100
    date: str = "2001_01_01"
    road: RoadConfig = field(default_factory=RoadConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    sensors: SensorMix = field(default_factory=SensorMix)
    # Motion profiles (MOTION_PROFILES) the drives mix: each drive draws one from a stream of
    # its own and applies it to this configuration. Empty: the configuration as it is. A set of
    # drives then keeps one configuration (a dataset's source records one) while its drives
    # drive like streets, highways of gentle curves and crossings with sharp turns.
    motions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [m for m in self.motions if m not in MOTION_PROFILES]
        if unknown:
            raise ValueError(f"SimConfig.motions: unknown profiles {unknown}; the profiles are "
                             f"{sorted(MOTION_PROFILES)}")
        if not isinstance(self.frames, int) or self.frames < 1:
            raise ValueError(f"SimConfig.frames must be a positive integer, got {self.frames!r}")
        parts = self.date.split("_")
        if len(parts) != 3 or not all(p.isdigit() for p in parts) or [len(p) for p in parts] != [4, 2, 2]:
            raise ValueError(f"SimConfig.date must look like YYYY_MM_DD, got {self.date!r}")

    def to_dict(self) -> dict:
        # motions only when set: configurations recorded before it existed stay equal to
        # today's, so their drives and datasets are still recognised as made with them.
        d = super().to_dict()
        if not self.motions:
            d.pop("motions")
        return d


def real_like_motion(cfg: SimConfig) -> SimConfig:
    """``cfg`` with the ego motion of real street drives (KITTI's residential and city runs):
    10-15 m/s, gentle curves that turn a few degrees a second (radius 120-400 m) between short
    straights (20-60 m, so that a drive of a few hundred scans meets its first curve), no
    right-angle turns at crossings, standing starts and stops of one to three seconds. The
    default configuration drives 15-60 km/h and turns 90 degrees at most intersections; its
    re-anchors are then set by the sharp turns, where a real drive's are set by slow drift."""
    road = replace(cfg.road, straight_min=20.0, straight_max=60.0, curve_radius_min=120.0,
                   curve_radius_max=400.0, curve_angle_min=8.0, curve_angle_max=30.0, p_curve=0.6,
                   p_intersection=0.25, p_turn_at_intersection=0.0)
    ego = replace(cfg.ego, speed_min_kmh=36.0, speed_max_kmh=54.0, p_traffic_stop=0.3,
                  p_stop_at_intersection=0.5, p_start_standing=0.3, dwell_min=1.0, dwell_max=3.0)
    return replace(cfg, road=road, ego=ego)


def gentle_curve_motion(cfg: SimConfig) -> SimConfig:
    """``cfg`` with real-like motion (:func:`real_like_motion`) on roads that are mostly long,
    gentle curves (radius 250-800 m, 20-60 degrees, about 1-3 degrees a second at 10-15 m/s)
    joined by short straights: a rolling frame re-anchored at a fixed heading drift or age then
    spends much of the drive one to a few degrees off the sensor's heading, which real streets
    do and the other profiles seldom do."""
    cfg = real_like_motion(cfg)
    road = replace(cfg.road, straight_min=10.0, straight_max=30.0, curve_radius_min=250.0,
                   curve_radius_max=800.0, curve_angle_min=20.0, curve_angle_max=60.0,
                   p_curve=0.85, p_intersection=0.1)
    return replace(cfg, road=road)


# ``ogm-prepare synth --motion``: each profile rewrites a configuration's road layout and ego
# motion; a drive's synth.json records the configuration it produced, so a drive of a profile
# is the same as one made from that configuration with --config.
MOTION_PROFILES: dict[str, Callable[[SimConfig], SimConfig]] = {
    "default": lambda cfg: cfg,
    "real-like": real_like_motion,
    "gentle-curves": gentle_curve_motion,
}


@dataclass(frozen=True, eq=False)
class DriveTruth:
    """What a drive was made of. Poses are in the KITTI world frame (first IMU at the origin),
    as the reader returns them."""

    path: Path | None
    timestamps: np.ndarray          # (F,) seconds since the epoch, sensor facing forward
    velo_poses: np.ndarray          # (F, 4, 4) T_world_velo, true
    imu_poses: np.ndarray           # (F, 4, 4) T_world_imu, true
    origin: np.ndarray              # (3,) the first IMU position in the simulation's own frame
    oxts_velo_poses: np.ndarray     # (F, 4, 4) T_world_velo as the OXTS files give it (their
                                    # first IMU pose at the origin): timing error and drift
    network: RoadNetwork
    terrain: Terrain
    surface: Surface
    static: StaticScene
    ego: EgoTrack
    agents: list[Agent]
    points_per_scan: np.ndarray     # (F,)


def drive_rng(seed: int, drive: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(drive), int(stream)])


# The drive's random stream that draws its motion profile from SimConfig.motions.
MOTION_STREAM = 7


def drive_config(cfg: SimConfig, seed: int, drive: int) -> tuple[SimConfig, str | None]:
    """The configuration drive ``drive`` is simulated with, and the motion profile it drew
    (None without a mix)."""
    if not cfg.motions:
        return cfg, None
    motion = cfg.motions[int(drive_rng(seed, drive, MOTION_STREAM).integers(len(cfg.motions)))]
    return MOTION_PROFILES[motion](replace(cfg, motions=())), motion


# OpenCV splits cv2.remap (the ground surface's lookups) into stripes when it has more than one
# thread and runs it whole with one, and the two differ in the last bits; so the drive of a seed
# would depend on the thread count of the process that simulates it. Every drive is simulated
# with this many, the striped path every multi-core machine takes by default.
OPENCV_THREADS = 2


def simulate_drive(cfg: SimConfig, seed: int, drive: int, out_root: str | Path | None,
                   on_frame: Callable[[int], None] | None = None) -> DriveTruth:
    """Simulate drive number ``drive`` (>= 1) and write it under ``out_root`` (not if None)."""
    previous = cv2.getNumThreads()
    cv2.setNumThreads(OPENCV_THREADS)
    try:
        return _simulate_drive(cfg, seed, drive, out_root, on_frame)
    finally:
        cv2.setNumThreads(previous)


def _simulate_drive(cfg: SimConfig, seed: int, drive: int, out_root: str | Path | None,
                    on_frame: Callable[[int], None] | None) -> DriveTruth:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(drive, (int, np.integer)) or not 1 <= drive <= 9999:
        raise ValueError(f"drive must be an integer in 1..9999 (KITTI numbers drives with 4 digits), "
                         f"got {drive!r}")
    mixed = cfg
    cfg, motion = drive_config(cfg, seed, drive)
    rng = drive_rng(seed, drive)
    mount = draw_mount(cfg.sensors, drive_rng(seed, drive, 6))
    lidar_cfg = cfg.lidar if mount is None else mount.lidar_config(cfg.lidar)
    period = 1.0 / lidar_cfg.rate_hz
    # The first turn starts at time 0; each frame's timestamp is when the sensor faces forward.
    frame_times = 0.5 * period + period * np.arange(cfg.frames)
    duration = float(frame_times[-1] + period)
    net = build_network(rng, cfg.road, cfg.ego.start_s + max_distance(duration, cfg.ego) + 60.0)
    terrain = Terrain.random(rng, cfg.terrain)
    T_velo_imu = kitti_T_velo_imu() if mount is None else mount.T_velo_imu(kitti_T_velo_imu())
    ego = plan_ego(rng, net, terrain, T_velo_imu, duration, cfg.ego)
    track = ego.imu_poses(np.linspace(0.0, duration, max(2, int(duration * 4))))[:, :2, 3]
    static = build_static(rng, net, terrain, track, cfg.scene)
    agents = plan_traffic(rng, net, static, ego, frame_times, cfg.traffic)
    surface = _surface(drive_rng(seed, drive, 2), net, track, static, cfg.scene)
    ground = Ground(terrain, surface)

    imu = ego.imu_poses(frame_times)
    velo = ego.velo_poses(frame_times)
    origin = imu[0, :3, 3].copy()
    lidar = Lidar(lidar_cfg, drive_rng(seed, drive, 3))
    column_dt = lidar_cfg.column_times() if lidar_cfg.rolling_shutter else np.zeros(lidar_cfg.columns)
    scan_rng = drive_rng(seed, drive, 1)
    moving = [a for a in agents if a.moving]
    parked = [a for a in agents if not a.moving]
    edges = np.linspace(0, lidar_cfg.columns, TRAFFIC_SECTORS + 1).astype(int)
    sectors = list(zip(edges[:-1], edges[1:]))
    start = _drive_start_epoch(cfg, drive)

    writer = DriveWriter(Path(out_root), cfg.date, drive) if out_root is not None else None
    fov = KittiCalib.from_date_dir(writer.date_dir).camera_fov() if writer is not None else None
    boxes_per_agent: list[list[np.ndarray]] = [[] for _ in agents]
    occlusion: list[list[int]] = [[] for _ in agents]
    npts = np.zeros(cfg.frames, dtype=np.int64)
    for f in range(cfg.frames):
        column_poses = ego.velo_poses(frame_times[f] + column_dt)
        centre = velo[f, :2, 3]
        sb, sc = _near(static.boxes, static.cylinders, centre, lidar_cfg.max_range + 30.0)
        # Traffic moves during the turn too: placed anew for each sector of columns.
        timed = []
        for j0, j1 in sectors:
            dt = float(column_dt[j0:j1].mean())
            ab, ac = shapes_at(moving, f, terrain, dt, period)
            timed.append((j0, j1, ab, ac))
        pb, pc = shapes_at(parked, f, terrain)
        points = lidar.scan(column_poses, BoxSet.concat([sb, pb]), CylinderSet.concat([sc, pc]),
                            ground, scan_rng, tuple(timed))
        npts[f] = len(points)
        T_velo_world = np.linalg.inv(velo[f])
        by_x = points[np.argsort(points[:, 0])]
        for k, a in enumerate(agents):
            if a.present[f]:
                pose = _box_in_velo(a, f, terrain, T_velo_world)
                boxes_per_agent[k].append(pose)
                occlusion[k].append(_occlusion_code(by_x, pose, a))
        if writer is not None:
            writer.scan(f, points)
        if on_frame is not None:
            on_frame(f)

    imu_k = imu.copy()
    imu_k[:, :3, 3] -= origin
    velo_k = velo.copy()
    velo_k[:, :3, 3] -= origin
    oxts_times = frame_times + _oxts_offsets(drive_rng(seed, drive, 4), cfg.frames, cfg.ego)
    drift = _OxtsDrift.draw(drive_rng(seed, drive, 5), cfg.frames, cfg.ego)
    oxts_imu = drift.apply(ego.imu_poses(oxts_times))
    oxts_origin = oxts_imu[0, :3, 3].copy()
    oxts_imu[:, :3, 3] -= oxts_origin
    oxts_velo = oxts_imu @ np.linalg.inv(T_velo_imu)
    if writer is not None:
        # The rates and accelerations come from the same drifted solution (the drift is slow).
        h = 0.01
        before = drift.apply(ego.imu_poses(oxts_times - h))
        after = drift.apply(ego.imu_poses(oxts_times + h))
        before[:, :3, 3] -= oxts_origin
        after[:, :3, 3] -= oxts_origin
        lat0 = BASE_LAT + float(rng.uniform(-0.03, 0.03))
        lon0 = BASE_LON + float(rng.uniform(-0.05, 0.05))
        packets = oxts_packets(oxts_imu, before, after, h, lat0, lon0,
                               BASE_ALT + float(oxts_origin[2]))
        records = [_tracklet(a, np.array(boxes_per_agent[k]), np.array(occlusion[k]), fov)
                   for k, a in enumerate(agents) if boxes_per_agent[k]]
        writer.finish(start + frame_times, 0.5 * period, packets, records)
        if mount is not None:
            writer.own_calibration(T_velo_imu)
        # The mix's configuration, so that every drive of a set records the same one; the
        # profile the drive drew beside it.
        write_synth_record(writer.path, SIMULATOR_VERSION, seed, drive, mixed.to_dict(),
                           sensor=None if mount is None else mount.record(), motion=motion)
    return DriveTruth(writer.path if writer else None, start + frame_times, velo_k, imu_k, origin,
                      oxts_velo, net, terrain, surface, static, ego, agents, npts)


def _surface(rng: np.random.Generator, net: RoadNetwork, track: np.ndarray, static: StaticScene,
             cfg: SceneConfig) -> Surface:
    return build_surface(rng, net, track, static.sidewalk_width,
                         camber=float(rng.uniform(0.0, cfg.camber_max)),
                         kerb=float(rng.uniform(cfg.kerb_min, cfg.kerb_max)),
                         relief=cfg.verge_relief, relief_scale=cfg.verge_relief_scale,
                         cover=float(rng.uniform(0.0, cfg.cover_max)),
                         cover_height=cfg.cover_height, cover_band=cfg.cover_band,
                         roughness=cfg.roughness)


def _oxts_offsets(rng: np.random.Generator, frames: int, cfg: EgoConfig) -> np.ndarray:
    """``(F,)`` seconds between each scan's timestamp and the OXTS packet it is given: the
    nearest of packets ``1 / oxts_rate_hz`` apart whose phase against the scans wanders (the
    lidar's turn is not a whole number of packet periods)."""
    if cfg.oxts_rate_hz <= 0:
        return np.zeros(frames)
    return rng.uniform(-0.5, 0.5, frames) / cfg.oxts_rate_hz


@dataclass(frozen=True, eq=False)
class _OxtsDrift:
    """A random walk per frame in position (``walk (F, 3)``) and in yaw (``Rz (F, 3, 3)``)."""

    walk: np.ndarray
    Rz: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, frames: int, cfg: EgoConfig) -> "_OxtsDrift":
        walk = np.cumsum(rng.normal(0.0, cfg.oxts_drift_m, (frames, 3)), axis=0)
        yaw = np.cumsum(rng.normal(0.0, math.radians(cfg.oxts_drift_deg), frames))
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.zeros((frames, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        return cls(walk, Rz)

    def apply(self, T: np.ndarray) -> np.ndarray:
        """``T (F, 4, 4)`` as the drifted solution reports it."""
        out = T.copy()
        out[:, :3, :3] = self.Rz @ T[:, :3, :3]
        out[:, :3, 3] += self.walk
        return out


def _drive_start_epoch(cfg: SimConfig, drive: int) -> float:
    y, m, d = (int(p) for p in cfg.date.split("_"))
    base = datetime(y, m, d, 8, tzinfo=timezone.utc).timestamp()
    return base + (drive - 1) * (cfg.frames / cfg.lidar.rate_hz + DRIVE_GAP_S)


def _near(boxes: BoxSet, cyls: CylinderSet, centre: np.ndarray,
          reach: float) -> tuple[BoxSet, CylinderSet]:
    rb = 0.5 * np.hypot(boxes.length, boxes.width)
    kb = np.hypot(boxes.cx - centre[0], boxes.cy - centre[1]) - rb < reach
    kc = np.hypot(cyls.cx - centre[0], cyls.cy - centre[1]) - cyls.radius < reach
    return boxes.subset(kb), cyls.subset(kc)


def _box_in_velo(a: Agent, f: int, terrain: Terrain, T_velo_world: np.ndarray) -> np.ndarray:
    """``(6,)`` tx ty tz rx ry rz of the agent's box in the Velodyne frame (bottom centre)."""
    x, y = float(a.x[f]), float(a.y[f])
    p = T_velo_world @ np.array([x, y, float(terrain.height(x, y)), 1.0])
    axis = T_velo_world[:3, :3] @ np.array([math.cos(a.yaw[f]), math.sin(a.yaw[f]), 0.0])
    rz = math.remainder(math.atan2(axis[1], axis[0]), 2 * math.pi)
    return np.array([p[0], p[1], p[2], 0.0, 0.0, rz])


def _occlusion_code(by_x: np.ndarray, pose: np.ndarray, a: Agent) -> int:
    """KITTI's occlusion code from the lidar's view: 0 fully visible (10+ returns on the box),
    1 partly (1-9), 2 fully occluded (none). ``by_x`` is the scan sorted by x."""
    reach = 0.5 * math.hypot(a.length, a.width) + 0.2
    lo, hi = np.searchsorted(by_x[:, 0], [pose[0] - reach, pose[0] + reach])
    points = by_x[lo:hi]
    c, s = math.cos(pose[5]), math.sin(pose[5])
    dx, dy = points[:, 0] - pose[0], points[:, 1] - pose[1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    dz = points[:, 2] - pose[2]
    inside = ((np.abs(u) <= a.length / 2 + 0.1) & (np.abs(v) <= a.width / 2 + 0.1)
              & (dz > 0.1) & (dz <= a.height + 0.1))
    n = int(inside.sum())
    return 0 if n >= 10 else 1 if n > 0 else 2


def _tracklet(a: Agent, poses: np.ndarray, occ: np.ndarray,
              fov: tuple[float, float] | None) -> Tracklet:
    first = int(np.flatnonzero(a.present)[0])
    return Tracklet(a.label, a.height, a.width, a.length, first, poses,
                          _truncation_codes(a, poses, fov), occ)


def _truncation_codes(a: Agent, poses: np.ndarray, fov: tuple[float, float] | None) -> np.ndarray:
    """KITTI's truncation code against the front camera's field of view: 0 inside, 1 partly,
    2 outside, 99 behind the camera."""
    if fov is None:
        return np.zeros(len(poses), dtype=np.int64)
    centre, width = (math.radians(v) for v in fov)
    hl, hw = a.length / 2, a.width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    out = np.empty(len(poses), dtype=np.int64)
    for i, (tx, ty, _, _, _, rz) in enumerate(poses):
        c, s = math.cos(rz), math.sin(rz)
        xy = local @ np.array([[c, s], [-s, c]]) + [tx, ty]
        if (xy[:, 0] <= 0).all():
            out[i] = 99
            continue
        off = np.abs((np.arctan2(xy[:, 1], xy[:, 0]) - centre + math.pi) % (2 * math.pi) - math.pi)
        inside = (off <= width / 2) & (xy[:, 0] > 0)
        out[i] = 0 if inside.all() else 1 if inside.any() else 2
    return out

