"""How errors become answers: every error is an :class:`~ogm_service.schemas.ErrorBody` with a
4xx or 5xx status.

Client errors are the typed ones: :class:`~ogm_service.guard.ApiError` raised by the routes, body
errors of the decoders, FastAPI's own validation and HTTP errors, and the runtime's input errors
(:func:`classify`). Anything else is a bug of ours: it reaches
:class:`~ogm_service.guard.Gate`, which logs its traceback and answers 500.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .codec import BodyError
from .guard import ApiError
from .metrics import ServiceMetrics
from .runtime import (ConfigMismatch, InputError, NonMonotonicTimestamp, PoseJump,
                      SetupOutsideLimits, StreamError)


def classify(exc: BaseException) -> tuple[int, str] | None:
    """HTTP status and metrics reason of a runtime error that is the caller's fault (the stream
    is unchanged); None for any other exception, which is a bug."""
    if isinstance(exc, (NonMonotonicTimestamp, PoseJump)):
        return 409, type(exc).__name__
    if isinstance(exc, SetupOutsideLimits):
        return 409, "sensor_outside_limits"
    if isinstance(exc, ConfigMismatch):
        return 409, "mode_mismatch"
    if isinstance(exc, (StreamError, InputError)):
        return 422, type(exc).__name__
    return None


def install_error_answers(app: FastAPI, metrics: ServiceMetrics) -> None:
    def answer(exc: ApiError) -> JSONResponse:
        metrics.rejected.labels(exc.reason).inc()
        return JSONResponse(exc.body(), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return answer(exc)

    @app.exception_handler(BodyError)
    async def _body_error(_: Request, exc: BodyError) -> JSONResponse:
        return answer(ApiError(exc.status, str(exc), "bad_body"))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = ["{}: {}".format(".".join(str(p) for p in e.get("loc", ())), e.get("msg"))
                 for e in exc.errors()]
        return answer(ApiError(422, "invalid request: " + "; ".join(parts), "validation"))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return answer(ApiError(exc.status_code, str(exc.detail), f"http_{exc.status_code}",
                               headers=getattr(exc, "headers", None)))
