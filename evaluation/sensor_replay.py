"""Replay at the sensor's rate: each scan arrives at its recorded time, as a lidar driver or
``ros2 bag play`` delivers it, whether or not the runtime is still busy with the last one.

One consumer, a subscription of depth 1 (latest wins): when the runtime becomes free it takes
the newest scan that has arrived; the scans that arrived before it while the runtime was busy
are still observed, in order, without a forecast (``push(..., forecast=False)``, what the
service does with scans a client sent faster than the model runs), then the newest is pushed
with a forecast. After a forecast, while the next scan is not yet due, the runtime gets the idle
time (:meth:`StreamingPredictor.run_idle`: a re-anchor waiting there runs then).

Per forecast scan the report has its latency (arrival to forecast: the wait for the runtime,
the observe-only pushes before it and its own push) and whether it missed its deadline, that is
finished after the next scan arrived. A scan that never got a forecast (superseded) counts as
missed too. The scans before the stream has seen ``tau_i`` (warming up: no forecast is due)
are pushed like the others but neither timed nor counted. Scans during a re-anchor (from its
trigger to its switch) are reported apart. A caller that wants forecasts at a lower rate than
the sensor's (``forecast_wanted``) has the other scans observed only, neither timed nor missed.
A scan the stream refuses (a :class:`~ogm_infer.errors.StreamError`: a pose jump, a pose out of
bounds, a timestamp not after the last) leaves the stream as it was and the replay goes on; such
scans are counted by error type, neither timed nor missed (bad input is not a latency).

The scans arrive at their recorded times, at a fixed period (:func:`periodic_arrivals`), or
back to back (:data:`BACK_TO_BACK`: each scan arrives when the runtime is free for it, so none
is superseded or late and no idle time passes, as ``ogm-predict`` pushes a drive).

The loop is written against a :class:`Clock` and a :class:`Pusher`, so that ``ogm-predict
--realtime`` (:func:`replay_stream`) and ``ogm-bench stream`` run this one definition of the
pacing, latest wins and deadline misses on any drive and model, and a test runs it on a fake
clock with deterministic push durations.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from ogm_infer.errors import ConfigError, StreamError
from ogm_infer.geometry import Pose2D
from ogm_infer.stream import StreamingPredictor


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class WallClock:
    """The process's monotonic clock."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        left = t - time.perf_counter()
        if left > 0:
            time.sleep(left)


@dataclass(frozen=True)
class Pushed:
    """What one push told the replay: whether the scan fell in a re-anchor (its trigger, the
    scans up to its switch, the switch), whether the stream was still warming up (fewer
    than tau_i scans: no forecast was due), and the error type's name if it refused the scan."""

    reanchor: bool = False
    warming_up: bool = False
    refused: str | None = None   # the error type of a scan the stream refused


class Pusher(Protocol):
    def push(self, index: int, forecast: bool) -> Pushed:
        """Push scan ``index``, with or without the prediction phase."""
        ...

    def idle(self, until: float) -> None:
        """Background work until clock time ``until`` at most (the next scan's arrival)."""
        ...


@dataclass(frozen=True)
class ScanOutcome:
    index: int
    arrival: float               # recorded time, on the replay's clock
    forecast: bool               # False: superseded, observed without a forecast
    reanchor: bool
    end: float | None = None     # when its forecast was ready (forecast scans)
    deadline: float | None = None  # the next scan's arrival (None for the last scan)
    warming_up: bool = False     # no forecast was due yet: neither timed nor counted
    wanted: bool = True          # False: the caller wanted no forecast of it (observed only)
    refused: str | None = None   # the stream refused the scan: this error type's name

    @property
    def latency(self) -> float | None:
        return None if self.end is None else self.end - self.arrival

    @property
    def missed(self) -> bool:
        """A wanted forecast that was not made, or one finished after the next scan arrived."""
        late = self.deadline is not None and self.end is not None and self.end > self.deadline
        return self.wanted and self.refused is None and (not self.forecast or late)


@dataclass
class SensorReplay:
    outcomes: list[ScanOutcome] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        """Latency p50 / p95 / max in ms of forecast scans, re-anchor scans apart; deadline
        misses (forecasts after the next scan's arrival, and superseded scans)."""
        refused = [o for o in self.outcomes if o.refused is not None]
        timed = [o for o in self.outcomes if not o.warming_up and o.refused is None]
        forecast = [o for o in timed if o.forecast]
        # The last scan has no deadline; a scan the caller wanted no forecast of cannot miss.
        offered = [o for o in timed if o.deadline is not None and o.wanted]

        def stats(group: Sequence[ScanOutcome]) -> dict[str, float | int | None]:
            ms = np.array([1e3 * o.latency for o in group], dtype=np.float64)
            if not len(ms):
                return {"n": 0, "p50": None, "p95": None, "max": None}
            return {"n": int(len(ms)), "p50": float(np.percentile(ms, 50)),
                    "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}

        other = stats([o for o in forecast if not o.reanchor])
        reanchor = stats([o for o in forecast if o.reanchor])
        missed = sum(o.missed for o in offered)
        ratio = (None if reanchor["p95"] is None or not other["p50"]
                 else reanchor["p95"] / other["p50"])
        jitter = None if not other["p50"] else other["p95"] / other["p50"]
        by_error: dict[str, int] = {}
        for o in refused:
            by_error[o.refused] = by_error.get(o.refused, 0) + 1
        return {
            "scans": len(self.outcomes),
            "warming_up": sum(o.warming_up and o.refused is None for o in self.outcomes),
            "refused": len(refused), "refused_by_error": dict(sorted(by_error.items())),
            "forecasts": len(forecast),
            "superseded": sum(o.wanted and not o.forecast for o in timed),
            "observed_only": sum(not o.wanted for o in timed),
            "deadline_misses": missed,
            "deadline_miss_rate": missed / len(offered) if offered else None,
            "latency_ms": {"other": other, "reanchor": reanchor},
            "reanchor_p95_over_other_p50": ratio,
            "other_p95_over_other_p50": jitter,
        }


def summary(report: dict[str, Any]) -> str:
    """One line of a :meth:`SensorReplay.report`: forecasts, misses and latencies, for the
    command lines that print it."""
    lat = report["latency_ms"]

    def ms(group: dict[str, Any]) -> str:
        return "/".join("-" if group[k] is None else f"{group[k]:.1f}" for k in ("p50", "p95", "max"))

    return (f"{report['forecasts']} forecasts, {report['superseded']} superseded, "
            f"{report['deadline_misses']} deadline misses; latency p50/p95/max "
            f"{ms(lat['other'])} ms, re-anchor scans {ms(lat['reanchor'])} ms"
            + ("" if not report["refused"] else "; refused: " + ", ".join(
                f"{n} {name}" for name, n in report["refused_by_error"].items())))


# ``arrivals`` of a replay that pushes each scan as soon as the runtime is free for it.
BACK_TO_BACK = None


def periodic_arrivals(count: int, hz: float) -> list[float]:
    """Arrivals of ``count`` scans at a fixed rate of ``hz`` (a sensor's nominal period instead
    of its recorded times)."""
    if not hz > 0:
        raise ConfigError(f"a sensor rate must be positive, got {hz}")
    return [i / hz for i in range(count)]


def replay_at_sensor_rate(arrivals: Sequence[float] | None, pusher: Pusher,
                          clock: Clock | None = None, count: int | None = None,
                          forecast_wanted: Callable[[int], bool] | None = None) -> SensorReplay:
    """Push scan ``i`` no earlier than ``arrivals[i]`` seconds after the start (recorded times
    from the first scan's), latest wins (see the module docstring). ``arrivals``
    :data:`BACK_TO_BACK` pushes ``count`` scans back to back. ``forecast_wanted(i)`` False:
    scan ``i`` is only observed (default: every scan wants a forecast)."""
    clock = clock or WallClock()
    wanted = forecast_wanted or (lambda i: True)
    start = clock.now()
    paced = arrivals is not BACK_TO_BACK
    n = len(arrivals) if paced else int(count or 0)
    # Back to back, a scan is due when the push before it ended.
    due = [start + a - arrivals[0] for a in arrivals] if paced else [start] + [0.0] * n
    out = SensorReplay()
    i = 0
    while i < n:
        clock.sleep_until(due[i])
        now = clock.now()
        newest = i
        while paced and newest + 1 < n and due[newest + 1] <= now:
            newest += 1
        for k in range(i, newest):   # arrived while the runtime was busy: observed only
            pushed = pusher.push(k, False)
            out.outcomes.append(ScanOutcome(k, due[k], False, pushed.reanchor,
                                            deadline=due[k + 1], warming_up=pushed.warming_up,
                                            wanted=wanted(k), refused=pushed.refused))
        want = wanted(newest)
        pushed = pusher.push(newest, want)
        end = clock.now()
        if not paced:
            due[newest + 1] = end
        deadline = due[newest + 1] if newest + 1 < n else None
        made = want and pushed.refused is None
        out.outcomes.append(ScanOutcome(newest, due[newest], made, pushed.reanchor,
                                        end if made else None, deadline, pushed.warming_up, want,
                                        pushed.refused))
        if deadline is not None and clock.now() < deadline:
            pusher.idle(deadline)
        i = newest + 1
    return out


class PredictorPusher:
    """A :class:`Pusher` over a :class:`StreamingPredictor` and scans held in memory (a sensor
    delivers them so: reading files is no part of a scan's latency)."""

    def __init__(self, predictor: StreamingPredictor,
                 scans: Sequence[tuple[np.ndarray, Pose2D, float]],
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.predictor = predictor
        self.scans = scans
        self.clock = clock

    def push(self, index: int, forecast: bool) -> Pushed:
        before = self.predictor.reanchoring
        tau_i = self.predictor.model.metadata.tau_i
        try:
            res = self.predictor.push(*self.scans[index], forecast=forecast)
        except StreamError as e:   # bad input: the stream is as it was, the replay goes on
            return Pushed(before, self.predictor.frames_seen < tau_i, type(e).__name__)
        return Pushed(before or self.predictor.reanchoring, res.frames_seen < tau_i)

    def idle(self, until: float) -> None:
        self.predictor.run_idle(until, self.clock)


def recorded_arrivals(timestamps: Sequence[float], rate: float = 1.0) -> list[float]:
    """Arrivals at the recorded ``timestamps``, from the first one's; ``rate`` > 1 plays
    faster."""
    if not rate > 0:
        raise ConfigError(f"rate must be positive, got {rate}")
    return [(t - timestamps[0]) / rate for t in timestamps]


def replay_stream(predictor: StreamingPredictor, scans: Sequence[tuple[np.ndarray, Pose2D, float]],
                  rate: float = 1.0) -> SensorReplay:
    """``scans`` (points, pose, timestamp) pushed into ``predictor`` at their recorded times
    (``rate`` > 1 plays faster), on the wall clock."""
    arrivals = recorded_arrivals([s[2] for s in scans], rate)
    clock = WallClock()
    return replay_at_sensor_rate(arrivals, PredictorPusher(predictor, scans, clock.now), clock)


def drive_scans(drive: Any, count: int, progress: bool = False
                ) -> list[tuple[np.ndarray, Pose2D, float]]:
    """The first ``count`` scans of a drive (a ``KittiDrive`` or ``BagDrive``) as (points, pose,
    timestamp), read into memory first: a sensor delivers them so, and reading files is no part
    of a latency."""
    poses, stamps = drive.poses(), drive.timestamps
    return [(drive.scan(j), poses[j], float(stamps[j]))
            for j in tqdm(range(count), desc="reading scans", disable=not progress)]
