"""Health and metadata: KServe v2 liveness, readiness and model metadata, and the Prometheus
metrics. Readiness is 503 until the models are loaded."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse, Response

from .answers import StructResponse
from .openapi import answer, json_content
from .runtime import __version__
from .schemas import Liveness, ModelMetadataBody, ModelReadiness, Readiness, ServerMetadata
from .state import ServiceState, State

router = APIRouter()


def _answers(t: type, when_loading: bool = False) -> dict:
    """``responses`` of a route answering ``t``, also with 503 while loading."""
    out = {200: answer(t.__name__, json_content(t))}
    if when_loading:
        out[503] = answer("models still loading", json_content(t))
    return out


# HEAD too: some load balancers' probes use it.
@router.get("/v2/health/live", tags=["health"], responses=_answers(Liveness))
@router.head("/v2/health/live", tags=["health"], responses=_answers(Liveness))
async def live() -> StructResponse:
    return StructResponse(Liveness(live=True))


@router.get("/v2/health/ready", tags=["health"], responses=_answers(Readiness, when_loading=True))
@router.head("/v2/health/ready", tags=["health"], responses=_answers(Readiness, when_loading=True))
async def health_ready(state: State) -> StructResponse:
    ready = state.ready.is_set()
    backends = state.catalog.backend_choices() if ready else None
    return StructResponse(Readiness(ready=ready, backends=backends),
                          status_code=200 if ready else 503)


@router.get("/v2", tags=["models"], responses=_answers(ServerMetadata))
async def server_metadata(state: State) -> StructResponse:
    return StructResponse(ServerMetadata(
        name="ogm-serve", version=__version__,
        extensions=["binary_tensor_data", "sequence", "streams"], models=state.catalog.names()))


@router.get("/v2/models/{name}", tags=["models"], responses=_answers(ModelMetadataBody))
async def model_metadata(name: str, state: State) -> StructResponse:
    return StructResponse(state.model(name).kserve_metadata())


@router.get("/v2/models/{name}/versions/{version}", tags=["models"],
            responses=_answers(ModelMetadataBody))
async def model_version_metadata(name: str, version: str, state: State) -> StructResponse:
    return StructResponse(state.model(name, version).kserve_metadata())


# 200 means ready and anything else not (tritonclient's is_model_ready reads the status).
def _model_ready(state: ServiceState, name: str, version: str | None) -> StructResponse:
    entry = state.model(name, version)
    ready = state.ready.is_set()
    choice = entry.prototype.model.backend_choice.to_dict() if ready else None
    return StructResponse(ModelReadiness(name=name, ready=ready, backend_choice=choice),
                          status_code=200 if ready else 503)


@router.get("/v2/models/{name}/ready", tags=["models"],
            responses=_answers(ModelReadiness, when_loading=True))
async def model_ready(name: str, state: State) -> StructResponse:
    return _model_ready(state, name, None)


@router.get("/v2/models/{name}/versions/{version}/ready", tags=["models"],
            responses=_answers(ModelReadiness, when_loading=True))
async def model_version_ready(name: str, version: str, state: State) -> StructResponse:
    return _model_ready(state, name, version)


@router.get("/metrics", tags=["metrics"], response_class=PlainTextResponse,
            responses={200: {"description": "Prometheus text format"}})
async def prometheus(state: State) -> Response:
    return Response(state.metrics.render(), media_type=state.metrics.content_type)
