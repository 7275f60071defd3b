"""The bare server's connection layer: uvicorn's h11 protocol with what uvicorn lacks, so that
``ogm-serve`` without a front survives idle and slow clients.

uvicorn has no header-read deadline (its idle timer starts only after a response, and any byte
cancels it), and its ``limit_concurrency`` counts idle connections and answers in plain text. An
ASGI app cannot help: it only runs once a request head is parsed. So :class:`GuardedH11Protocol`
(given to uvicorn as ``http=``) adds, per connection:

* **a header deadline**: a new connection must deliver its whole first request head within
  ``header_timeout_s``; after an answer, uvicorn's keep-alive timeout closes a connection that
  sends nothing, and once the next head's first byte arrives the whole head must follow within
  ``header_timeout_s``. A connection that sent part of a head is answered 408 and closed; one that
  sent nothing is closed. The body has its own whole-body deadline in
  :class:`~ogm_service.guard.Gate`.
* **a connection cap**: at most ``max_connections`` connections. A new connection past it
  closes one that waits for a request head (an idle or slow client loses the least: it has no
  request in progress): the longest-waiting of those that never sent a whole request, else the
  longest-waiting keep-alive connection. When none waits, the new connection is
  admitted into a reserve of :data:`HEALTH_RESERVE` connections that answer only
  ``/v2/health/*`` (the Gate answers anything else 503 ``too many connections`` with
  ``Retry-After``). So health and readiness are answered whatever the clients hold, and no
  more than ``max_connections + HEALTH_RESERVE`` client connections stay open (a burst of
  accepts holds more descriptors for a moment, until asyncio has closed the ones evicted).
* **JSON refusals**: the answers this layer writes itself (a malformed request, an incomplete
  head over the size limit, the 408) are :class:`~ogm_service.schemas.ErrorBody` JSON, as the
  app's are.
* **a quiet log under garbage**: uvicorn logs a warning for every malformed request; here at most
  one such line per :data:`INVALID_REQUEST_LOG_INTERVAL_S` goes to the log, server-wide (a
  :class:`LogThrottle` shared by the connections), and the next one says how many were left out.

uvicorn gets the protocol from :func:`guarded_h11`, which binds the limits and the throttle that
every connection of the server shares.
"""

from __future__ import annotations

import asyncio
import functools
import http
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import h11
import msgspec
from uvicorn.protocols.http.h11_impl import H11Protocol

from .guard import MAX_HEAD_BYTES, OVER_CAPACITY_KEY
from .schemas import ErrorBody

# Connections past max_connections that serve health and readiness only.
HEALTH_RESERVE = 8
# uvicorn's warning for each malformed request (h11_impl.H11Protocol.handle_events).
INVALID_REQUEST = "Invalid HTTP request received."
# A client sending garbage in a loop would otherwise write a log line per request, as fast as
# it can send them; one line a minute still shows that it goes on, and the count says how much.
INVALID_REQUEST_LOG_INTERVAL_S = 60.0


@dataclass(frozen=True)
class ConnectionLimits:
    max_connections: int
    header_timeout_s: float


class LogThrottle:
    """At most one warning per ``interval_s``; the next one logged after some were left out says
    how many. One per server, shared by its connections (they all run on the event loop's
    thread, so it needs no lock)."""

    def __init__(self, interval_s: float = INVALID_REQUEST_LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self.clock = clock
        self._logged_at: float | None = None
        self._left_out = 0

    def warning(self, logger: logging.Logger, message: str) -> None:
        now = self.clock()
        if self._logged_at is not None and now - self._logged_at < self.interval_s:
            self._left_out += 1
            return
        if self._left_out:
            logger.warning("%s (%d more in the %.0f s since the last one logged, not logged)",
                           message, self._left_out, now - self._logged_at)
        else:
            logger.warning("%s", message)
        self._logged_at, self._left_out = now, 0


class _ThrottledLogger:
    """uvicorn's logger for one connection, whose warning for a malformed request goes through
    the server's :class:`LogThrottle`; everything else goes to the logger as it is."""

    def __init__(self, logger: logging.Logger, throttle: LogThrottle) -> None:
        self._logger = logger
        self._throttle = throttle

    def warning(self, msg: str, *args: Any, **kwargs: Any) -> None:
        if msg == INVALID_REQUEST and not args and not kwargs:
            self._throttle.warning(self._logger, msg)
        else:
            self._logger.warning(msg, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._logger, name)


def guarded_h11(limits: ConnectionLimits) -> Callable[..., "GuardedH11Protocol"]:
    """The protocol factory to give uvicorn as ``http=``: every connection gets ``limits`` and
    one :class:`LogThrottle` for the whole server."""
    return functools.partial(GuardedH11Protocol, limits=limits, invalid_requests=LogThrottle())


def error_answer(status: int, message: str, headers: tuple[tuple[str, str], ...] = ()) -> bytes:
    """A whole HTTP/1.1 answer with an :class:`ErrorBody`, closing the connection; written to the
    transport directly, since no request (or no valid one) is there for h11 to answer."""
    body = msgspec.json.encode(ErrorBody(message))
    lines = [f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}",
             "content-type: application/json", f"content-length: {len(body)}",
             "connection: close", *(f"{k}: {v}" for k, v in headers)]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


class _HintedConnection(h11.Connection):
    """An h11 connection that keeps the status h11 suggests for the peer's last protocol error
    (431 for an incomplete head over the size limit, else 400)."""

    error_status = 400

    def next_event(self) -> Any:
        try:
            return super().next_event()
        except h11.RemoteProtocolError as e:
            self.error_status = e.error_status_hint
            raise


def _flag_over_capacity(app: Any) -> Any:
    async def over_capacity(scope: dict, receive: Any, send: Any) -> None:
        scope[OVER_CAPACITY_KEY] = True
        await app(scope, receive, send)
    return over_capacity


class GuardedH11Protocol(H11Protocol):
    """See the module docstring; ``limits`` and ``invalid_requests`` are bound by
    :func:`guarded_h11`."""

    def __init__(self, config: Any, server_state: Any, app_state: dict[str, Any],
                 _loop: asyncio.AbstractEventLoop | None = None, *,
                 limits: ConnectionLimits, invalid_requests: LogThrottle) -> None:
        super().__init__(config, server_state, app_state, _loop)
        self.limits = limits
        self.logger = _ThrottledLogger(self.logger, invalid_requests)
        self.conn = _HintedConnection(h11.SERVER, MAX_HEAD_BYTES)
        # Loop time since which this connection waits for a request head (None: a request is in
        # progress), bytes of that head so far, and the head's deadline.
        self.waiting_since: float | None = None
        self.requests = 0           # request heads received on this connection
        self._head_bytes = 0
        self._head_timer: asyncio.TimerHandle | None = None

    # --- admission ---------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._await_head(arm=True)
        if len(self.connections) <= self.limits.max_connections:
            return
        # Connections closed in this burst of accepts stay in the set until asyncio reports them
        # lost: count and choose among the live ones only.
        live = [c for c in self.connections
                if isinstance(c, GuardedH11Protocol) and not c.transport.is_closing()]
        if len(live) <= self.limits.max_connections:
            return
        waiting = [c for c in live if c is not self and c.waiting_since is not None]
        if waiting:
            # Those that never sent a whole request first (an idle or slowloris flood), then the
            # longest-waiting: a keep-alive client between two of its requests goes last.
            min(waiting, key=lambda c: (c.requests > 0, c.waiting_since)).evict()
        elif len(live) > self.limits.max_connections + HEALTH_RESERVE:
            # Every connection has a request in progress, the health reserve too: there is no
            # request here yet to answer.
            self.transport.close()
        else:
            self.app = _flag_over_capacity(self.app)

    def evict(self) -> None:
        """Close this connection, which waits for a request head, to make room for a new one."""
        self._cancel_head_timer()
        self.waiting_since = None
        self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        self.waiting_since = None
        super().connection_lost(exc)

    # --- the header deadline -------------------------------------------------------------------
    def _await_head(self, arm: bool) -> None:
        self.waiting_since = self.loop.time()
        self._head_bytes = 0
        if arm:
            self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.limits.header_timeout_s, self._head_late)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_late(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        if self._head_bytes:
            self.transport.write(error_answer(
                408, f"request head not complete within the header deadline "
                     f"({self.limits.header_timeout_s:g} s); send the whole head at once"))
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self.waiting_since is not None:
            if not self._head_bytes and self._head_timer is None:
                # The first byte after a keep-alive wait: the head's own deadline starts now.
                self._arm_head_timer()
            self._head_bytes += len(data)
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self.waiting_since is not None and self.conn.their_state is not h11.IDLE:
            self.waiting_since = None       # a head arrived: its request is in progress
            self.requests += 1
            self._cancel_head_timer()

    def on_response_complete(self) -> None:
        if not self.transport.is_closing():
            # uvicorn's keep-alive timer covers the wait for the next head's first byte.
            self._await_head(arm=False)
        super().on_response_complete()

    # --- refusals in JSON ----------------------------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        status = self.conn.error_status
        message = (f"request head over {MAX_HEAD_BYTES} bytes" if status == 431 else
                   "malformed HTTP/1.1 request (this port speaks plain HTTP/1.1: no TLS, no "
                   "HTTP/2)")
        self._cancel_head_timer()
        self.transport.write(error_answer(status, message))
        self.transport.close()
