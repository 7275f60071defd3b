"""Streams as resources: a bounded set of open streams, each with one predictor, closed by DELETE
or after an idle TTL.

Everything here runs on the event loop thread only (no locks): the predictor itself is touched
from inference threads, one batch at a time per stream, by :mod:`ogm_service.scheduler`.
"""

from __future__ import annotations

import secrets
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable


class StreamNotFound(KeyError):
    def __init__(self, stream_id: str) -> None:
        super().__init__(stream_id)
        self.stream_id = stream_id

    def __str__(self) -> str:
        return f"no stream {self.stream_id!r} (never created, deleted, or expired after its idle TTL)"


class StreamLimitReached(RuntimeError):
    """The service already holds its maximum number of streams."""


@dataclass
class Stream:
    id: str
    model: str
    mode: str
    frame_id: str
    predictor: Any
    created_wall: float
    last_access: float
    # Scans accepted but not yet given to the predictor (oldest first), and the batch it is
    # running now; both hold scheduler jobs.
    pending: deque = field(default_factory=deque)
    running: list = field(default_factory=list)
    observed_timestamp: float | None = None
    frames_seen: int = 0
    skipped: int = 0
    closed: bool = False

    @property
    def busy(self) -> bool:
        return bool(self.running) or bool(self.pending)

    def last_accepted_timestamp(self) -> float | None:
        """The newest timestamp accepted (queued, running or observed): a push must be after it."""
        ts = [j.scan.timestamp for j in (*self.running, *self.pending)]
        if self.observed_timestamp is not None:
            ts.append(self.observed_timestamp)
        return max(ts) if ts else None


class StreamRegistry:
    def __init__(self, max_streams: int, ttl_s: float,
                 on_expire: Callable[[Stream], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.max_streams = max_streams
        self.ttl_s = ttl_s
        self._on_expire = on_expire
        self._clock = clock
        self._streams: dict[str, Stream] = {}
        # Slots promised to creations still loading their predictor, so the bound holds while
        # they are off the event loop.
        self._reserved = 0

    def __len__(self) -> int:
        return len(self._streams)

    def reserve(self) -> None:
        """Hold a slot for a stream about to be created; raises when the set is full."""
        self.expire()
        if len(self._streams) + self._reserved >= self.max_streams:
            raise StreamLimitReached(f"stream limit reached ({self.max_streams} open streams); "
                                     f"delete one or wait for idle streams to expire "
                                     f"(TTL {self.ttl_s:g} s)")
        self._reserved += 1

    def release(self) -> None:
        self._reserved -= 1

    def add(self, model: str, mode: str, frame_id: str, predictor: Any) -> Stream:
        """Create a stream in a slot taken by :meth:`reserve`."""
        self.release()
        sid = secrets.token_hex(8)
        now = self._clock()
        s = Stream(id=sid, model=model, mode=mode, frame_id=frame_id, predictor=predictor,
                   created_wall=time.time(), last_access=now)
        self._streams[sid] = s
        return s

    def get(self, stream_id: str) -> Stream:
        """The stream, refreshed as used now; expired streams are gone."""
        self.expire()
        s = self._streams.get(stream_id)
        if s is None:
            raise StreamNotFound(stream_id)
        self.touch(s)
        return s

    def touch(self, s: Stream) -> None:
        s.last_access = self._clock()

    def remove(self, stream_id: str) -> Stream:
        s = self._streams.pop(stream_id, None)
        if s is None:
            raise StreamNotFound(stream_id)
        s.closed = True
        return s

    def idle_s(self, s: Stream) -> float:
        return self._clock() - s.last_access

    def expires_in_s(self, s: Stream) -> float:
        return max(0.0, self.ttl_s - self.idle_s(s))

    def expire(self) -> list[Stream]:
        """Close streams idle for longer than the TTL; a stream with scans in flight is not idle."""
        now = self._clock()
        gone = [s for s in self._streams.values()
                if not s.busy and now - s.last_access > self.ttl_s]
        for s in gone:
            self.remove(s.id)
            if self._on_expire is not None:
                self._on_expire(s)
        return gone

    def streams(self) -> list[Stream]:
        return list(self._streams.values())
