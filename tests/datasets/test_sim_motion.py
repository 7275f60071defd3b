"""The simulator's ego-motion profiles (``ogm-prepare synth --motion``)."""

from __future__ import annotations

import argparse
import math

import numpy as np

from ogm_datasets.sim.cli import register, resolve
import pytest

from ogm_datasets.sim.cli import SynthArgumentError
from ogm_datasets.sim.drive import (SimConfig, drive_config, drive_rng, gentle_curve_motion,
                                     real_like_motion)
from ogm_datasets.sim.ego import max_distance, plan_ego
from ogm_datasets.sim.kitti_writer import kitti_T_velo_imu
from ogm_datasets.sim.roads import build_network
from ogm_datasets.sim.terrain import Terrain

DURATION_S = 30.0


def _motion(cfg: SimConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and yaw rate (deg/s) of the ego at 10 Hz over ``DURATION_S``, planned the way
    a drive plans it (on flat ground)."""
    rng = drive_rng(seed, 1)
    net = build_network(rng, cfg.road, cfg.ego.start_s + max_distance(DURATION_S, cfg.ego) + 60.0)
    flat = Terrain(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    ego = plan_ego(rng, net, flat, kitti_T_velo_imu(), DURATION_S, cfg.ego)
    t = np.arange(0.0, DURATION_S, 0.1)
    T = ego.imu_poses(t)
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    return ego.motion.v_at(t), np.degrees(np.diff(yaw)) / 0.1


def _args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["synth", "--out", "unused", "--drives", "1", "--frames", "80", *extra])


def test_default_motion_leaves_the_configuration_as_it_was():
    cfg, _ = resolve(_args())
    assert cfg == SimConfig(frames=80)
    cfg, _ = resolve(_args("--motion", "real-like"))
    assert cfg == real_like_motion(SimConfig(frames=80))
    assert cfg.road != SimConfig().road and cfg.ego != SimConfig().ego


def test_real_like_motion_is_street_speed_with_gentle_turns_and_stops():
    speeds, yaw_rates, stopped = [], [], 0
    for seed in range(9000, 9006):
        v, w = _motion(real_like_motion(SimConfig()), seed)
        assert v.max() <= 15.0 + 0.1
        assert np.abs(w).max() < 8.0, f"seed {seed}: a turn of {np.abs(w).max():.1f} deg/s"
        speeds.append(v)
        yaw_rates.append(w)
        # A stop after pulling away, or a standing start: the ego stands and drives again.
        stopped += bool((v < 0.3).any() and v[-1] > 1.0)
    v, w = np.concatenate(speeds), np.abs(np.concatenate(yaw_rates))
    assert 10.0 <= np.median(v[v > 2.0]) <= 15.0
    assert (w > 1.0).mean() > 0.1      # curves, not straight roads only
    assert stopped >= 1
    # The default profile turns at intersections far faster than any real-like curve.
    fastest = max(np.abs(_motion(SimConfig(), seed)[1]).max() for seed in range(9000, 9006))
    assert fastest > 20.0
    assert math.isfinite(fastest)


def test_gentle_curves_turn_one_to_three_degrees_a_second_most_of_the_time():
    turning = []
    for seed in range(9200, 9206):
        v, w = _motion(gentle_curve_motion(SimConfig()), seed)
        assert np.abs(w).max() < 8.0
        moving = v[1:] > 5.0
        turning.append(((np.abs(w) > 0.5) & (np.abs(w) < 4.0))[moving].mean())
    # These mostly turn, slowly: measured 0.87-1.00 of the moving time at 0.5-4 deg/s over
    # seeds 9200-9205, where real-like drives (curves between straights) give 0.32-0.91,
    # median 0.41.
    assert np.median(turning) > 0.8, turning


def test_a_motion_mix_draws_one_profile_per_drive_from_its_own_stream():
    cfg, _ = resolve(_args("--motion", "default,gentle-curves"))
    assert cfg.motions == ("default", "gentle-curves") and cfg.road == SimConfig().road
    drawn = {d: drive_config(cfg, 5, d) for d in range(1, 13)}
    assert {m for _, m in drawn.values()} == {"default", "gentle-curves"}
    for d, (drive_cfg, motion) in drawn.items():
        single = SimConfig(frames=80) if motion == "default" else gentle_curve_motion(SimConfig(frames=80))
        assert drive_cfg == single           # the drive is the one of its profile alone
        assert drive_config(cfg, 5, d)[1] == motion   # and the draw is the drive's own
    # Configurations without a mix record no motions key (drives made before it stay theirs).
    assert "motions" not in SimConfig().to_dict()
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(SynthArgumentError, match="no-such"):
        resolve(_args("--motion", "default,no-such"))
