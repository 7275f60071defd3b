"""The ego car: its speed profile along the route and its full 3-D pose at any time.

The IMU (the OXTS unit) follows the centre of the ego's lane (the right-most, or on a wider
road sometimes an inner one). Its frame is KITTI's: x forward, y left, z up, standing on the
terrain, so it pitches and rolls with the road. The Velodyne pose
is ``T_world_velo = T_world_imu @ inv(T_velo_imu)`` with KITTI's calibration, which puts the
lidar 1.73 m above the road like on the real car.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ogm_infer.config_dict import DictConfig
from .longitudinal import Motion, Stop, integrate, speed_cap
from .paths import Path
from .roads import RoadNetwork
from .terrain import Terrain

KMH = 1.0 / 3.6
# KITTI's IMU sits this far above the road (1.73 m lidar height less the IMU->Velodyne lever arm).
IMU_HEIGHT_M = 0.93
# The ego car's body in the Velodyne frame (KITTI's VW Passat estate): x, y, z ranges, metres.
EGO_BOX_VELO = ((-2.0, 2.8), (-0.95, 0.95), (-1.73, -0.25))


@dataclass(frozen=True)
class EgoConfig(DictConfig):
    speed_min_kmh: float = 15.0      # cruise speeds are drawn per stretch of road in this range
    speed_max_kmh: float = 60.0
    stretch_min: float = 60.0
    stretch_max: float = 220.0
    accel: float = 1.6               # m/s^2, pulling away
    decel: float = 2.2               # m/s^2, comfortable braking
    lateral_accel: float = 2.0       # m/s^2 in curves and turns
    p_stop_at_intersection: float = 0.6
    p_start_standing: float = 0.25
    p_traffic_stop: float = 0.15     # per stretch: a stop in traffic away from intersections
    # On roads of two or more lanes a way, the chance of keeping to an inner lane rather than
    # the right-most: the real sample's car drives a lane away from the kerb, and a sensor
    # beside the kerb has the poles, bins and parked cars of the pavement two metres away.
    p_inner_lane: float = 0.5
    dwell_min: float = 1.0
    dwell_max: float = 6.0
    start_s: float = 70.0            # metres into the route; structure and traffic lie behind
    # What the OXTS unit reports (the scans see the true pose). Its packets come at 100 Hz,
    # unsynchronised with the lidar's turns, and a scan gets the nearest one: up to half a
    # packet period off the scan's timestamp (on the real sample the pose steps alternate by
    # 10 % at 41 km/h). The solution also wanders: a random walk per frame in position and yaw.
    oxts_rate_hz: float = 100.0      # 0: packets exactly at the scans' timestamps
    oxts_drift_m: float = 0.002      # sd per frame, each of x, y, z
    oxts_drift_deg: float = 0.003    # sd per frame, yaw

    def __post_init__(self) -> None:
        if not 0 < self.speed_min_kmh <= self.speed_max_kmh:
            raise ValueError("EgoConfig needs 0 < speed_min_kmh <= speed_max_kmh")
        if self.speed_max_kmh > 130:
            raise ValueError(f"EgoConfig.speed_max_kmh {self.speed_max_kmh} is not a street speed")
        for name in ("accel", "decel", "lateral_accel", "stretch_min", "start_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EgoConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("p_stop_at_intersection", "p_start_standing", "p_traffic_stop", "p_inner_lane"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"EgoConfig.{name} must be a probability, got {getattr(self, name)}")
        if not 0 <= self.dwell_min <= self.dwell_max:
            raise ValueError("EgoConfig needs 0 <= dwell_min <= dwell_max")
        if self.stretch_max < self.stretch_min:
            raise ValueError("EgoConfig needs stretch_min <= stretch_max")
        for name in ("oxts_rate_hz", "oxts_drift_m", "oxts_drift_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"EgoConfig.{name} must be non-negative, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class EgoTrack:
    lane: Path
    lane_index: int                  # 0 next to the centre line, route.lanes - 1 by the kerb
    motion: Motion
    terrain: Terrain
    T_velo_imu: np.ndarray
    stops: tuple[Stop, ...]

    def imu_poses(self, t: np.ndarray) -> np.ndarray:
        """``(n, 4, 4)`` ``T_world_imu`` at drive times ``t`` (seconds)."""
        s = self.motion.s_at(np.asarray(t, dtype=np.float64))
        x, y, h = self.lane.at(s)
        z_axis = self.terrain.normal(x, y)
        forward = np.stack([np.cos(h), np.sin(h), np.zeros_like(h)], -1)
        x_axis = forward - (forward * z_axis).sum(-1, keepdims=True) * z_axis
        x_axis /= np.linalg.norm(x_axis, axis=-1, keepdims=True)
        y_axis = np.cross(z_axis, x_axis)
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x_axis, y_axis, z_axis
        ground = np.stack([x, y, self.terrain.height(x, y)], -1)
        T[:, :3, 3] = ground + IMU_HEIGHT_M * z_axis
        return T

    def velo_poses(self, t: np.ndarray) -> np.ndarray:
        """``(n, 4, 4)`` ``T_world_velo``."""
        return self.imu_poses(t) @ np.linalg.inv(self.T_velo_imu)

    def footprint_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ``(x, y, yaw)`` of the body box's centre (see :data:`EGO_BOX_VELO`)."""
        T = self.velo_poses(t)
        (x0, x1), (y0, y1), _ = EGO_BOX_VELO
        c = T @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0, 1.0])
        return c[:, 0], c[:, 1], np.arctan2(T[:, 1, 0], T[:, 0, 0])


def plan_ego(rng: np.random.Generator, net: RoadNetwork, terrain: Terrain, T_velo_imu: np.ndarray,
             duration: float, cfg: EgoConfig) -> EgoTrack:
    route = net.route
    k = route.lanes - 1
    if route.lanes > 1 and rng.random() < cfg.p_inner_lane:
        k = int(rng.integers(route.lanes - 1))
    lane = route.lane_path(k)
    # Cruise speed per stretch of road.
    cruise = np.empty(len(lane.s))
    stops: list[Stop] = []
    s = 0.0
    while s < lane.length:
        stretch = float(rng.uniform(cfg.stretch_min, cfg.stretch_max))
        sel = (lane.s >= s) & (lane.s < s + stretch)
        cruise[sel] = rng.uniform(cfg.speed_min_kmh, cfg.speed_max_kmh) * KMH
        if s > cfg.start_s and rng.random() < cfg.p_traffic_stop:
            stops.append(Stop(s + float(rng.uniform(0.0, stretch)),
                              float(rng.uniform(cfg.dwell_min, cfg.dwell_max))))
        s += stretch
    for node in net.intersections:
        if rng.random() < cfg.p_stop_at_intersection:
            # Stop line: just before the carriageway of the crossing road.
            sx, sy, _ = route.center.at(node.s_enter - 3.0)
            stop_s = lane.project(float(sx), float(sy))
            if stop_s > cfg.start_s + 5.0:
                stops.append(Stop(stop_s, float(rng.uniform(cfg.dwell_min, cfg.dwell_max))))
    cap = speed_cap(lane, cruise, cfg.lateral_accel, cfg.decel)
    v0 = 0.0 if rng.random() < cfg.p_start_standing else float(np.interp(cfg.start_s, lane.s, cap))
    motion = integrate(lane, cap, duration, cfg.start_s, v0, stops, cfg.accel, cfg.decel,
                       dt=0.01)
    return EgoTrack(lane, k, motion, terrain, T_velo_imu, tuple(sorted(stops, key=lambda st: st.s)))


def max_distance(duration: float, cfg: EgoConfig) -> float:
    """An upper bound on how far the ego drives in ``duration`` seconds."""
    return cfg.speed_max_kmh * KMH * duration + 10.0


def rpy_from_matrix(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw with ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the OXTS convention)."""
    R = np.asarray(R)
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw

