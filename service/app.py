"""The FastAPI application: routes, error bodies, authentication and metrics middleware.

Routes (``/openapi.json`` documents every body and shape):

* KServe Open Inference Protocol v2: ``GET /v2/health/live``, ``GET /v2/health/ready``,
  ``GET /v2``, ``GET /v2/models/{name}``, ``GET /v2/models/{name}/ready``.
* Streams: ``POST /v1/streams``, ``GET /v1/streams``, ``GET|DELETE /v1/streams/{id}``,
  ``POST /v1/streams/{id}/scans`` (see :mod:`ogm_service.codec` for the wire forms).
* ``GET /metrics`` (Prometheus text format).

Every error is ``{"error": "..."}`` with a 4xx/5xx status; 429 and 503 carry ``Retry-After``.
With a token set, every route but ``/v2/health/*`` needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import time
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from ogm_infer import __version__
from ogm_infer.errors import ConfigMismatch

from . import codec
from .catalog import ModelCatalog, UnknownModel, classify
from .metrics import ServiceMetrics
from .registry import Stream, StreamLimitReached, StreamNotFound, StreamRegistry
from .scheduler import InferenceScheduler, Outcome, QueueFull, StreamBacklog, StreamClosed
from .schemas import (BinaryScanHeader, CreateStream, ErrorBody, JsonScan, ModelMetadataBody,
                      PushResponse, RosPushResponse, StreamInfo)
from .settings import ServiceSettings

HEALTH_PREFIX = "/v2/health/"


class ApiError(Exception):
    """An answer other than 2xx: status, message, a metrics reason, and Retry-After if any."""

    def __init__(self, status: int, message: str, reason: str, retry_after: int | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.reason = reason
        self.headers = dict(headers or {})
        if retry_after is not None:
            self.headers["Retry-After"] = str(retry_after)


def create_app(settings: ServiceSettings, catalog: ModelCatalog | None = None) -> FastAPI:
    """The service. ``catalog`` defaults to loading ``settings.models`` at startup."""
    metrics = ServiceMetrics()
    catalog = catalog or ModelCatalog(settings)

    def on_expire(s: Stream) -> None:
        metrics.expired.inc()
        metrics.active_streams.set(len(registry))

    registry = StreamRegistry(settings.max_streams, settings.stream_ttl_s, on_expire=on_expire)
    scheduler = InferenceScheduler(settings.workers, settings.max_queue,
                                   settings.max_pending_per_stream, catalog.execute, metrics)
    ready = asyncio.Event()

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        # Loading the models is blocking (onnxruntime sessions, checksums): off the loop.
        await scheduler.run_blocking(catalog.load)
        ready.set()
        sweeper = asyncio.create_task(_sweep(registry, min(settings.stream_ttl_s / 2, 5.0)))
        try:
            yield
        finally:
            sweeper.cancel()
            scheduler.shutdown()

    app = FastAPI(title="ogm-serve", version=__version__, lifespan=lifespan,
                  description="Multi-step occupancy grid prediction: lidar scans and poses in, "
                              "predicted grids out. Grid and pose conventions: "
                              "ogm_infer.geometry.",
                  responses={k: {"model": ErrorBody} for k in (400, 401, 404, 409, 413, 415,
                                                               422, 429, 503)})

    # --- errors -------------------------------------------------------------------------------
    def error_response(exc: ApiError) -> JSONResponse:
        metrics.rejected.labels(exc.reason).inc()
        return JSONResponse({"error": exc.message}, status_code=exc.status, headers=exc.headers)

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = ["{}: {}".format(".".join(str(p) for p in e.get("loc", ())), e.get("msg"))
                 for e in exc.errors()]
        return error_response(ApiError(422, "invalid request: " + "; ".join(parts), "validation"))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(ApiError(exc.status_code, str(exc.detail), f"http_{exc.status_code}",
                                       headers=getattr(exc, "headers", None)))

    # --- health and model metadata (KServe v2) ------------------------------------------------
    @app.get("/v2/health/live", tags=["health"])
    async def live() -> dict[str, bool]:
        return {"live": True}

    @app.get("/v2/health/ready", tags=["health"],
             responses={503: {"model": ErrorBody, "description": "models still loading"}})
    async def health_ready() -> Any:
        if not ready.is_set():
            return JSONResponse({"ready": False}, status_code=503)
        return {"ready": True}

    @app.get("/v2", tags=["models"])
    async def server_metadata() -> dict[str, Any]:
        return {"name": "ogm-serve", "version": __version__,
                "extensions": ["binary_tensor_data", "streams"], "models": catalog.names()}

    @app.get("/v2/models/{name}", tags=["models"], response_model=ModelMetadataBody)
    async def model_metadata(name: str) -> dict[str, Any]:
        return _model(name).kserve_metadata()

    @app.get("/v2/models/{name}/ready", tags=["models"])
    async def model_ready(name: str) -> dict[str, Any]:
        _model(name)
        return {"name": name, "ready": ready.is_set()}

    def _model(name: str):
        try:
            return catalog.get(name)
        except UnknownModel as e:
            raise ApiError(404, str(e), "unknown_model") from None

    # --- streams ------------------------------------------------------------------------------
    def info(s: Stream) -> dict[str, Any]:
        return {"stream_id": s.id, "model": s.model, "mode": s.mode, "frame_id": s.frame_id,
                "frames_seen": s.frames_seen, "scans_superseded": s.skipped,
                "last_timestamp": s.last_accepted_timestamp(),
                "pending": len(s.pending) + len(s.running), "created_at": s.created_wall,
                "idle_s": registry.idle_s(s), "expires_in_s": registry.expires_in_s(s)}

    def stream(stream_id: str) -> Stream:
        try:
            return registry.get(stream_id)
        except StreamNotFound as e:
            raise ApiError(404, str(e), "unknown_stream") from None

    @app.post("/v1/streams", tags=["streams"], status_code=201, response_model=StreamInfo)
    async def create_stream(body: CreateStream | None = None) -> JSONResponse:
        body = body or CreateStream()
        _require_ready(ready)
        entry = _model(body.model or catalog.default_name)
        mode = body.mode or settings.default_mode
        try:
            registry.reserve()
        except StreamLimitReached as e:
            raise ApiError(429, str(e), "stream_limit", settings.retry_after_s) from None
        try:
            predictor = await scheduler.run_blocking(entry.new_predictor, mode, body.output_frame)
        except ConfigMismatch as e:   # a mode this model was not trained for
            registry.release()
            raise ApiError(409, str(e), "mode_mismatch") from None
        except BaseException:
            registry.release()
            raise
        s = registry.add(entry.name, predictor.mode_name, body.frame_id or settings.frame_id,
                         predictor)
        metrics.active_streams.set(len(registry))
        return JSONResponse(info(s), status_code=201,
                            headers={"Location": f"/v1/streams/{s.id}"})

    @app.get("/v1/streams", tags=["streams"], response_model=list[StreamInfo])
    async def list_streams() -> list[dict[str, Any]]:
        registry.expire()
        return [info(s) for s in registry.streams()]

    @app.get("/v1/streams/{stream_id}", tags=["streams"], response_model=StreamInfo)
    async def stream_status(stream_id: str) -> dict[str, Any]:
        return info(stream(stream_id))

    @app.delete("/v1/streams/{stream_id}", tags=["streams"], response_model=StreamInfo)
    async def delete_stream(stream_id: str) -> dict[str, Any]:
        s = stream(stream_id)
        registry.remove(s.id)
        scheduler.cancel(s)
        metrics.active_streams.set(len(registry))
        return info(s)

    push_doc = {
        "requestBody": {"required": True, "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/JsonScan"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary", "description":
                "JSON header (BinaryScanHeader) of Inference-Header-Content-Length bytes, then "
                "num_points x 4 little-endian float32 [x, y, z, reflectance] (KITTI .bin)"}}}},
        "parameters": [{"name": codec.HEADER_LENGTH, "in": "header", "required": False,
                        "schema": {"type": "integer"},
                        "description": "Length of the JSON header of a binary push"}],
        "responses": {"200": {"description": "The scan was observed (Accept picks the form)",
                              "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/PushResponse"}},
            codec.ROS_JSON: {"schema": {"$ref": "#/components/schemas/RosPushResponse"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary", "description":
                "JSON header (PushResponse without probs/no_evidence, plus KServe-style "
                "'outputs': probs FP32 [tau_p,H,W], no_evidence BOOL [H,W], timestamps FP64 "
                "[tau_p], compensation FP32 [tau_p,H,W] for Diff models) of "
                "Inference-Header-Content-Length bytes, then those tensors, raw little-endian"}}}}},
    }

    @app.post("/v1/streams/{stream_id}/scans", tags=["streams"], openapi_extra=push_doc,
              responses={406: {"model": ErrorBody, "description": "no acceptable response type"},
                         410: {"model": ErrorBody, "description": "stream deleted meanwhile"}})
    async def push_scan(stream_id: str, request: Request) -> Response:
        media = codec.negotiate(request.headers.get("accept"))
        if media is None:
            raise ApiError(406, f"cannot answer in {request.headers.get('accept')!r}; accept one "
                                f"of {list(codec.RESPONSE_TYPES)}", "not_acceptable")
        s = stream(stream_id)
        body = await _read_capped(request, settings.max_body_bytes)
        try:
            # Off the loop: a large JSON body takes a while to parse.
            scan = await run_in_threadpool(codec.parse_scan, body, request.headers.get("content-type"),
                                           request.headers.get(codec.HEADER_LENGTH),
                                           settings.max_points)
        except codec.BodyError as e:
            raise ApiError(e.status, str(e), "bad_body") from None
        if s.closed:
            raise ApiError(404, f"stream {stream_id!r} was deleted", "unknown_stream")
        last = s.last_accepted_timestamp()
        if last is not None and not scan.timestamp > last:
            raise ApiError(409, f"timestamp {scan.timestamp!r} is not after the stream's last "
                                f"accepted timestamp {last!r}", "non_monotonic")
        try:
            future = scheduler.submit(s, scan)
        except QueueFull as e:
            raise ApiError(503, str(e), "queue_full", settings.retry_after_s) from None
        except StreamBacklog as e:
            raise ApiError(429, str(e), "stream_backlog", settings.retry_after_s) from None
        try:
            outcome: Outcome = await asyncio.shield(future)
        except StreamClosed as e:
            raise ApiError(410, str(e), "stream_deleted") from None
        except Exception as e:  # the runtime's typed errors for this scan
            status, reason = classify(e)
            raise ApiError(status, f"{type(e).__name__}: {e}", reason) from None
        finally:
            registry.touch(s)
        return await run_in_threadpool(_encode, s, scan, outcome, media)

    @app.get("/metrics", tags=["metrics"])
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=metrics.content_type)

    def openapi() -> dict[str, Any]:
        # The push route reads its body itself, so FastAPI cannot see the models that document
        # it: add them (and the models they refer to) to the components.
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description,
                              routes=app.routes)
            components = doc.setdefault("components", {}).setdefault("schemas", {})
            for model in (JsonScan, BinaryScanHeader, PushResponse, RosPushResponse):
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(schema.pop("$defs", {}))
                components[model.__name__] = schema
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(_Gate, settings=settings, metrics=metrics)
    return app


def _require_ready(ready: asyncio.Event) -> None:
    if not ready.is_set():
        raise ApiError(503, "models are still loading", "not_ready", 1)


async def _sweep(registry: StreamRegistry, period_s: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        registry.expire()


async def _read_capped(request: Request, limit: int) -> bytes:
    """The body, refused with 413 as soon as it is known to exceed ``limit``: from Content-Length
    before reading anything, else while streaming it."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise ApiError(400, f"bad Content-Length {declared!r}", "bad_body") from None
        if n > limit:
            raise ApiError(413, f"body of {n} bytes is over the limit of {limit} bytes", "too_large")
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            raise ApiError(413, f"body is over the limit of {limit} bytes", "too_large")
    return bytes(buf)


def _encode(s: Stream, scan: codec.Scan, out: Outcome, media: str) -> Response:
    res = out.result
    doc: dict[str, Any] = {
        "stream_id": s.id, "status": out.status, "scan_timestamp": scan.timestamp,
        "frames_seen": out.frames_seen, "reset": res.reset, "reset_reason": res.reason,
        "mode": s.mode, "steps": res.steps, "background_steps": res.background_steps,
        "timing": {"queue_s": out.queue_s, "inference_s": out.inference_s},
    }
    fc = None if out.superseded else res.forecast
    if media == codec.BINARY:
        tensors = []
        if fc is not None:
            doc["forecast"] = codec.forecast_header(fc, s.frame_id)
            tensors = codec.forecast_tensors(fc)
        else:
            doc["forecast"] = None
        body, n = codec.encode_binary(doc, tensors)
        return Response(body, media_type=codec.BINARY, headers={codec.HEADER_LENGTH: str(n)})
    if fc is None:
        doc["forecast"] = None
    elif media == codec.ROS_JSON:
        doc["forecast"] = codec.forecast_ros(fc, s.frame_id)
    else:
        doc["forecast"] = codec.forecast_json(fc, s.frame_id)
    return Response(json.dumps(doc, allow_nan=False).encode(), media_type=media)


class _Gate:
    """Pure ASGI middleware: bearer-token check, then request latency by route template."""

    def __init__(self, app: Any, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
        self.app = app
        self.token = None if settings.token is None else settings.token.encode()
        self.metrics = metrics

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            if self.token is not None and not scope["path"].startswith(HEALTH_PREFIX) \
                    and not self._authorised(scope):
                self.metrics.rejected.labels("unauthorized").inc()
                await JSONResponse({"error": "missing or wrong bearer token"}, status_code=401,
                                   headers={"WWW-Authenticate": "Bearer"})(scope, receive, send_wrapper)
                return
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.request_latency.labels(scope["method"], template, str(status["code"])) \
                .observe(time.perf_counter() - start)

    def _authorised(self, scope: dict) -> bool:
        for key, value in scope.get("headers", ()):
            if key == b"authorization":
                scheme, _, cred = value.partition(b" ")
                return scheme.lower() == b"bearer" and hmac.compare_digest(cred.strip(), self.token)
        return False
