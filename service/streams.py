"""What both APIs do with streams: open one, find the caller's, run a scan through it, close it.
``/v1`` names streams by path, ``/v2`` by Triton's sequence parameters; the rules are these.

Behind several replicas the front routes by stream id: the path's, or the ``OGM-Stream`` header
(:data:`ROUTE_HEADER`) where the path has none (v2 inference). A request whose header names
another stream than the path or the sequence is refused (400), since it was routed by the header
and may have reached a replica that does not hold the stream it addresses.
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import Request

from .codec import Scan
from .errors import classify
from .guard import ApiError, ClientAborted
from .registry import (Stream, StreamLimitReached, StreamNotFound, TimestampRefused,
                       admit_timestamp)
from .runtime import OGMError, PoseJump, SensorSetup
from .scheduler import Outcome, QueueFull, StreamBacklog, StreamClosed
from .schemas import StreamInfo
from .state import ServiceState

# The front's routing key (deploy/nginx/ogm.conf hashes on it where the path has no stream id).
ROUTE_HEADER = "ogm-stream"

# Loop iterations from a close arriving at the socket to the request seeing it: asyncio reads the
# end of stream in one iteration and runs the protocol's connection_lost in the next.
_CLOSE_REPORTED_AFTER = 2


def stream_info(state: ServiceState, s: Stream) -> StreamInfo:
    return StreamInfo(stream_id=s.id, model=s.model, mode=s.mode, frame_id=s.frame_id,
                      frames_seen=s.frames_seen, scans_superseded=s.skipped, scans_stale=s.stale,
                      last_timestamp=s.last_accepted_timestamp(),
                      pending=len(s.pending) + len(s.running), created_at=s.created_wall,
                      idle_s=state.registry.idle_s(s), expires_in_s=state.registry.expires_in_s(s))


def check_route_key(request: Request, stream_id: str, where: str) -> None:
    key = request.headers.get(ROUTE_HEADER)
    if key is not None and key != stream_id:
        raise ApiError(400, f"header OGM-Stream is {key[:64]!r} but {where} names stream "
                            f"{stream_id!r}; the front routes by it, so they must agree",
                       "route_key")


def owned_stream(state: ServiceState, request: Request, owner: str, stream_id: str) -> Stream:
    """The caller's stream named by the path (refreshed as used now), else a 404."""
    check_route_key(request, stream_id, "the path")
    try:
        return state.registry.get(stream_id, owner)
    except StreamNotFound as e:
        raise ApiError(404, str(e), "unknown_stream") from None


async def open_stream(state: ServiceState, owner: str, model: str, mode: str | None,
                      frame_id: str, output_frame: str = "ego",
                      stream_id: str | None = None,
                      sensor: dict[str, Any] | None = None) -> Stream:
    """``mode`` None: the model's native mode (its formulation's); ``sensor`` None: the
    model's own sensor setup."""
    state.require_ready()
    entry = state.model(model)
    registry = state.registry
    try:
        registry.reserve(owner)
    except StreamLimitReached as e:
        raise ApiError(429, str(e), "stream_limit", e.retry_after_s) from None
    try:
        predictor = await state.scheduler.run_blocking(entry.new_predictor, mode, output_frame,
                                                       sensor)
    except Exception as e:
        registry.release(owner)
        answer = classify(e)   # a mode this model was not trained for: 409
        if answer is None:
            raise
        raise ApiError(answer[0], str(e), answer[1]) from None
    except BaseException:
        registry.release(owner)
        raise
    # Another request may have opened the same client id while the predictor loaded.
    if stream_id is not None and registry.find(stream_id, owner) is not None:
        registry.release(owner)
        raise ApiError(409, f"stream {stream_id!r} was opened by a concurrent request",
                       "stream_exists")
    s = registry.add(owner, entry.name, predictor.mode_name, frame_id, predictor, stream_id)
    state.metrics.active_streams.set(len(registry))
    return s


def requested_setup(state: ServiceState, model: str, sensor: dict[str, Any]) -> SensorSetup | None:
    """The setup a request's sensor fields give for ``model``; a malformed or refused one is the
    caller's error (422 / 409), as when a stream is opened with it."""
    try:
        return state.model(model).sensor_setup(sensor)
    except OGMError as e:
        answer = classify(e)
        if answer is None:
            raise
        raise ApiError(answer[0], str(e), answer[1]) from None


def close_stream(state: ServiceState, s: Stream) -> None:
    try:
        state.registry.remove(s)
    except StreamNotFound:
        return
    state.scheduler.cancel(s)
    state.metrics.active_streams.set(len(state.registry))


async def run_scan(state: ServiceState, s: Stream, scan: Scan) -> Outcome:
    """Admit a parsed scan to its stream and wait for its outcome; refusals are ApiErrors and
    leave the stream as it was. An exception the runtime raised that is no client error is
    raised as it is (a bug: 500)."""
    if s.closed:
        raise ApiError(404, f"stream {s.id!r} was deleted", "unknown_stream")
    settings = state.settings
    try:
        # Load first: a scan refused for load must not count towards a clock restart.
        state.scheduler.check(s)
        restart = admit_timestamp(s, scan.timestamp, scan.reset,
                                  s.predictor.config.max_gap_s, settings.rewind_after)
        future = state.scheduler.submit(
            s, scan, settings.max_wait_s if scan.max_wait_s is None else scan.max_wait_s,
            restart=None if not restart else
            "reset requested by the client" if scan.reset else
            f"{settings.rewind_after} scans in a row far behind the stream's clock: "
            "restarted on the new clock")
    except QueueFull as e:
        raise ApiError(503, str(e), "queue_full", e.retry_after_s) from None
    except StreamBacklog as e:
        raise ApiError(429, str(e), "stream_backlog", e.retry_after_s) from None
    except TimestampRefused as e:
        raise ApiError(409, str(e), "non_monotonic") from None
    try:
        return await asyncio.shield(future)
    except StreamClosed as e:
        raise ApiError(410, str(e), "stream_deleted") from None
    except Exception as e:
        answer = classify(e)
        if answer is None:
            raise
        message = f"{type(e).__name__}: {e}"
        if isinstance(e, PoseJump):
            message += (f"; the stream restarts by itself on its first scan more than "
                        f"{s.predictor.config.max_gap_s:g} s (max_gap_s) after its last accepted "
                        f"one ({s.last_accepted_timestamp()!r}), or at once with reset: true")
        raise ApiError(answer[0], message, answer[1]) from None
    finally:
        state.registry.touch(s)


async def keep_if_client_waits(state: ServiceState, request: Request, s: Stream) -> None:
    """Close ``s``, which this request opened, if its client has gone away meanwhile: it never
    learns of the stream, which would otherwise hold a slot of its quota until the idle TTL.

    The loop is let run twice first: a close that reached the socket in the iteration that woke
    this request is read in that iteration and only reported to the request in the next, so a
    check made at once would miss it and answer a client that has already gone."""
    for _ in range(_CLOSE_REPORTED_AFTER):
        await asyncio.sleep(0)
    if await request.is_disconnected():
        close_stream(state, s)
        raise ClientAborted()
