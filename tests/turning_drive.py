"""A cheap simulated turning drive for streaming tests: a straight stretch, then a left turn at
20 degrees per second, past building fronts, parked boxes and a car crossing ahead, on a flat
road, sampled as lidar points in the sensor frame of each pose (no occlusion: the grid builder's
own ray casting decides what is visible). Milliseconds per scan, where the full simulator
(``ogm_datasets.sim``) takes seconds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogm_infer.geometry import Pose2D

SPEED = 8.0          # m/s
YAW_RATE = 0.35      # rad/s: 20 degrees per second, a city turn
DT = 0.1
STRAIGHT = 24        # scans before the turn starts


@dataclass
class TurningDrive:
    """``poses[i]``, ``timestamps[i]`` and ``scan(i)`` (``(N, 4)`` float32, sensor frame), the
    reader interface ``ogm_datasets.streams.build_stream`` takes (``poses()`` like KittiDrive)."""

    frames: int
    seed: int = 0

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        t = np.arange(self.frames) * DT
        # Along the x axis up to the origin, then the arc x = R sin(yaw), y = R (1 - cos(yaw)).
        yaw = YAW_RATE * np.maximum(t - STRAIGHT * DT, 0.0)
        along = SPEED * np.minimum(t - STRAIGHT * DT, 0.0)
        radius = SPEED / YAW_RATE
        self._poses = [Pose2D(radius * math.sin(a) + d, radius * (1 - math.cos(a)), a)
                       for a, d in zip(yaw, along)]
        self.timestamps = 100.0 + t
        world = []
        s = np.linspace(0.0, 1.6, 700)
        for offset in (-9.0, 11.0):      # building fronts right and left of the road
            r = radius - offset
            x = np.concatenate([np.linspace(-SPEED * STRAIGHT * DT - 10, 0, 200), r * np.sin(s)])
            y = np.concatenate([np.full(200, radius - r), radius - r * np.cos(s)])
            for z in (0.5, 1.2, 2.0):
                world.append(np.stack([x, y, np.full_like(x, z - 1.73)], 1))
        centres = rng.uniform(-0.2, 1.4, 25)
        for c in centres:                # parked boxes and poles on the right kerb
            r = radius - 5.0 + rng.uniform(-0.5, 0.5)
            cx, cy = r * math.sin(c), radius - r * math.cos(c)
            g = rng.uniform(-1.0, 1.0, (60, 2)) * [2.0, 0.9]
            world.append(np.stack([cx + g[:, 0], cy + g[:, 1], rng.uniform(-1.4, -0.3, 60)], 1))
        gx, gy = np.meshgrid(np.arange(-50, 90, 1.0), np.arange(-40, 70, 1.0))
        self._ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.73)], 1)
        self._static = np.concatenate(world)

    def poses(self) -> list[Pose2D]:
        return list(self._poses)

    @property
    def num_frames(self) -> int:
        return self.frames

    def scan(self, i: int) -> np.ndarray:
        mover = np.array([25.0 - 9.0 * i * DT, 14.0, 0.0])   # a car crossing ahead, leftwards
        g = np.mgrid[-2.0:2.0:0.25, -0.9:0.9:0.25, -1.3:-0.2:0.35].reshape(3, -1).T
        pts = np.concatenate([self._static, self._ground, g + mover])
        p = self._poses[i]
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        dx, dy = pts[:, 0] - p.x, pts[:, 1] - p.y
        local = np.stack([c * dx + s * dy, -s * dx + c * dy, pts[:, 2], np.full(len(pts), 0.5)], 1)
        keep = np.hypot(local[:, 0], local[:, 1]) < 70.0
        return local[keep].astype(np.float32)
