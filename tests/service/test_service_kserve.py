"""The KServe v2 inference protocol as Triton's stock ``tritonclient.http`` client
speaks it, against a real uvicorn process: sequences map to streams, forecasts equal the
in-process runtime's, errors are ``{"error": ...}`` with 4xx codes and leave a stream as it was.
Client-chosen stream ids (``PUT /v1/streams/{id}``) share the sequences' namespace."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import Server, kitti_scans
from tiny_export import tiny_export

TOKENS = {"alice": "token-of-alice", "bob": "token-of-bob"}
MODEL = "tiny"
STEP = 4  # every 4th point of a KITTI scan: small bodies, the same code paths


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def scans(kitti_root):
    return kitti_scans(kitti_root, STEP, 24)


@pytest.fixture(scope="module")
def server(export_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("kserve")
    (d / "tokens").write_text("".join(f"{n}:{t}\n" for n, t in TOKENS.items()))
    s = Server(d / "server.log", ["--model-dir", f"{MODEL}={export_dir}", "--token-file",
                                  str(d / "tokens"), "--max-wait-s", "60"])
    yield s
    s.stop()


def auth(who: str = "alice") -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKENS[who]}"}


@pytest.fixture
def triton(server):
    c = httpclient.InferenceServerClient(server.url.removeprefix("http://"), network_timeout=60)
    yield c
    c.close()


def inputs(scan, binary: bool = True):
    points, pose, t = scan
    out = [httpclient.InferInput("points", list(points.shape), "FP32"),
           httpclient.InferInput("pose", [3], "FP64"),
           httpclient.InferInput("timestamp", [1], "FP64")]
    out[0].set_data_from_numpy(points.astype(np.float32), binary_data=binary)
    out[1].set_data_from_numpy(np.array([pose.x, pose.y, pose.yaw]), binary_data=binary)
    out[2].set_data_from_numpy(np.array([t]), binary_data=binary)
    return out


def assert_same(result, want) -> None:
    """The answer's forecast is the runtime's, exactly (float32 as computed, not quantised)."""
    params = result.get_response()["parameters"]
    if want.forecast is None:
        assert params["status"] == "warming_up" and result.as_numpy("probs") is None
        return
    fc = want.forecast
    assert params["status"] == "forecast"
    assert np.array_equal(result.as_numpy("probs"), fc.probs)
    assert np.array_equal(result.as_numpy("no_evidence"), fc.no_evidence)
    assert np.array_equal(result.as_numpy("timestamps"), fc.timestamps)
    assert (params["t0_x"], params["t0_y"], params["t0_yaw"]) == \
        (fc.t0_pose.x, fc.t0_pose.y, fc.t0_pose.yaw)
    assert params["t0_timestamp"] == fc.t0_timestamp


def test_health_readiness_and_metadata_through_the_stock_client(triton):
    assert triton.is_server_live() and triton.is_server_ready(headers=auth())
    assert triton.is_model_ready(MODEL, headers=auth())
    assert not triton.is_model_ready("nope", headers=auth())
    md = triton.get_model_metadata(MODEL, headers=auth())
    assert [(t["name"], t["datatype"], t["shape"]) for t in md["inputs"]] == \
        [("points", "FP32", [-1, 4]), ("pose", "FP64", [3]), ("timestamp", "FP64", [1])]
    names = [t["name"] for t in md["outputs"]]
    assert names[:3] == ["probs", "no_evidence", "timestamps"]
    assert triton.is_model_ready(MODEL, model_version=md["versions"][0], headers=auth())
    assert "sequence" in triton.get_server_metadata(headers=auth())["extensions"]


def test_binary_sequence_forecasts_equal_the_runtimes_and_end_closes_it(triton, export_dir, scans):
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    n = 12
    for i, scan in enumerate(scans[:n]):
        r = triton.infer(MODEL, inputs(scan), sequence_id=7, sequence_start=i == 0,
                         sequence_end=i == n - 1, headers=auth(), request_id=f"r{i}")
        assert r.get_response()["id"] == f"r{i}"
        assert r.get_response()["parameters"]["sequence_id"] == "7"
        assert_same(r, control.push(*scan))
    # The last request ended the sequence: its stream is gone.
    with pytest.raises(InferenceServerException) as e:
        triton.infer(MODEL, inputs(scans[n]), sequence_id=7, headers=auth())
    assert e.value.status() == "404" and "sequence_start=true" in e.value.message()


def test_json_tensors_and_requested_outputs(triton, server, export_dir, scans):
    """Inputs as JSON data, outputs chosen one by one, some binary and some JSON."""
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    outputs = [httpclient.InferRequestedOutput("probs", binary_data=True),
               httpclient.InferRequestedOutput("no_evidence", binary_data=False)]
    for i, scan in enumerate(scans[:11]):
        r = triton.infer(MODEL, inputs(scan, binary=False), outputs=outputs,
                         sequence_id="json-car", sequence_start=i == 0, headers=auth())
        want = control.push(*scan)
    assert r.as_numpy("timestamps") is None  # not asked for
    assert np.array_equal(r.as_numpy("probs"), want.forecast.probs)
    assert np.array_equal(r.as_numpy("no_evidence"), want.forecast.no_evidence)
    out = {o["name"]: o for o in r.get_response()["outputs"]}
    assert "data" in out["no_evidence"] and "binary_data_size" in out["probs"]["parameters"]
    # The same stream through /v1: the sequence id is the stream id, in alice's namespace only.
    with server.client(headers=auth()) as c:
        info = c.get("/v1/streams/json-car").json()
        assert info["frames_seen"] == 11 and info["model"] == MODEL
    with server.client(headers=auth("bob")) as c:
        assert c.get("/v1/streams/json-car").status_code == 404


def test_sequence_start_on_an_open_sequence_restarts_it(triton, export_dir, scans):
    for i, scan in enumerate(scans[:3]):
        triton.infer(MODEL, inputs(scan), sequence_id="again", sequence_start=i == 0,
                     headers=auth())
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    # A new start with an earlier clock: the history is dropped, not refused as a rewind.
    for i, scan in enumerate(scans[:11]):
        r = triton.infer(MODEL, inputs(scan), sequence_id="again", sequence_start=i == 0,
                         headers=auth())
        if i == 0:
            p = r.get_response()["parameters"]
            assert p["reset"] is True and p["frames_seen"] == 1
        assert_same(r, control.push(*scan))


def test_the_stock_client_sends_the_sensor_setup_as_a_string_parameter(triton, server, export_dir,
                                                                      scans):
    """tritonclient's custom parameters carry the setup; the tiny model accepts only its own."""
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    for i, scan in enumerate(scans[:10]):
        r = triton.infer(MODEL, inputs(scan), sequence_id="own-lidar", sequence_start=i == 0,
                         parameters={"sensor": json.dumps({"preset": "hdl64e"})} if i == 0
                         else None, headers=auth())
        assert_same(r, control.push(*scan))
    expect_error(lambda: triton.infer(MODEL, inputs(scans[0]), sequence_id="vlp-lidar",
                                      sequence_start=True, headers=auth(),
                                      parameters={"sensor": json.dumps({"preset": "vlp16"})}),
                 "409", "lidar")
    with server.client(headers=auth()) as c:
        assert c.get("/v1/streams/vlp-lidar").status_code == 404


def expect_error(fn, status: str, *words: str) -> str:
    with pytest.raises(InferenceServerException) as e:
        fn()
    msg = e.value.message()
    assert e.value.status() == status, msg
    for w in words:
        assert w in msg, msg
    return msg


def test_bad_requests_get_4xx_and_leave_the_sequence_unchanged(triton, server, export_dir, scans):
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    for i, scan in enumerate(scans[:10]):
        triton.infer(MODEL, inputs(scan), sequence_id="victim", sequence_start=i == 0,
                     headers=auth())
        control.push(*scan)
    nxt = scans[10]

    def infer(ins, **kw):
        return lambda: triton.infer(kw.pop("model", MODEL), ins, sequence_id=kw.pop("seq", "victim"),
                                    headers={**auth(), **kw.pop("headers", {})}, **kw)

    expect_error(lambda: triton.infer(MODEL, inputs(nxt), headers=auth()), "400", "sequence_id")
    expect_error(infer(inputs(nxt), model="nope"), "404", "no model 'nope'")
    expect_error(infer(inputs(nxt), seq="never-started"), "404", "sequence_start")
    expect_error(infer(inputs(nxt), headers={"OGM-Stream": "other"}), "400", "OGM-Stream")
    bad_pose = inputs(nxt)
    bad_pose[1] = httpclient.InferInput("pose", [3], "FP32")
    bad_pose[1].set_data_from_numpy(np.zeros(3, np.float32))
    expect_error(infer(bad_pose), "422", "'pose' must be FP64")
    expect_error(infer(inputs(nxt)[:2]), "422", "timestamp FP64")
    nan = inputs((np.full((5, 4), np.nan, np.float32), nxt[1], nxt[2]))
    expect_error(infer(nan), "422", "NaN")
    expect_error(infer(inputs(nxt), outputs=[httpclient.InferRequestedOutput("logits")]),
                 "422", "unknown output")
    expect_error(infer(inputs(scans[5])), "409", "not after")   # a late scan
    expect_error(infer(inputs(nxt), headers={"Authorization": "Bearer wrong"}), "401")
    # Bob cannot reach alice's sequence, even by name.
    expect_error(lambda: triton.infer(MODEL, inputs(nxt), sequence_id="victim",
                                      headers=auth("bob")), "404")

    # What tritonclient cannot send: a lying header length, truncated binary data, bad JSON.
    url = f"/v2/models/{MODEL}/infer"
    head = json.dumps({"inputs": [{"name": "points", "datatype": "FP32", "shape": [2, 4],
                                   "parameters": {"binary_data_size": 32}},
                                  {"name": "pose", "datatype": "FP64", "shape": [3],
                                   "data": [0, 0, 0]},
                                  {"name": "timestamp", "datatype": "FP64", "shape": [1],
                                   "data": [1e3]}],
                       "parameters": {"sequence_id": "victim"}}).encode()
    with server.client(headers=auth()) as c:
        for body, length, status, words in (
                (head + bytes(16), len(head), 400, "truncated"),
                (head + bytes(40), len(head), 400, "bytes follow"),
                (head + bytes(32), len(head) + 99, 400, "Inference-Header-Content-Length"),
                (b"{\"inputs\": [", None, 400, "not valid JSON"),
                (head.replace(b"sequence_id", b"sequence_idx"), None, 422, "sequence_idx")):
            r = c.post(url, content=body, headers={} if length is None else
                       {"Inference-Header-Content-Length": str(length)})
            assert r.status_code == status and words in r.json()["error"], r.text
        r = c.post(url, content=b"0," * 1_100_000 + b"0")
        assert r.status_code == 413, r.text
        assert c.get("/v1/streams/victim").json()["frames_seen"] == 10

    # After all of that the sequence goes on as if nothing had been sent.
    r = triton.infer(MODEL, inputs(nxt), sequence_id="victim", headers=auth())
    assert_same(r, control.push(*nxt))


def test_client_chosen_stream_ids(server, scans):
    """PUT /v1/streams/{id}: opened (201), open already with the same settings (200, untouched),
    other settings (409); ids are per principal; server-assigned ids keep working."""
    with server.client(headers=auth()) as a, server.client(headers=auth("bob")) as b:
        r = a.put("/v1/streams/truck-7", json={"mode": "exact"})
        assert r.status_code == 201 and r.headers["location"] == "/v1/streams/truck-7"
        assert r.json()["stream_id"] == "truck-7"
        body, h = codec.encode_binary_scan(*scans[0])
        assert a.post("/v1/streams/truck-7/scans", content=body, headers=h).status_code == 200
        r = a.put("/v1/streams/truck-7", json={})
        assert r.status_code == 200 and r.json()["frames_seen"] == 1
        r = a.put("/v1/streams/truck-7", json={"mode": "streaming"})
        assert r.status_code == 409 and "mode is 'exact'" in r.json()["error"]
        # Bob's truck-7 is another stream.
        assert b.put("/v1/streams/truck-7").status_code == 201
        assert b.get("/v1/streams/truck-7").json()["frames_seen"] == 0
        for bad in ("a" * 65, "sp ace", "semi;colon"):
            r = a.put(f"/v1/streams/{bad}")
            assert r.status_code in (404, 422) and "error" in r.json(), (bad, r.text)
        r = a.put("/v1/streams/truck-8", headers={"OGM-Stream": "truck-9"})
        assert r.status_code == 400 and "OGM-Stream" in r.json()["error"]
        assert a.post("/v1/streams", json={}).status_code == 201
        for c in (a, b):
            assert c.delete("/v1/streams/truck-7").status_code == 200
        assert a.get("/v1/streams/truck-7").status_code == 404


def test_the_openapi_document_describes_the_infer_body(server):
    doc = httpx.get(server.url + "/openapi.json", headers=auth()).json()
    assert "InferRequestBody" in doc["components"]["schemas"]
    assert "put" in doc["paths"]["/v1/streams/{stream_id}"]


def test_the_infer_parser_answers_any_body_with_a_body_error():
    """Seeded mutations of a valid binary request (bytes flipped, cut, spliced; JSON values
    swapped for others): each either parses or is a BodyError with a 4xx, nothing else."""
    from ogm_service import kserve
    from ogm_service.codec import BodyError

    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 4)).astype(np.float32)
    head = json.dumps({"inputs": [
        {"name": "points", "datatype": "FP32", "shape": [50, 4],
         "parameters": {"binary_data_size": points.nbytes}},
        {"name": "pose", "datatype": "FP64", "shape": [3], "data": [1.0, 2.0, 0.5]},
        {"name": "timestamp", "datatype": "FP64", "shape": [1], "data": [10.0]}],
        "outputs": [{"name": "probs", "parameters": {"binary_data": True}}],
        "parameters": {"sequence_id": 3, "sequence_start": True}}).encode()
    body = head + points.tobytes()
    ok = kserve.parse_infer(body, str(len(head)), 1000, 1e10, 60)
    assert np.array_equal(ok.scan.points, points) and ok.sequence_id == "3"
    values = [b"null", b"-1", b"1e999", b"true", b'"x"', b"[]", b"{}", b"[[1,2]]", b"1.5",
              b"18446744073709551616", b'"FP32"', b"[0, 4]", b"[-1, 4]"]
    seen = 0
    for _ in range(3000):
        b = bytearray(body)
        n_head = len(head)
        kind = rng.integers(5)
        if kind == 0:
            for _ in range(rng.integers(1, 4)):
                b[rng.integers(len(b))] = rng.integers(256)
        elif kind == 1:
            b = b[:rng.integers(len(b))]
        elif kind == 2:  # a JSON token replaced by another value
            toks = [i for i, ch in enumerate(head) if ch in b":,["]
            at = toks[rng.integers(len(toks))] + 1
            end = at + rng.integers(1, 12)
            b = b[:at] + values[rng.integers(len(values))] + b[end:]
            n_head = len(b) - points.nbytes   # the header's new length
        elif kind == 3:
            n_head = int(rng.integers(-5, len(b) + 5))
        else:
            b += bytes(rng.integers(1, 9))
        try:
            kserve.parse_infer(bytes(b), str(n_head) if n_head >= 0 else "-1", 1000, 1e10, 60)
        except BodyError as e:
            assert 400 <= e.status < 500 and str(e)
            seen += 1
    assert seen > 2000
