"""Inference off the event loop, with an overload policy.

* A fixed pool of ``workers`` threads runs the predictors; the event loop only parses, queues and
  answers. At most ``max_queue`` scans wait over all streams (more: :class:`QueueFull`, answered
  503 + Retry-After), at most ``max_pending_per_stream`` on one stream (more:
  :class:`StreamBacklog`, 429 + Retry-After).
* One stream's scans run one batch at a time, in arrival order, so pushes to a stream are
  serialised and never interleave.
* Latest scan wins: when scans pile up on a stream while its previous batch runs, the next batch
  takes all of them; every scan in it is *observed* (its grid enters the history, and in
  streaming mode the recurrent state steps through it, ``push(..., forecast=False)``) but only
  the newest is *forecast*, so the skipped scans cost their grid (and, streaming, one step), not
  a prediction phase. The older ones are answered ``superseded`` with no forecast. So a
  client that outruns the model gets the freshest prediction at the model's pace, and no scan is
  lost from the history. (Should the newest scan of a batch be rejected, the others were still
  only observed: they are answered ``superseded`` too.)
* Freshness: a batch's newest scan that waited longer than its deadline (``max_wait_s``, the
  server's or the push's own) before inference started is observed only too, and answered
  ``stale``: a forecast that late is of no use to a planner, and the client must not resend it.
* ``Retry-After`` of a refusal is the scheduler's estimate of when the queue will have drained
  (the mean batch time so far, times the rounds of batches the queue holds), so clients back off
  in proportion to the overload instead of coming back after a fixed second.
"""

from __future__ import annotations

import asyncio
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

from .codec import Scan
from .metrics import ServiceMetrics
from .registry import Stream


class Overloaded(RuntimeError):
    """A scan refused for load; ``retry_after_s`` is when to try again."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class QueueFull(Overloaded):
    """The service-wide inference queue is full."""


class StreamBacklog(Overloaded):
    """Too many scans wait on one stream."""


class StreamClosed(RuntimeError):
    """The stream was deleted while the scan waited."""


@dataclass
class Outcome:
    """What happened to one scan: ``status`` is ``forecast``, ``warming_up`` (observed, not
    enough history for a forecast yet), ``superseded`` (observed, a newer scan of the same batch
    was forecast; its own forecast, if computed, is dropped) or ``stale`` (observed, not forecast:
    it waited past its deadline); ``result`` is the runtime's PushResult."""

    status: str
    result: Any
    frames_seen: int
    queue_s: float
    inference_s: float


@dataclass
class Job:
    scan: Scan
    accepted_at: float
    future: asyncio.Future
    restart: str | None = None  # why the stream's history is dropped before this scan
    max_wait_s: float = math.inf
    stale: bool = False         # set by the worker when the batch starts


@dataclass(frozen=True)
class Step:
    """One scan of a batch as the runtime is to take it."""

    scan: Scan
    forecast: bool
    restart: str | None


# ``execute(predictor, steps)`` pushes every step in order; returns one entry per step: the
# runtime's PushResult or the exception it raised for that scan (the stream then unchanged).
Execute = Callable[[Any, list[Step]], list[Any]]

# Weight of the newest batch in the running mean of batch time behind Retry-After.
EWMA_WEIGHT = 0.2
MAX_RETRY_AFTER_S = 60


class InferenceScheduler:
    def __init__(self, workers: int, max_queue: int, max_pending_per_stream: int,
                 execute: Execute, metrics: ServiceMetrics) -> None:
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ogm-infer")
        self.max_queue = max_queue
        self.max_pending_per_stream = max_pending_per_stream
        self._execute = execute
        self._metrics = metrics
        self.workers = workers
        self.queued = 0
        self._tasks: set[asyncio.Task] = set()
        self._draining = 0          # streams with a batch running or waiting for a worker
        self.batch_s: float | None = None

    async def run_blocking(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run other blocking runtime work (loading a predictor) on the same pool."""
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    def retry_after_s(self, whole_queue: bool) -> float:
        """Seconds until the queue (``whole_queue``) or one stream's next batch should have run."""
        batch = self.batch_s if self.batch_s is not None else 1.0
        rounds = math.ceil(self._draining / self.workers) if whole_queue else 1
        return min(MAX_RETRY_AFTER_S, max(1.0, batch * max(1, rounds)))

    def check(self, stream: Stream) -> None:
        """Raise :class:`QueueFull` or :class:`StreamBacklog` if a scan for ``stream`` would be
        refused now."""
        if self.queued >= self.max_queue:
            raise QueueFull(f"inference queue full ({self.max_queue} scans waiting)",
                            self.retry_after_s(True))
        if len(stream.pending) >= self.max_pending_per_stream:
            raise StreamBacklog(f"stream {stream.id} has {len(stream.pending)} scans waiting; "
                                "send slower or wait for the forecasts", self.retry_after_s(False))

    def submit(self, stream: Stream, scan: Scan, max_wait_s: float, restart: str | None = None
               ) -> asyncio.Future:
        """Queue a scan on its stream; the future resolves to an :class:`Outcome` or raises the
        runtime's error for that scan (the stream is then unchanged)."""
        self.check(stream)
        loop = asyncio.get_running_loop()
        job = Job(scan=scan, accepted_at=time.perf_counter(), future=loop.create_future(),
                  restart=restart, max_wait_s=max_wait_s)
        stream.pending.append(job)
        self._set_queued(self.queued + 1)
        # One drain task per stream: keyed on a flag set here, not on ``running``, which stays
        # empty until the new task first runs (a second push in between would start a second
        # task, and two batches of one stream could then race for its lock out of order).
        if not stream.draining:
            stream.draining = True
            self._draining += 1
            task = loop.create_task(self._drain(stream))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        return job.future

    def cancel(self, stream: Stream) -> None:
        """Fail the scans still waiting on a deleted stream (its running batch completes)."""
        while stream.pending:
            job = stream.pending.popleft()
            self._set_queued(self.queued - 1)
            if not job.future.done():
                job.future.set_exception(StreamClosed(f"stream {stream.id} was deleted"))

    async def _drain(self, stream: Stream) -> None:
        loop = asyncio.get_running_loop()
        try:
            while stream.pending and not stream.closed:
                batch = list(stream.pending)
                stream.pending.clear()
                stream.running = batch
                try:
                    start, results, end = await loop.run_in_executor(
                        self._pool, self._timed, stream.predictor, batch)
                except Exception as exc:  # the runtime broke, not the input: fail the batch
                    start = end = time.perf_counter()
                    results = [exc] * len(batch)
                elapsed = end - start
                self.batch_s = elapsed if self.batch_s is None else \
                    (1 - EWMA_WEIGHT) * self.batch_s + EWMA_WEIGHT * elapsed
                for job in batch:
                    self._metrics.queue_wait.observe(start - job.accepted_at)
                self._metrics.inference_time.labels(stream.model, stream.mode).observe(elapsed)
                stream.running = []
                self._set_queued(self.queued - len(batch))
                for job, res in zip(batch, results):
                    self._settle(stream, job, res, start, elapsed)
        finally:
            stream.draining = False
            self._draining -= 1

    def _timed(self, predictor: Any, batch: list[Job]) -> tuple[float, list[Any], float]:
        # Timed in the worker thread, so that waiting for a free worker counts as queueing, and
        # the deadline is judged when inference really starts.
        start = time.perf_counter()
        newest = batch[-1]
        newest.stale = start - newest.accepted_at > newest.max_wait_s
        steps = [Step(j.scan, forecast=j is newest and not j.stale, restart=j.restart)
                 for j in batch]
        results = self._execute(predictor, steps)
        return start, results, time.perf_counter()

    def _settle(self, stream: Stream, job: Job, res: Any, start: float, elapsed: float) -> None:
        if isinstance(res, BaseException):
            if not job.future.done():
                job.future.set_exception(res)
            return
        stream.observed_timestamp = job.scan.timestamp
        stream.frames_seen = res.frames_seen
        self._metrics.steps.labels(stream.mode, "caller").observe(res.steps)
        if res.background_steps:
            self._metrics.steps.labels(stream.mode, "background").observe(res.background_steps)
        if job.stale:
            status = "stale"
            stream.stale += 1
        elif not res.forecast_requested:
            status = "superseded"
            stream.skipped += 1
        else:
            status = "forecast" if res.forecast is not None else "warming_up"
        self._metrics.scans.labels(status).inc()
        if not job.future.done():
            job.future.set_result(Outcome(status=status, result=res, frames_seen=res.frames_seen,
                                          queue_s=start - job.accepted_at, inference_s=elapsed))

    def _set_queued(self, n: int) -> None:
        self.queued = n
        self._metrics.queued_scans.set(n)

    def shutdown(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        self._pool.shutdown(wait=False, cancel_futures=True)
