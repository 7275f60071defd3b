"""Replay at the sensor's rate on a fake clock: pushes take the durations a script gives them,
so which scans win, which are only observed and which miss their deadline is exact."""

from __future__ import annotations

import json

import pytest
from conftest import KITTI_DRIVE
from tiny_export import tiny_export
from turning_drive import TurningDrive

from ogm_evaluation.replay import main
from ogm_evaluation.sensor_replay import (BACK_TO_BACK, Pushed, SensorReplay,
                                          periodic_arrivals, replay_at_sensor_rate,
                                          replay_stream, summary)
from ogm_infer import StreamingPredictor
from ogm_infer.errors import ConfigError
from ogm_infer.geometry import Pose2D
from ogm_infer.stream import StreamConfig


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class ScriptedPusher:
    """Each forecast push of scan i takes ``forecast_s[i]``, an observe-only push ``observe_s``;
    idle time is recorded. Scans in ``reanchor`` say they fell in a re-anchor."""

    def __init__(self, clock: FakeClock, forecast_s: dict[int, float], observe_s: float = 0.01,
                 reanchor: frozenset[int] = frozenset(), warm_up: int = 0,
                 refused: dict[int, str] | None = None) -> None:
        self.clock, self.forecast_s, self.observe_s = clock, forecast_s, observe_s
        self.reanchor, self.warm_up, self.refused = reanchor, warm_up, refused or {}
        self.pushes: list[tuple[int, bool]] = []
        self.idles: list[tuple[float, float]] = []

    def push(self, index: int, forecast: bool) -> Pushed:
        self.pushes.append((index, forecast))
        self.clock.t += self.forecast_s.get(index, 0.03) if forecast else self.observe_s
        return Pushed(index in self.reanchor, index < self.warm_up, self.refused.get(index))

    def idle(self, until: float) -> None:
        self.idles.append((self.clock.t, until))


def test_a_slow_forecast_lets_the_newest_scan_win_and_the_skipped_one_is_observed():
    clock = FakeClock()
    arrivals = [0.1 * i for i in range(6)]
    # Scan 1 takes 0.25 s: scans 2 and 3 arrive meanwhile; 3 wins, 2 is observed first.
    pusher = ScriptedPusher(clock, {1: 0.25}, reanchor=frozenset({3}))
    run = replay_at_sensor_rate(arrivals, pusher, clock)
    assert pusher.pushes == [(0, True), (1, True), (2, False), (3, True), (4, True), (5, True)]
    by = {o.index: o for o in run.outcomes}
    assert by[1].latency == pytest.approx(0.25) and by[1].missed        # after scan 2 arrived
    assert not by[2].forecast and by[2].missed                          # never forecast
    # Scan 3 arrived at 0.3, waited until 0.35, was preceded by scan 2's observation (0.01).
    assert by[3].latency == pytest.approx(0.05 + 0.01 + 0.03) and not by[3].missed
    assert by[0].latency == pytest.approx(0.03) and not by[0].missed
    rep = run.report()
    assert (rep["scans"], rep["forecasts"], rep["superseded"], rep["deadline_misses"]) == (6, 5, 1, 2)
    assert rep["deadline_miss_rate"] == pytest.approx(2 / 5)    # the last scan has no deadline
    assert rep["latency_ms"]["reanchor"]["n"] == 1
    assert rep["latency_ms"]["reanchor"]["max"] == pytest.approx(90.0)
    assert rep["latency_ms"]["other"]["p50"] == pytest.approx(30.0)
    assert rep["reanchor_p95_over_other_p50"] == pytest.approx(3.0)
    # Idle time goes to the runtime after each forecast that ended before the next arrival,
    # up to that arrival; none after scan 1 (late) or after the last scan.
    assert [round(u - 100.0, 6) for _, u in pusher.idles] == [0.1, 0.4, 0.5]
    assert all(t < u for t, u in pusher.idles)


def test_a_runtime_that_keeps_up_misses_nothing_and_is_pushed_at_the_recorded_times():
    clock = FakeClock()
    arrivals = [0.0, 0.1, 0.21, 0.3]        # jitter: recorded times, not a nominal period
    pusher = ScriptedPusher(clock, {i: 0.09 for i in range(4)})
    run = replay_at_sensor_rate(arrivals, pusher, clock)
    assert [o.end - 100.0 for o in run.outcomes] == pytest.approx([0.09, 0.19, 0.30, 0.39])
    rep = run.report()
    assert rep["deadline_misses"] == 0 and rep["superseded"] == 0
    assert rep["latency_ms"]["reanchor"] == {"n": 0, "p50": None, "p95": None, "max": None}
    assert rep["reanchor_p95_over_other_p50"] is None


def test_scans_of_the_warm_up_are_pushed_but_neither_timed_nor_counted():
    clock = FakeClock()
    # Scan 0 (warming up) overruns: scan 1 waits, yet only scan 1's own lateness counts.
    pusher = ScriptedPusher(clock, {0: 0.15, 1: 0.03}, warm_up=1)
    rep = replay_at_sensor_rate([0.0, 0.1, 0.2, 0.3], pusher, clock).report()
    assert [i for i, _ in pusher.pushes] == [0, 1, 2, 3]
    assert (rep["warming_up"], rep["forecasts"], rep["deadline_misses"]) == (1, 3, 0)
    assert rep["latency_ms"]["other"]["max"] == pytest.approx(80.0)   # 1: from 0.1 to 0.18


def test_a_finish_exactly_at_the_next_arrival_is_on_time():
    clock = FakeClock()
    run = replay_at_sensor_rate([0.0, 0.125], ScriptedPusher(clock, {0: 0.125}), clock)
    assert not run.outcomes[0].missed and SensorReplay(run.outcomes).report()["superseded"] == 0


def idle_reanchor_stream(tmp_path_factory, frames: int):
    """A fresh stream of a tiny rolling model that re-anchors in the idle time, and a turning
    drive's first ``frames`` scans as (points, pose, time)."""
    d = tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")
    p = StreamingPredictor.from_export_dir(str(d), backend="onnxruntime",
                                           config=StreamConfig(reanchor_idle=True))
    drive = TurningDrive(frames)
    poses = drive.poses()
    return p, [(drive.scan(i), poses[i], float(drive.timestamps[i])) for i in range(frames)]


def test_a_stream_at_sensor_rate_reports_reanchor_scans_apart(tmp_path_factory):
    """A tiny rolling model on a turning drive at 4x its recorded rate, re-anchors in the idle
    time: every scan is observed, each once, and the scans of its re-anchors are flagged."""
    p, scans = idle_reanchor_stream(tmp_path_factory, 44)
    run = replay_stream(p, scans, rate=4.0)
    assert [o.index for o in run.outcomes] == list(range(44)) and p.frames_seen == 44
    rep = run.report()
    assert rep["warming_up"] == 9     # tau_i = 10: the tenth scan forecasts
    assert rep["warming_up"] + rep["forecasts"] + rep["superseded"] == 44
    # Its heading drift starts several re-anchors in 44 scans.
    assert sum(o.reanchor for o in run.outcomes) >= 6
    assert rep["latency_ms"]["other"]["n"] > 0 and rep["latency_ms"]["reanchor"]["n"] > 0


def test_refused_scans_are_counted_by_error_and_neither_timed_nor_missed():
    clock = FakeClock()
    # Scan 1 is refused as the newest; scan 3 as one observed while the runtime was busy.
    pusher = ScriptedPusher(clock, {2: 0.25}, refused={1: "PoseJump", 3: "PoseOutOfBounds"})
    run = replay_at_sensor_rate([0.1 * i for i in range(6)], pusher, clock)
    assert [i for i, _ in pusher.pushes] == [0, 1, 2, 3, 4, 5]
    rep = run.report()
    assert rep["refused"] == 2
    assert rep["refused_by_error"] == {"PoseJump": 1, "PoseOutOfBounds": 1}
    # Scans 0, 2, 4, 5 forecast; 2 finished after scan 3 arrived (missed); nothing superseded.
    assert (rep["forecasts"], rep["superseded"], rep["deadline_misses"]) == (4, 0, 1)
    assert rep["deadline_miss_rate"] == pytest.approx(1 / 3)
    assert not any(o.missed for o in run.outcomes if o.refused)
    assert summary(rep).endswith("; refused: 1 PoseJump, 1 PoseOutOfBounds")


def test_a_stream_at_sensor_rate_goes_on_past_the_scans_it_refuses(tmp_path_factory):
    """A pose jump and a pose out of bounds in the drive: the stream refuses both scans, stays
    as it was, and observes every other scan."""
    p, scans = idle_reanchor_stream(tmp_path_factory, 30)
    jump = scans[14][1]
    scans[14] = (scans[14][0], Pose2D(jump.x + 100.0, jump.y, jump.yaw), scans[14][2])
    scans[20] = (scans[20][0], Pose2D(1e8, 0.0, 0.0), scans[20][2])
    run = replay_stream(p, scans, rate=4.0)
    rep = run.report()
    assert rep["refused_by_error"] == {"PoseJump": 1, "PoseOutOfBounds": 1}
    assert p.frames_seen == 28 and [o.index for o in run.outcomes] == list(range(30))
    assert rep["warming_up"] + rep["forecasts"] + rep["superseded"] + rep["refused"] == 30


def test_a_rate_that_is_not_positive_is_a_config_error():
    with pytest.raises(ConfigError, match="rate"):
        replay_stream(None, [], rate=0.0)
    with pytest.raises(ConfigError, match="rate"):
        periodic_arrivals(3, 0.0)


def test_back_to_back_each_scan_arrives_when_the_last_push_ended():
    clock = FakeClock()
    pusher = ScriptedPusher(clock, {0: 0.2, 1: 0.05, 2: 0.3})
    run = replay_at_sensor_rate(BACK_TO_BACK, pusher, clock, count=3)
    assert pusher.pushes == [(0, True), (1, True), (2, True)]
    # No scan waits, none is superseded or late, and no idle time passes between them.
    assert [o.latency for o in run.outcomes] == pytest.approx([0.2, 0.05, 0.3])
    assert [o.arrival - 100.0 for o in run.outcomes] == pytest.approx([0.0, 0.2, 0.25])
    rep = run.report()
    assert (rep["superseded"], rep["deadline_misses"]) == (0, 0) and pusher.idles == []


def test_scans_the_caller_wants_no_forecast_of_are_observed_and_never_missed():
    clock = FakeClock()
    # Every second scan wanted; the observe-only pushes take 0.01 s, the forecasts 0.07 s
    # (late for a 0.05 s period: each overruns into the next, observed-only scan's slot).
    pusher = ScriptedPusher(clock, {i: 0.07 for i in range(6)})
    run = replay_at_sensor_rate(periodic_arrivals(6, 20.0), pusher, clock,
                                forecast_wanted=lambda i: i % 2 == 0)
    assert pusher.pushes == [(0, True), (1, False), (2, True), (3, False), (4, True), (5, False)]
    rep = run.report()
    assert (rep["forecasts"], rep["observed_only"], rep["superseded"]) == (3, 3, 0)
    assert rep["deadline_misses"] == 3 and rep["deadline_miss_rate"] == pytest.approx(1.0)
    assert not any(o.missed for o in run.outcomes if not o.wanted)
    assert rep["latency_ms"]["other"]["p50"] == pytest.approx(70.0)
    assert summary(rep).startswith("3 forecasts, 0 superseded, 3 deadline misses; latency "
                                   "p50/p95/max 70.0/70.0/70.0 ms, re-anchor scans -/-/- ms")


def test_ogm_predict_realtime_writes_the_latency_report(tmp_path_factory, kitti_root, tmp_path,
                                                        capsys):
    d = tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")
    out = tmp_path / "rt"
    assert main(["--kitti-root", str(kitti_root), "--drive", KITTI_DRIVE, "--model-dir", str(d),
                 "--frames", "20", "--realtime", "--backend", "onnxruntime", "--out", str(out),
                 "--no-progress"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    rep = doc["realtime"]
    assert rep["scans"] == 20 and rep["warming_up"] == 9
    assert rep["forecasts"] + rep["superseded"] == 11
    assert doc["config"]["realtime"] and doc["config"]["reanchor"] == "idle"
    assert doc["backend"]["choice"]["backend"] == "onnxruntime"
    assert "20 scans at the recorded rate" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["--model-dir", str(d), "--realtime", "--reanchor", "sometimes", "--out", str(out)])
    assert e.value.code == 2
