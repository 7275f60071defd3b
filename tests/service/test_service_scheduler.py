"""The service's overload policy, deterministically: a real predictor whose first batch is held
until scans have piled up behind it."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from conftest import KITTI_DATE, KITTI_DRIVE
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service.catalog import ModelCatalog
from ogm_service.codec import Scan
from ogm_service.metrics import ServiceMetrics
from ogm_service.registry import StreamRegistry
from ogm_service.scheduler import InferenceScheduler, QueueFull, StreamBacklog, StreamClosed
from tiny_export import tiny_export

WAIT = 60.0  # the freshness deadline, out of the way where a test is not about it


@pytest.fixture(scope="module")
def scans(kitti_root) -> list[Scan]:
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = d.poses()
    return [Scan(d.scan(i)[::8].copy(), poses[i], float(d.timestamps[i])) for i in range(13)]


@pytest.fixture(scope="module")
def prototype(tmp_path_factory) -> StreamingPredictor:
    return StreamingPredictor.from_export_dir(str(tiny_export(tmp_path_factory)),
                                              backend="onnxruntime")


class Held:
    """The catalog's real execute, made to wait for ``release`` on its first call."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.started = threading.Event()
        self.calls: list[int] = []

    def __call__(self, predictor, batch):
        self.calls.append(len(batch))
        self.started.set()
        self.gate.wait(30)
        return ModelCatalog.execute(predictor, batch)


async def _wait(event: threading.Event) -> None:
    while not event.is_set():
        await asyncio.sleep(0.005)


def held_stream(prototype, max_pending_per_stream: int = 4, workers: int = 1):
    """A scheduler over :class:`Held`, and one stream of car's in a registry."""
    held = Held()
    metrics = ServiceMetrics()
    sched = InferenceScheduler(workers=workers, max_queue=16,
                               max_pending_per_stream=max_pending_per_stream, execute=held,
                               metrics=metrics)
    reg = StreamRegistry(max_streams=4, ttl_s=60)
    reg.reserve("car")
    return held, metrics, sched, reg, reg.add("car", "tiny", "exact", "velodyne",
                                             prototype.new_stream())


async def warm_then_hold(held: Held, sched: InferenceScheduler, s, scans) -> asyncio.Future:
    """Ten scans one at a time (the history fills, forecasts start), then the 11th held in its
    batch: its future."""
    held.gate.set()
    for sc in scans[:10]:
        out = await sched.submit(s, sc, WAIT)
    assert out.status == "forecast" and out.frames_seen == 10
    held.gate.clear()
    held.started.clear()
    first = sched.submit(s, scans[10], WAIT)
    await _wait(held.started)
    return first


def test_latest_scan_wins_and_skipped_scans_are_observed(prototype, scans):
    held, metrics, sched, _, s = held_stream(prototype)

    async def run():
        first = await warm_then_hold(held, sched, s, scans)
        # Pile scans up behind the held batch.
        piled = [sched.submit(s, sc, WAIT) for sc in scans[11:13]]
        assert s.last_accepted_timestamp() == scans[12].timestamp
        assert len(s.pending) == 2 and len(s.running) == 1 and sched.queued == 3
        sched.max_queue = 3  # three scans accepted and not yet observed: a queue of 3 is full
        with pytest.raises(QueueFull):
            sched.submit(s, Scan(scans[12].points, scans[12].pose, scans[12].timestamp + 0.1), WAIT)
        sched.max_queue = 16
        held.gate.set()
        return await first, [await p for p in piled]

    first, piled = asyncio.run(run())
    # The held batch had one scan; the two that piled up behind it ran as one batch, of which
    # only the newest was forecast; the older one was observed (it is in the history).
    assert held.calls[-2:] == [1, 2]
    assert first.status == "forecast"
    assert [p.status for p in piled] == ["superseded", "forecast"]
    assert [p.frames_seen for p in piled] == [12, 13]
    assert s.frames_seen == 13 and s.skipped == 1
    ref = prototype.new_stream()
    want = [ref.push(sc.points, sc.pose, sc.timestamp) for sc in scans][-1].forecast
    got = piled[-1].result.forecast
    assert np.array_equal(got.probs, want.probs) and np.array_equal(got.no_evidence, want.no_evidence)
    assert 'ogm_scans_total{outcome="superseded"} 1.0' in metrics.render().decode()
    sched.shutdown()


def test_backlog_per_stream_and_delete_while_waiting(prototype, scans):
    held, _, sched, reg, s = held_stream(prototype, max_pending_per_stream=2)

    async def run():
        running = sched.submit(s, scans[0], WAIT)
        await _wait(held.started)
        waiting = [sched.submit(s, sc, WAIT) for sc in scans[1:3]]
        with pytest.raises(StreamBacklog):
            sched.submit(s, scans[3], WAIT)
        assert sched.queued == 3
        # Deleting the stream fails what waits; what runs completes.
        reg.remove(s)
        sched.cancel(s)
        held.gate.set()
        done = await running
        errors = []
        for w in waiting:
            with pytest.raises(StreamClosed):
                await w
            errors.append(True)
        return done, errors, sched.queued

    done, errors, queued = asyncio.run(run())
    assert done.status == "warming_up" and done.frames_seen == 1
    assert errors == [True, True] and queued == 0
    sched.shutdown()


def test_a_scan_that_waited_past_its_deadline_is_observed_not_forecast(prototype, scans):
    held, metrics, sched, _, s = held_stream(prototype)

    async def run():
        first = await warm_then_hold(held, sched, s, scans)
        # Waits behind the held batch for longer than its own 50 ms deadline.
        late = sched.submit(s, scans[11], 0.05)
        await asyncio.sleep(0.3)
        assert sched.retry_after_s(True) >= 1.0
        held.gate.set()
        return await first, await late

    first, late = asyncio.run(run())
    assert first.status == "forecast"
    assert late.status == "stale" and late.result.forecast is None and late.queue_s > 0.05
    # Stale is observed: the history holds it, and the next forecast equals a control stream's.
    assert late.frames_seen == 12 and s.stale == 1 and s.skipped == 0
    ref = prototype.new_stream()
    for sc in scans[:12]:
        ref.push(sc.points, sc.pose, sc.timestamp)
    want = ref.push(scans[12].points, scans[12].pose, scans[12].timestamp).forecast
    got = asyncio.run(_one(sched, s, scans[12]))
    assert got.status == "forecast"
    assert np.array_equal(got.result.forecast.probs, want.probs)
    assert 'ogm_scans_total{outcome="stale"} 1.0' in metrics.render().decode()
    sched.shutdown()


async def _one(sched, s, sc):
    return await sched.submit(s, sc, WAIT)


def test_pushes_in_one_tick_start_one_drain_and_keep_their_order(prototype, scans):
    # Two scans submitted before the first drain task has run: one task must take both, in
    # order, as one batch (two tasks would race two batches for the stream's lock).
    held, _, sched, _, s = held_stream(prototype, workers=2)
    held.gate.set()

    async def run():
        futures = [sched.submit(s, sc, WAIT) for sc in scans[:3]]
        assert len(sched._tasks) == 1
        return [await f for f in futures]

    outs = asyncio.run(run())
    assert held.calls == [3]
    assert [o.frames_seen for o in outs] == [1, 2, 3]
    sched.shutdown()
