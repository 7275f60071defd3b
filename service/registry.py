"""Streams as resources: a bounded set of open streams, each with one predictor and one owner
(the principal that created it), closed by DELETE or after an idle TTL.

A principal sees only its own streams: another's stream id is answered exactly like an unknown
one, so ids do not leak across principals. Each principal has its own quota under the
service-wide limit. Ids are the server's (random) or the client's own (``PUT /v1/streams/{id}``,
a v2 ``sequence_id``: the vehicle's name, so that a front can route by it); either way a stream
is keyed by (owner, id), so two principals may both name a stream ``truck-7``.

Everything here runs on the event loop thread only (no locks): the predictor itself is touched
from inference threads, one batch at a time per stream, by :mod:`ogm_service.scheduler`.
"""

from __future__ import annotations

import re
import secrets
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable


# Client-chosen ids: what a path segment, an HTTP header value (the front's routing key) and a
# log line carry without escaping; not "." or "..", which a path segment cannot carry as an id
# (clients and proxies resolve them as dot segments).
CLIENT_ID_RE = re.compile(r"(?!\.\.?$)[A-Za-z0-9_.:-]{1,64}")
CLIENT_ID_RULE = "1-64 of A-Z a-z 0-9 _ . : -, not '.' or '..'"


class StreamNotFound(KeyError):
    def __init__(self, stream_id: str) -> None:
        super().__init__(stream_id)
        self.stream_id = stream_id

    def __str__(self) -> str:
        return f"no stream {self.stream_id!r} (never created, deleted, or expired after its idle TTL)"


class StreamLimitReached(RuntimeError):
    """The service, or the principal, already holds its maximum number of streams;
    ``retry_after_s`` is when the earliest of the streams that count would expire if left idle."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


@dataclass
class Stream:
    id: str
    owner: str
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
    stale: int = 0
    # Scans refused in a row for being far behind the stream's clock (see ogm_service.timing).
    rewinds: list = field(default_factory=list)
    closed: bool = False
    draining: bool = False      # a scheduler task is taking this stream's batches

    @property
    def busy(self) -> bool:
        return bool(self.running) or bool(self.pending)

    def last_accepted_timestamp(self) -> float | None:
        """The timestamp of the newest scan accepted (queued, running or observed): a push must be
        after it. Accepted scans increase except at a restart, so the newest in arrival order is
        the one that counts."""
        jobs = (*self.running, *self.pending)
        return jobs[-1].scan.timestamp if jobs else self.observed_timestamp


class StreamRegistry:
    def __init__(self, max_streams: int, ttl_s: float, per_owner: int | None = None,
                 on_expire: Callable[[Stream], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.max_streams = max_streams
        self.per_owner = max_streams if per_owner is None else per_owner
        self.ttl_s = ttl_s
        self._on_expire = on_expire
        self._clock = clock
        self._streams: dict[tuple[str, str], Stream] = {}
        # Slots promised to creations still loading their predictor, so the bound holds while
        # they are off the event loop.
        self._reserved = 0
        self._reserved_by: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._streams)

    def reserve(self, owner: str) -> None:
        """Hold a slot for a stream ``owner`` is about to create; raises when the service or the
        owner's quota is full."""
        self.expire()
        mine = [s for s in self._streams.values() if s.owner == owner]
        if len(mine) + self._reserved_by.get(owner, 0) >= self.per_owner:
            raise StreamLimitReached(
                f"principal {owner!r} has {len(mine)} open streams, its limit of "
                f"{self.per_owner}; delete one or wait for idle ones to expire (TTL "
                f"{self.ttl_s:g} s)", self._first_expiry(mine))
        if len(self._streams) + self._reserved >= self.max_streams:
            raise StreamLimitReached(
                f"stream limit reached ({self.max_streams} open streams); delete one or wait "
                f"for idle streams to expire (TTL {self.ttl_s:g} s)",
                self._first_expiry(list(self._streams.values())))
        self._reserved += 1
        self._reserved_by[owner] = self._reserved_by.get(owner, 0) + 1

    def release(self, owner: str) -> None:
        self._reserved -= 1
        self._reserved_by[owner] -= 1

    def _first_expiry(self, streams: list[Stream]) -> float:
        idle = [self.expires_in_s(s) for s in streams if not s.busy]
        return min(idle) if idle else self.ttl_s

    def add(self, owner: str, model: str, mode: str, frame_id: str, predictor: Any,
            stream_id: str | None = None) -> Stream:
        """Create a stream in a slot taken by :meth:`reserve`, with the client's ``stream_id``
        (which the caller has checked is free: :meth:`find`) or a new random one."""
        self.release(owner)
        sid = stream_id or secrets.token_hex(8)
        while stream_id is None and (owner, sid) in self._streams:
            sid = secrets.token_hex(8)
        if (owner, sid) in self._streams:
            raise ValueError(f"stream {sid!r} of {owner!r} exists")
        now = self._clock()
        s = Stream(id=sid, owner=owner, model=model, mode=mode, frame_id=frame_id,
                   predictor=predictor, created_wall=time.time(), last_access=now)
        self._streams[(owner, sid)] = s
        return s

    def find(self, stream_id: str, owner: str) -> Stream | None:
        """``owner``'s stream of that id, or None; not refreshed."""
        self.expire()
        return self._streams.get((owner, stream_id))

    def get(self, stream_id: str, owner: str) -> Stream:
        """``owner``'s stream, refreshed as used now; expired streams are gone, and another
        principal's stream is not found."""
        s = self.find(stream_id, owner)
        if s is None:
            raise StreamNotFound(stream_id)
        self.touch(s)
        return s

    def touch(self, s: Stream) -> None:
        s.last_access = self._clock()

    def remove(self, s: Stream) -> Stream:
        if self._streams.get((s.owner, s.id)) is not s:
            raise StreamNotFound(s.id)
        del self._streams[(s.owner, s.id)]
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
            self.remove(s)
            if self._on_expire is not None:
                self._on_expire(s)
        return gone

    def streams(self, owner: str) -> list[Stream]:
        return [s for s in self._streams.values() if s.owner == owner]

    def count_by_owner(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for s in self._streams.values():
            out[s.owner] = out.get(s.owner, 0) + 1
        return out


class TimestampRefused(ValueError):
    """A scan whose timestamp the stream cannot take (answered 409)."""


def admit_timestamp(s: Stream, ts: float, reset: bool, max_gap_s: float, rewind_after: int) -> bool:
    """Whether a scan at ``ts`` restarts ``s`` (True) or continues it (False); raises
    :class:`TimestampRefused` for a scan the stream must not take.

    The rule: a scan continues the stream when it is after the last accepted one. One that is not
    is refused, except that ``rewind_after`` such scans in a row, each more than ``max_gap_s``
    behind and each after the one before, say that the clock itself went back (a wild timestamp
    was accepted, or the sensor's clock restarted): the last of them restarts the stream on the
    new clock. A scan with ``reset`` restarts it at once. Refused scans change nothing but this
    count."""
    last = s.last_accepted_timestamp()
    if reset or last is None or ts > last:
        s.rewinds.clear()
        return reset and last is not None
    behind = last - ts
    if behind <= max_gap_s:
        s.rewinds.clear()
        raise TimestampRefused(f"timestamp {ts!r} is not after the stream's last accepted "
                               f"timestamp {last!r}: a late or repeated scan")
    if s.rewinds and ts <= s.rewinds[-1]:
        s.rewinds.clear()
    s.rewinds.append(ts)
    if len(s.rewinds) >= rewind_after:
        s.rewinds.clear()
        return True
    left = rewind_after - len(s.rewinds)
    raise TimestampRefused(
        f"timestamp {ts!r} is {behind:.3f} s behind the stream's last accepted timestamp "
        f"{last!r}; {left} more scan(s) in a row like it restart the stream on the new clock "
        f"(or send \"reset\": true)")
