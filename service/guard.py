"""What stands between a hostile client and the routes: authentication, the request head's own
checks, the cross-site policy, body limits and the body deadline, a JSON answer for anything
unexpected, and quiet logs when descriptors run out.

:class:`Gate` is pure ASGI middleware (no buffering of the body). Per request it

* refuses, from the head alone and each with a JSON :class:`ApiError`: a request on a connection
  admitted over the connection cap that is not for ``/v2/health/*`` (503, see
  :mod:`ogm_service.connections`); an HTTP version other than 1.0 and 1.1 (400: an HTTP/2
  preface on this plain port); a request line over :data:`MAX_REQUEST_LINE_BYTES` (414) or a
  head over :data:`MAX_HEAD_BYTES` (431); a path holding a control character (``%00``: 400) or
  an encoded slash (``%2F``: 404, it names no route); a header that may appear once sent twice
  (400: which ``Authorization`` would count?); a cross-site request (403/415,
  :mod:`ogm_service.crosssite`);
* authenticates the bearer token (every route but ``/v2/health/*``) and puts the principal's
  name in ``scope["ogm.principal"]``;
* refuses a body over the route's limit from ``Content-Length`` before reading any of it, and
  while reading a chunked one (413), and a body that has not fully arrived within
  ``body_timeout_s`` of the headers (408); both close the connection, since the rest of such a
  body would otherwise keep it busy. A route that answers before reading its body (a 404, a
  401) has the rest read and dropped within the same limit and deadline before the answer goes
  out, so that no unread data resets the connection under the answer;
* counts a client that went away mid-body as an abort (status label 499, nginx's name for it),
  not as a server error;
* answers any exception the routes did not turn into an answer with a JSON 500 and
  ``Connection: close``, so the client learns the connection is gone instead of meeting
  ECONNRESET on its next request.

The header-read deadline, idle connections and the connection cap cannot be handled here: an
ASGI app only runs after the headers are parsed. :mod:`ogm_service.connections` does that in the
server, and nginx in front (``deploy/nginx``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import resource
import time
from typing import Any

import msgspec

from .auth import Authenticator
from .crosssite import CrossSitePolicy
from .metrics import ServiceMetrics
from .schemas import ErrorBody
from .settings import ServiceSettings

log = logging.getLogger("ogm_service")

HEALTH_PREFIX = "/v2/health/"
PUSH_ROUTE = re.compile(r"/v1/streams/[^/]+/scans|/v2/models/[^/]+(/versions/[^/]+)?/infer")
PRINCIPAL_KEY = "ogm.principal"
# Set by ogm_service.connections on a request of a connection admitted past the cap.
OVER_CAPACITY_KEY = "ogm.over_capacity"
CLOSE = (b"connection", b"close")
# A request's line (path and query) and its whole head at most, as the nginx front's buffers
# (8 KiB per line; 16 KiB in all here, the incomplete-head limit the server gives h11).
MAX_REQUEST_LINE_BYTES = 8 * 1024
MAX_HEAD_BYTES = 16 * 1024
# Headers a request may carry once: two would leave which one counts to each reader.
SINGLE_HEADERS = (b"authorization", b"content-type", b"content-length", b"origin",
                  b"sec-fetch-site", b"ogm-stream", b"inference-header-content-length")
HTTP_VERSIONS = ("1.0", "1.1")
KNOWN_METHODS = frozenset(("GET", "HEAD", "POST", "PUT", "DELETE", "OPTIONS", "PATCH"))


class ApiError(Exception):
    """An answer other than 2xx: status, message, a metrics reason; ``retry_after_s`` becomes
    ``Retry-After`` (whole seconds, rounded up) and a ``retry_after_s`` field of the body;
    ``close`` ends the connection after the answer."""

    def __init__(self, status: int, message: str, reason: str, retry_after_s: float | None = None,
                 headers: dict[str, str] | None = None, close: bool = False) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.reason = reason
        self.retry_after_s = retry_after_s
        self.headers = dict(headers or {})
        if retry_after_s is not None:
            self.headers["Retry-After"] = str(max(1, math.ceil(retry_after_s)))
        if close:
            self.headers["Connection"] = "close"

    def body(self) -> dict[str, Any]:
        return msgspec.to_builtins(ErrorBody(
            self.message, None if self.retry_after_s is None else round(self.retry_after_s, 3)))


class ClientAborted(Exception):
    """The client closed the connection before its request body was complete."""


class _Body:
    """``receive`` with the route's body limit and the body deadline."""

    def __init__(self, receive: Any, limit: int, deadline: float) -> None:
        self._receive = receive
        self.limit = limit
        self.deadline = deadline
        self.received = 0
        self.complete = False

    async def receive(self) -> dict:
        if self.complete:  # after the body: waiting for a disconnect has no deadline
            return await self._receive()
        remaining = self.deadline - asyncio.get_running_loop().time()
        try:
            message = await asyncio.wait_for(self._receive(), max(remaining, 0.0))
        except asyncio.TimeoutError:
            raise ApiError(408, f"request body not complete within the body deadline "
                                f"({self.received} bytes arrived); send the whole body at once",
                           "body_timeout", close=True) from None
        if message["type"] == "http.disconnect":
            raise ClientAborted()
        self.received += len(message.get("body", b""))
        if self.received > self.limit:
            raise ApiError(413, f"body is over this route's limit of {self.limit} bytes",
                           "too_large", close=True)
        if not message.get("more_body", False):
            self.complete = True
        return message

    async def drain(self) -> bool:
        """Read and drop the rest of the body, within the limit and the deadline; whether all
        of it came (else the connection must close)."""
        try:
            while not self.complete:
                await self.receive()
        except (ApiError, ClientAborted):
            return False
        return True


class Gate:
    def __init__(self, app: Any, settings: ServiceSettings, metrics: ServiceMetrics,
                 auth: Authenticator) -> None:
        self.app = app
        self.settings = settings
        self.metrics = metrics
        self.auth = auth
        self.cross_site = CrossSitePolicy(settings.allowed_origins)

    def body_limit(self, scope: dict) -> int:
        if scope["method"] == "POST" and PUSH_ROUTE.fullmatch(scope["path"]):
            return self.settings.max_body_bytes
        return self.settings.max_request_body_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        loop = asyncio.get_running_loop()
        state = {"code": "500", "started": False}
        raw_headers = scope.get("headers", ())
        headers = dict(raw_headers)
        has_body = b"transfer-encoding" in headers or headers.get(b"content-length", b"0") != b"0"
        body = _Body(receive, self.body_limit(scope), loop.time() + self.settings.body_timeout_s)
        cors = self.cross_site.answer_headers(headers.get(b"origin"))

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                state["code"], state["started"] = str(message["status"]), True
                extra = list(cors)
                if has_body and not body.complete and CLOSE not in message.get("headers", []) \
                        and not await body.drain():
                    # The route answered without reading the whole body (a refusal). The rest
                    # is read and dropped first, within the route's limit and the body
                    # deadline: closing with unread data would reset the connection and could
                    # destroy the answer (through nginx, which passes bodies on as they come, a
                    # 404 or 401 would become a 502). A body past either is not waited for.
                    extra.append(CLOSE)
                if extra:
                    message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        try:
            early = self._refuse_early(scope, raw_headers, headers, body.limit)
            if early is None and self.cross_site.is_preflight(scope["method"], headers):
                state["code"] = "204"
                await send({"type": "http.response.start", "status": 204,
                            "headers": self.cross_site.preflight_headers(headers[b"origin"])})
                await send({"type": "http.response.body", "body": b""})
                return
            if early is not None:
                await self._answer(early, send_wrapper)
                return
            await self.app(scope, body.receive, send_wrapper)
        except ClientAborted:
            state["code"] = "499"
            self.metrics.aborted.inc()
        except ApiError as e:  # raised outside a route (the body guard of an unrouted request)
            if not state["started"]:
                await self._answer(e, send_wrapper)
        except Exception:
            log.exception("unhandled error in %s %s", scope["method"], scope["path"])
            if not state["started"]:
                await self._answer(ApiError(500, "internal error: a fault of the service, "
                                                 "not of the request (logged)", "internal",
                                            close=True), send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            # A client may send any token as its method: label unknown ones as one, or each
            # would add a histogram to the service's metrics for good.
            method = scope["method"] if scope["method"] in KNOWN_METHODS else "other"
            self.metrics.request_latency.labels(method, template, state["code"]) \
                .observe(time.perf_counter() - start)

    def _refuse_early(self, scope: dict, raw_headers: Any, headers: dict,
                      limit: int) -> ApiError | None:
        """Refusals decided on the request head alone (see the module docstring)."""
        path = scope["path"]
        health = path.startswith(HEALTH_PREFIX)
        if scope.get(OVER_CAPACITY_KEY) and not health:
            return ApiError(503, "too many connections: the server holds its connection limit "
                                 "(--max-connections) with requests in progress, and this "
                                 "connection is answered for /v2/health/* only; retry",
                            "over_capacity", 1, close=True)
        if scope.get("http_version") not in HTTP_VERSIONS:
            return ApiError(400, f"HTTP/{scope.get('http_version')} is not spoken on this port: "
                                 "plain HTTP/1.1 only", "bad_request", close=True)
        raw_path = scope.get("raw_path") or path.encode()
        line = len(raw_path) + len(scope.get("query_string", b""))
        if line > MAX_REQUEST_LINE_BYTES:
            return ApiError(414, f"request line of {line} bytes is over the limit of "
                                 f"{MAX_REQUEST_LINE_BYTES}", "uri_too_long", close=True)
        head = line + sum(len(k) + len(v) + 4 for k, v in raw_headers)
        if head > MAX_HEAD_BYTES:
            return ApiError(431, f"request head of {head} bytes is over the limit of "
                                 f"{MAX_HEAD_BYTES}", "head_too_large", close=True)
        if any(ord(c) < 0x20 or 0x7f <= ord(c) <= 0x9f for c in path):
            return ApiError(400, "the path holds a control character (%00 or another)",
                            "bad_request")
        if b"%2f" in raw_path.lower():
            return ApiError(404, "no route: an encoded slash (%2F) in a path names none",
                            "http_404")
        seen: set[bytes] = set()
        for name, _ in raw_headers:
            if name in SINGLE_HEADERS:
                if name in seen:
                    return ApiError(400, f"header {name.decode()!r} sent more than once",
                                    "duplicate_header")
                seen.add(name)
        refused = self.cross_site.refusal(scope["method"], headers)
        if refused is not None:
            return ApiError(*refused)
        if not health and not self.cross_site.is_preflight(scope["method"], headers):
            principal = self.auth.principal(headers.get(b"authorization"))
            if principal is None:
                return ApiError(401, "missing or wrong bearer token", "unauthorized",
                                headers={"WWW-Authenticate": "Bearer"})
            scope[PRINCIPAL_KEY] = principal
        declared = headers.get(b"content-length")
        if declared is not None:
            if not declared.isdigit() or len(declared) > 18:
                return ApiError(400, f"bad Content-Length {declared[:40]!r}", "bad_body", close=True)
            if int(declared) > limit:
                return ApiError(413, f"body of {int(declared)} bytes is over this route's limit "
                                     f"of {limit} bytes", "too_large", close=True)
        return None

    async def _answer(self, e: ApiError, send: Any) -> None:
        from fastapi.responses import JSONResponse

        self.metrics.rejected.labels(e.reason).inc()
        await JSONResponse(e.body(), status_code=e.status, headers=e.headers)(
            {"type": "http"}, _no_receive, send)


async def read_body(request: Any) -> bytes:
    """The whole body of a ``starlette`` request; :class:`Gate` enforces the limit and the
    deadline."""
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
    return bytes(buf)


async def _no_receive() -> dict:
    return {"type": "http.disconnect"}


class QuietLoopErrors:
    """An asyncio exception handler that logs each kind of loop error once per ``period_s`` in one
    line, with the count of those it held back. When descriptors run out, asyncio's accept loop
    reports every failed accept with a traceback (tens of thousands a second)."""

    def __init__(self, period_s: float = 10.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict) -> None:
        kind = context.get("message", "loop error")
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) < self.period_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        self._last[kind] = now
        exc = context.get("exception")
        log.error("asyncio: %s%s%s", kind, f": {exc!r}" if exc is not None else "",
                  f" ({held} more held back in the last {self.period_s:g} s)" if held else "")


# Descriptors the process needs besides client connections: model files, logs, the listening
# socket, thread pools' pipes, and headroom.
FD_RESERVE = 64


def raise_fd_limit(max_connections: int, reserve: int = 0) -> int:
    """Raise the soft descriptor limit to the hard one and return how many connections fit in
    it besides ``reserve`` more (``max_connections`` or fewer, with a warning)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or hard > soft:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    fit = max(1, soft - FD_RESERVE - reserve)
    if fit < max_connections:
        log.warning("the descriptor limit is %d: max_connections lowered from %d to %d",
                    soft, max_connections, fit)
        return fit
    return max_connections
