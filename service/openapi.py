"""``/openapi.json`` from the wire shapes: each route names its request and answer types with the
helpers below (``openapi_extra``, ``responses``), and :func:`build_openapi` puts those types'
JSON schemas, as msgspec generates them from the same Structs the decoders use, into the
document's components.

The routes read and write their bodies themselves (msgspec, not pydantic), so FastAPI sees no
body types. Every error status is documented as :class:`~ogm_service.schemas.ErrorBody` (FastAPI's
own 422 included: :mod:`ogm_service.errors` answers it in that shape).
"""

from __future__ import annotations

from typing import Any

import msgspec
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from . import schemas
from .codec import BINARY, HEADER_LENGTH, JSON

REF_TEMPLATE = "#/components/schemas/{name}"
# The types the document describes; the types they contain come with them.
DOCUMENTED = (schemas.CreateStream, schemas.JsonScan, schemas.BinaryScanHeader,
              schemas.InferRequestBody, schemas.StreamInfo, schemas.PushResponse,
              schemas.RosPushResponse, schemas.BinaryPushHeader, schemas.InferResponseBody,
              schemas.ModelMetadataBody, schemas.ServerMetadata, schemas.Liveness,
              schemas.Readiness, schemas.ModelReadiness, schemas.ErrorBody)
ERROR_STATUSES = (400, 401, 404, 408, 409, 413, 415, 422, 429, 500, 503)


def ref(t: type) -> dict[str, str]:
    return {"$ref": REF_TEMPLATE.format(name=t.__name__)}


def json_content(t: Any) -> dict[str, Any]:
    """A media type entry of JSON of ``t`` (a wire shape, or ``list[shape]``)."""
    if getattr(t, "__origin__", None) is list:
        return {JSON: {"schema": {"type": "array", "items": ref(t.__args__[0])}}}
    return {JSON: {"schema": ref(t)}}


def binary_content(header: type, description: str) -> dict[str, Any]:
    """A binary body: a JSON ``header`` of Inference-Header-Content-Length bytes, then raw
    tensors; ``x-json-header`` points to the header's schema."""
    return {BINARY: {"schema": {"type": "string", "format": "binary",
                                "description": description},
                     "x-json-header": ref(header)}}


def answer(description: str, content: dict[str, Any]) -> dict[str, Any]:
    return {"description": description, "content": content}


def errors(*statuses: int, description: str | None = None) -> dict[int, dict[str, Any]]:
    """``responses`` entries of the error body for these statuses (described by the status's
    name unless ``description`` is given)."""
    entry = {"content": json_content(schemas.ErrorBody)}
    if description is not None:
        entry["description"] = description
    return {s: dict(entry) for s in statuses}


HEADER_LENGTH_PARAMETER = {"name": HEADER_LENGTH, "in": "header", "required": False,
                           "schema": {"type": "integer"},
                           "description": "Length of the JSON header of a binary body"}


def build_openapi(app: FastAPI) -> dict[str, Any]:
    doc = get_openapi(title=app.title, version=app.version, description=app.description,
                      routes=app.routes)
    components = doc.setdefault("components", {}).setdefault("schemas", {})
    _, types = msgspec.json.schema_components(DOCUMENTED, ref_template=REF_TEMPLATE)
    components.update(types)
    return doc
