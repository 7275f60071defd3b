"""A streaming stream that runs for a long time holds a bounded state: the re-anchor schedule keeps
only the anchors a later scan can use, and memory does not grow from scan to scan."""

from __future__ import annotations

import gc
import math
import tracemalloc

import numpy as np
import pytest
from tiny_export import TINY_ROLLING, tiny_export

from ogm_infer import GridSpec, Pose2D, StreamingPredictor

PUSHES = 5000
DT = 0.1
# A steady turn of 0.31 degrees per scan: the heading passes the tiny model's 6 degree threshold
# 20 scans after each anchor, so a re-anchor starts every 20 scans (200 between the two
# measurements: a schedule that kept its anchors would grow past the bound) and scans 1,000 and
# 5,000 fall at the same point of the cycle.
TURN_DEG = 0.31
PERIOD = 20
SPEED = 5.0
# A small grid keeps 5,000 traced pushes quick; the schedule and carry are those of any grid.
SMALL = GridSpec.centered(32, 32, 0.8)


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    return StreamingPredictor.from_export_dir(
        tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling", spec=SMALL), backend="onnxruntime")


def _pose(j: int) -> Pose2D:
    yaw = math.radians(TURN_DEG) * j
    radius = SPEED * DT / math.radians(TURN_DEG)
    return Pose2D(radius * math.sin(yaw), radius * (1.0 - math.cos(yaw)), yaw)


def test_5000_pushes_hold_a_bounded_schedule_and_memory(stream):
    assert TINY_ROLLING.rolling.reanchor_deg == 6.0 and (PERIOD - 1) * TURN_DEG < 6.0 < PERIOD * TURN_DEG
    rng = np.random.default_rng(0)
    bearing, reach = rng.uniform(-math.pi, math.pi, 300), rng.uniform(3.0, 25.0, 300)
    scan = np.stack([reach * np.cos(bearing), reach * np.sin(bearing),
                     rng.uniform(-1.5, 0.5, 300), np.full(300, 0.5)], 1).astype(np.float32)
    traced, switches, held = {}, [], 0
    tracemalloc.start()
    try:
        for j in range(1, PUSHES + 1):
            r = stream.push(scan, _pose(j), 100.0 + j * DT, forecast=j % 1000 == 500)
            assert (r.forecast is not None) == (j % 1000 == 500)
            switches += [j] if r.background_steps else []
            state = stream.stream_state
            held = max(held, len(state.carry.schedule.anchors))
            assert len(state.history) == min(j, 10)
            if j in (1000, PUSHES):
                del r
                # A full collection also empties CPython's free lists, whose blocks
                # tracemalloc counts as in use.
                gc.collect()
                traced[j] = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    # Re-anchors really ran, one per cycle, each switching reanchor_lag scans after its trigger;
    # the schedule held the answering anchor and at most the pending one, and its latest
    # anchor is the stream's 250th.
    assert len(switches) == PUSHES // PERIOD - 1
    assert set(np.diff(switches)) == {PERIOD}
    assert held == 2 and stream.stream_state.carry.schedule.active.index == len(switches)
    assert traced[PUSHES] - traced[1000] < 64 * 1024, traced
