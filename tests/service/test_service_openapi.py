"""The served ``/openapi.json`` describes every body route's request, and what it describes is
what the route's decoder accepts: each required field is refused when missing, unknown fields
are refused where the schema closes the object, every enum value passes the decoder and others
do not. Also: a stream asking for the removed ``incremental`` mode is told the modes there are."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ogm_infer.geometry import Pose2D
from ogm_service import MODES, codec
from ogm_service.cli import settings_from
from ogm_service.settings import SettingsError
from serving import in_process_client
from tiny_export import tiny_export

BODY_ROUTES = {("post", "/v1/streams"), ("put", "/v1/streams/{stream_id}"),
               ("post", "/v1/streams/{stream_id}/scans"), ("post", "/v2/models/{name}/infer"),
               ("post", "/v2/models/{name}/versions/{version}/infer")}
POINTS = np.random.default_rng(0).uniform(-20, 20, size=(200, 4)).astype(np.float32)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with in_process_client(tiny_export(tmp_path_factory), max_streams=64,
                           max_streams_per_principal=64, max_wait_s=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def doc(client) -> dict:
    return client.get("/openapi.json").json()


def component(doc: dict, schema: dict) -> dict:
    prefix = "#/components/schemas/"
    assert schema["$ref"].startswith(prefix), schema
    return doc["components"]["schemas"][schema["$ref"][len(prefix):]]


def enums(prop: dict) -> list:
    """The enum values a property's schema allows (its own or within anyOf)."""
    return [v for p in (prop, *prop.get("anyOf", ())) for v in p.get("enum", ())]


def check_decoder_matches(schema: dict, sample: dict, send, refused: int = 422) -> None:
    """``send(body)`` posts ``body`` (a dict) and returns the answer; ``sample`` is a body the
    route accepts."""
    props, required = schema["properties"], schema.get("required", [])
    assert set(sample) <= set(props), (sorted(sample), sorted(props))
    assert set(required) <= set(sample)
    for field in required:
        r = send({k: v for k, v in sample.items() if k != field})
        assert r.status_code == refused and field in r.json()["error"], (field, r.text)
    if schema.get("additionalProperties") is False:
        r = send({**sample, "not_a_field": 1})
        assert r.status_code == refused and "not_a_field" in r.json()["error"], r.text
    for field, prop in props.items():
        for value in enums(prop):
            r = send({**sample, field: value})
            assert r.status_code != refused, (field, value, r.text)
        if enums(prop):
            r = send({**sample, field: "not-a-choice"})
            assert r.status_code == refused and field in r.json()["error"], (field, r.text)


def test_every_body_route_documents_its_request(doc):
    with_body = {(method, path) for path, ops in doc["paths"].items()
                 for method, op in ops.items() if "requestBody" in op}
    assert with_body == BODY_ROUTES
    for method, path in BODY_ROUTES:
        content = doc["paths"][path][method]["requestBody"]["content"]
        assert component(doc, content[codec.JSON]["schema"])["type"] == "object"
        if codec.BINARY in content:
            assert component(doc, content[codec.BINARY]["x-json-header"])["type"] == "object"
    schemas = doc["components"]["schemas"]
    for name in ("PushResponse", "RosPushResponse", "JsonScan", "StreamInfo", "QuantisedProbs",
                 "InferRequestBody", "InferResponseBody", "ErrorBody", "Pose"):
        assert name in schemas, name
    # The error shape of FastAPI's pydantic validation is not ours.
    assert "HTTPValidationError" not in schemas


def test_the_stream_creation_schema_is_what_the_decoder_accepts(client, doc):
    for method, path in (("post", "/v1/streams"), ("put", "/v1/streams/{stream_id}")):
        schema = component(doc, doc["paths"][path][method]["requestBody"]["content"][codec.JSON]
                           ["schema"])
        assert enums(schema["properties"]["mode"]) == list(MODES)
        ids = iter(range(1000))

        def send(body: dict):
            url = "/v1/streams" if method == "post" else f"/v1/streams/car-{next(ids)}"
            return client.request(method.upper(), url, json=body)

        check_decoder_matches(schema, {"model": "tiny"}, send)


def test_the_push_schemas_are_what_the_decoders_accept(client, doc):
    sid = client.post("/v1/streams", json={}).json()["stream_id"]
    url = f"/v1/streams/{sid}/scans"
    content = doc["paths"]["/v1/streams/{stream_id}/scans"]["post"]["requestBody"]["content"]
    ts = iter(100.0 + 0.1 * i for i in range(1000))

    def fresh(body: dict) -> dict:
        """``body`` with a later timestamp than the last, if it has one."""
        return {**body, "timestamp": next(ts)} if "timestamp" in body else body

    pose = {"x": 1.0, "y": 2.0, "yaw": 0.1}
    json_sample = {"timestamp": next(ts), "pose": pose, "points": POINTS.tolist()}
    check_decoder_matches(component(doc, content[codec.JSON]["schema"]), json_sample,
                          lambda body: client.post(url, json=fresh(body)))
    check_decoder_matches(doc["components"]["schemas"]["Pose"], pose,
                          lambda p: client.post(url, json={**json_sample, "pose": p,
                                                           "timestamp": next(ts)}))

    def send_binary(header: dict):
        head = json.dumps(fresh(header)).encode()
        return client.post(url, content=head + POINTS.tobytes(),
                           headers={"content-type": codec.BINARY,
                                    codec.HEADER_LENGTH: str(len(head))})

    body, headers = codec.encode_binary_scan(POINTS, Pose2D(1.0, 2.0, 0.1), next(ts))
    binary_sample = json.loads(body[:int(headers[codec.HEADER_LENGTH])])
    check_decoder_matches(component(doc, content[codec.BINARY]["x-json-header"]), binary_sample,
                          send_binary)


def test_the_infer_schema_is_what_the_decoder_accepts(client, doc):
    content = doc["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]["content"]
    schema = component(doc, content[codec.JSON]["schema"])
    ts = iter(100.0 + 0.1 * i for i in range(1000))

    def request(parameters: dict) -> dict:
        return {"inputs": [
            {"name": "points", "datatype": "FP32", "shape": list(POINTS.shape),
             "data": POINTS.tolist()},
            {"name": "pose", "datatype": "FP64", "shape": [3], "data": [1.0, 2.0, 0.1]},
            {"name": "timestamp", "datatype": "FP64", "shape": [1], "data": [next(ts)]}],
            "parameters": {"sequence_id": "car-9", "sequence_start": True, **parameters}}

    check_decoder_matches(schema, request({}),
                          lambda body: client.post("/v2/models/tiny/infer", json=body))
    parameters = doc["components"]["schemas"]["RequestParameters"]
    check_decoder_matches(parameters, request({})["parameters"],
                          lambda p: client.post("/v2/models/tiny/infer",
                                                json={**request({}), "parameters": p}))


def test_incremental_streams_are_refused_with_the_modes_there_are(client):
    for r in (client.post("/v1/streams", json={"mode": "incremental"}),
              client.put("/v1/streams/truck-3", json={"mode": "incremental"})):
        assert r.status_code == 422, r.text
        message = r.json()["error"]
        assert "'incremental'" in message and all(m in message for m in MODES), message
    assert client.get("/v1/streams/truck-3").status_code == 404
    # KServe v2 has no mode parameter: the stream's mode is the service's --mode.
    r = client.post("/v2/models/tiny/infer", json={
        "inputs": [], "parameters": {"sequence_id": "car-1", "sequence_start": True,
                                     "mode": "incremental"}})
    assert r.status_code == 422 and "mode" in r.json()["error"], r.text
    assert "incremental" not in client.get("/v2/models/tiny").json()["parameters"]["modes"]


def test_incremental_is_refused_as_the_default_mode(capsys):
    with pytest.raises(SettingsError, match="default_mode must be one of .*'exact', 'streaming'"):
        settings_from([], {"OGM_DEFAULT_MODE": "incremental"})
    with pytest.raises(SystemExit) as e:
        settings_from(["--mode", "incremental"], {})
    assert e.value.code == 2
    assert "invalid choice: 'incremental'" in capsys.readouterr().err
