"""A re-anchor: a new rolling frame's init-phase and catch-up, run beside the answering frame on
the worker thread its model's streams share (:class:`ReanchorWorker`), or without one in slices
by the pushes up to its switch.

A :class:`Reanchor` is a value like the rest of a stream's carry: :meth:`Reanchor.add` and
:meth:`Reanchor.run_some` return a new one and leave the old as it was. On the worker each added
scan is a future that steps the track its predecessor's future returns (one thread runs them in
order); without a worker the scans wait in :attr:`Reanchor.queue` and :attr:`Reanchor.done`
holds the track after those already run. A push that fails after it gave the worker scans
cancels the futures it made: the stream's re-anchor is the one it had before the push.
"""

from __future__ import annotations

import threading
from concurrent.futures import CancelledError, Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

from .track import RollingStepper, Track
from .validation import AcceptedScan


class ReanchorWorker:
    """The re-anchor worker thread of one loaded model, shared by its streams, started on first
    use: one thread, so that a re-anchor takes the second core and no more."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None

    def executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="ogm-reanchor")
            return self._pool


@dataclass(frozen=True)
class Progress:
    """A re-anchor's track after the scans run so far, and the steps they took."""

    track: Track
    steps: int = 0


def _advance(before: Future | Progress, stepper: RollingStepper, scan: AcceptedScan, fill: int,
             dropped: threading.Event | None = None) -> Progress:
    if dropped is not None and dropped.is_set():
        raise CancelledError("the stream dropped this re-anchor")
    done = before.result() if isinstance(before, Future) else before
    track, steps = stepper.advance(done.track, scan, fill)
    return Progress(track, done.steps + steps)


@dataclass(frozen=True)
class Reanchor:
    """A new frame's init-phase and catch-up (see the module docstring). ``done``: what has run on
    this thread; ``queue``: the scans (and their fill steps) still to run here; ``head``: the
    last scan given to the worker, whose future returns the track after it (only the head is
    held, so a running re-anchor keeps one track, not one per scan); ``dropped``: set when the
    stream drops the re-anchor, so that the worker skips its scans still queued."""

    done: Progress
    queue: tuple[tuple[AcceptedScan, int], ...] = ()
    head: Future | None = None
    dropped: threading.Event = field(default_factory=threading.Event, compare=False)

    @classmethod
    def start(cls, track: Track) -> "Reanchor":
        return cls(Progress(track))

    def add(self, stepper: RollingStepper, scan: AcceptedScan, fill: int,
            worker: ThreadPoolExecutor | None) -> "Reanchor":
        """This re-anchor with ``scan`` (after ``fill`` fed-back steps) to run next: on the
        worker when there is one (the new :attr:`head`), else queued for :meth:`run_some`."""
        if worker is None:
            return replace(self, queue=self.queue + ((scan, fill),))
        before = self.done if self.head is None else self.head
        return replace(self, head=worker.submit(_advance, before, stepper, scan, fill,
                                                self.dropped))

    @property
    def queued(self) -> int:
        return len(self.queue)

    def run_some(self, stepper: RollingStepper, n: int) -> tuple["Reanchor", int]:
        """This re-anchor after running up to ``n`` queued scans on this thread, and the steps
        they took."""
        done = self.done
        for scan, fill in self.queue[:n]:
            done = _advance(done, stepper, scan, fill)
        return replace(self, done=done, queue=self.queue[n:]), done.steps - self.done.steps

    def finish(self, stepper: RollingStepper) -> tuple[Track, int, int]:
        """The new frame's track once every scan has run (waiting for the worker, running what is
        queued here), the steps run here and those the worker ran."""
        if self.head is not None:
            done = self.head.result()
            return done.track, 0, done.steps
        finished, ran = self.run_some(stepper, self.queued)
        return finished.done.track, ran, 0

    def drop(self) -> None:
        """The stream no longer needs this re-anchor: the worker skips what it has not begun."""
        self.dropped.set()
        if self.head is not None:
            self.head.cancel()
