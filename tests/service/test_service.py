"""ogm-serve end to end: a real uvicorn process on 127.0.0.1 driven over HTTP with real KITTI
scans, compared with the in-process runtime; bad input, limits, TTL, auth, metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from conftest import KITTI_DATE, KITTI_DRIVE
from ogm_infer.geometry import Pose2D, to_ros_occupancy
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import NO_TORCH, Server, raw_request
from tiny_export import tiny_export

N_SCANS = 14          # tiny export: tau_i = tau_p = 10, so 5 forecasts in exact mode
MAX_POINTS = 200_000

@pytest.fixture(scope="module")
def export_dir(tmp_path_factory) -> Path:
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def drive(kitti_root) -> KittiDrive:
    return KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)


@pytest.fixture(scope="module")
def scans(drive) -> list[tuple[np.ndarray, Pose2D, float]]:
    poses = drive.poses()
    return [(drive.scan(i), poses[i], float(drive.timestamps[i])) for i in range(N_SCANS)]


@pytest.fixture(scope="module")
def server(export_dir, tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("serve") / "server.log",
               ["--model-dir", f"tiny={export_dir}", "--max-points", str(MAX_POINTS),
                "--max-body-bytes", str(4 * 1024 * 1024), "--max-pending-per-stream", "16",
                # Freshness is tested on its own; a loaded CI machine must not make scans stale.
                "--max-wait-s", "60"])
    yield s
    s.stop()


def create(c: httpx.Client, **body) -> str:
    r = c.post("/v1/streams", json=body)
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/v1/streams/{r.json()['stream_id']}"
    return r.json()["stream_id"]


def push(c: httpx.Client, sid: str, scan, accept: str = codec.JSON) -> httpx.Response:
    body, headers = codec.encode_binary_scan(*scan)
    return c.post(f"/v1/streams/{sid}/scans", content=body, headers={**headers, "accept": accept})


def in_process(export_dir: Path, scans, mode: str = "exact"):
    p = StreamingPredictor.from_export_dir(str(export_dir), mode=mode, backend="onnxruntime")
    return [p.push(*s) for s in scans]


def assert_same_forecast(doc: dict, fc, frame_id: str = "velodyne") -> None:
    f = doc["forecast"]
    assert doc["status"] == "forecast"
    assert np.array_equal(codec.decode_quantised(f["probs"]), codec.quantise(fc.probs))
    assert np.abs(codec.decode_probs(f["probs"]) - fc.probs).max() <= 0.5 / 255 + 1e-6
    assert np.array_equal(codec.decode_mask(f["no_evidence"]), fc.no_evidence)
    assert f["timestamps"] == [float(t) for t in fc.timestamps]
    assert f["frame"] == {"frame_id": frame_id, "t0_pose": codec.pose_dict(fc.t0_pose),
                          "t0_timestamp": fc.t0_timestamp, "kind": fc.frame,
                          "grid_pose": codec.pose_dict(fc.frame_pose)}
    assert f["grid"] == fc.spec.to_dict()
    assert f["calibrated"] is fc.calibrated


# --- the forecast over HTTP is the runtime's -------------------------------------------------------
def test_kitti_stream_matches_in_process_runtime(server, export_dir, scans):
    expected = in_process(export_dir, scans)
    with server.client() as c:
        sid = create(c)
        for i, (scan, want) in enumerate(zip(scans, expected)):
            accept = (codec.JSON, codec.BINARY, codec.ROS_JSON)[i % 3]
            r = push(c, sid, scan, accept)
            assert r.status_code == 200, r.text
            assert r.headers["content-type"].startswith(accept)
            if accept == codec.BINARY:
                doc, tensors = codec.decode_binary(r.content, int(r.headers[codec.HEADER_LENGTH]))
            else:
                doc = r.json()
            assert doc["frames_seen"] == want.frames_seen == i + 1
            if want.forecast is None:
                assert doc["status"] == "warming_up" and doc["forecast"] is None
                continue
            fc = want.forecast
            if accept == codec.JSON:
                assert_same_forecast(doc, fc)
            elif accept == codec.BINARY:
                # Bit-identical: same graphs, same thread count, same inputs.
                assert np.array_equal(tensors["probs"], fc.probs)
                assert np.array_equal(tensors["no_evidence"], fc.no_evidence)
                assert np.array_equal(tensors["timestamps"], fc.timestamps)
                assert np.array_equal(tensors["compensation"], fc.compensation)
                assert doc["forecast"]["frame"]["t0_pose"] == codec.pose_dict(fc.t0_pose)
                assert doc["forecast"]["calibrated"] is fc.calibrated
            else:
                f = doc["forecast"]
                ros = to_ros_occupancy(fc.probs, fc.no_evidence, fc.spec)
                assert len(f["grids"]) == len(fc.probs)
                for k, g in enumerate(f["grids"]):
                    assert g["info"]["width"] == fc.spec.rows and g["info"]["height"] == fc.spec.cols
                    assert g["info"]["origin"] == fc.spec.ros_map_metadata()["origin"]
                    assert g["header"]["frame_id"] == "velodyne"
                    assert g["header"]["stamp"] == codec.ros_stamp(fc.t0_timestamp)
                    assert np.array_equal(np.array(g["data"], np.int8).reshape(ros[k].shape), ros[k])
                assert -1 in f["grids"][0]["data"]  # outside the camera's field of view
        status = c.get(f"/v1/streams/{sid}").json()
        assert status["frames_seen"] == len(scans)
        assert status["last_timestamp"] == scans[-1][2]
        assert c.delete(f"/v1/streams/{sid}").status_code == 200
        assert c.get(f"/v1/streams/{sid}").status_code == 404


def test_json_push(server, export_dir, scans):
    small = [(pts[::20].copy(), pose, ts) for pts, pose, ts in scans[:11]]
    expected = in_process(export_dir, small, mode="exact")
    with server.client() as c:
        sid = create(c, mode="exact", frame_id="velo_link")
        assert c.get(f"/v1/streams/{sid}").json()["mode"] == "exact"
        for (pts, pose, ts), want in zip(small, expected):
            r = c.post(f"/v1/streams/{sid}/scans", json={
                "timestamp": ts, "pose": codec.pose_dict(pose), "points": pts.tolist()})
            assert r.status_code == 200, r.text
        assert_same_forecast(r.json(), want.forecast, frame_id="velo_link")


# --- bad input: a clear 4xx, and the stream goes on as if it never came ----------------------------
def test_bad_inputs_are_refused_and_leave_the_stream_unchanged(server, export_dir, scans):
    good = scans[:N_SCANS - 1]
    expected = in_process(export_dir, good)
    pts, pose, ts = scans[N_SCANS - 1]
    body, headers = codec.encode_binary_scan(pts, pose, ts)
    n_head = int(headers[codec.HEADER_LENGTH])
    url = None

    def bad(status: int, what: str, r: httpx.Response) -> None:
        assert r.status_code == status, (what, r.status_code, r.text)
        assert set(r.json()) == {"error"} and r.json()["error"], what

    with server.client() as c:
        sid = create(c)
        url = f"/v1/streams/{sid}/scans"
        # Warm the stream half way so that bad input lands in the middle of a history.
        for s in good[:5]:
            assert push(c, sid, s).status_code == 200
        cases = [
            (400, "malformed JSON header", b"{not json" + body[n_head:],
             {**headers, codec.HEADER_LENGTH: "9"}),
            (400, "truncated points", body[:-10], headers),
            (400, "header length beyond the body", body[:40], {**headers, codec.HEADER_LENGTH: "41"}),
            (400, "header length not a number", body, {**headers, codec.HEADER_LENGTH: "x"}),
            (400, "binary without header length", body, {"content-type": codec.BINARY}),
            (415, "wrong content type", body, {**headers, "Content-Type": "text/plain"}),
            (422, "pose with the wrong fields", json.dumps(
                {"timestamp": ts, "pose": [1, 2, 3], "points": [[1, 2, 3, 4]]}).encode(),
             {"content-type": codec.JSON}),
            (400, "non-finite pose in JSON (Infinity is no JSON)", json.dumps(
                {"timestamp": ts, "pose": {"x": float("inf"), "y": 0, "yaw": 0},
                 "points": [[1, 2, 3, 4]]}).encode(), {"content-type": codec.JSON}),
            (422, "points of 3 columns", json.dumps(
                {"timestamp": ts, "pose": codec.pose_dict(pose), "points": [[1, 2, 3]]}).encode(),
             {"content-type": codec.JSON}),
        ]
        for status, what, content, h in cases:
            bad(status, what, c.post(url, content=content, headers=h))
        nan = pts.copy()
        nan[7, 1] = np.nan
        bad(422, "NaN point", c.post(url, content=codec.encode_binary_scan(nan, pose, ts)[0],
                                     headers=headers))
        inf_body, inf_h = codec.encode_binary_scan(np.full((3, 4), np.inf, np.float32), pose, ts)
        bad(422, "inf points", c.post(url, content=inf_body, headers=inf_h))
        many_body, many_h = codec.encode_binary_scan(np.zeros((MAX_POINTS + 1, 4), np.float32), pose, ts)
        bad(413, "too many points", c.post(url, content=many_body, headers=many_h))
        empty_body, empty_h = codec.encode_binary_scan(np.zeros((0, 4), np.float32), pose, ts)
        bad(422, "empty scan", c.post(url, content=empty_body, headers=empty_h))
        last_ts = good[4][2]
        same = codec.encode_binary_scan(pts, pose, last_ts)
        bad(409, "timestamp equal to the last", c.post(url, content=same[0], headers=same[1]))
        jump = codec.encode_binary_scan(pts, Pose2D(pose.x + 500.0, pose.y, pose.yaw), good[5][2])
        bad(409, "pose jump (the runtime's PoseJump)", c.post(url, content=jump[0], headers=jump[1]))
        bad(406, "unacceptable Accept", c.post(url, content=body, headers={**headers, "accept": "text/html"}))
        bad(404, "unknown stream", c.post("/v1/streams/nope/scans", content=body, headers=headers))
        bad(404, "unknown model", c.post("/v1/streams", json={"model": "nope"}))
        bad(422, "unknown mode", c.post("/v1/streams", json={"mode": "fast"}))
        bad(404, "unknown route", c.get("/v1/nothing"))

        # Over the body limit: refused from Content-Length alone, before any body byte is sent.
        t = time.perf_counter()
        status, reply = raw_request(server.port,
                                    f"POST {url} HTTP/1.1\r\nHost: x\r\nContent-Type: {codec.BINARY}\r\n"
                                    f"{codec.HEADER_LENGTH}: 10\r\nContent-Length: {10 ** 9}\r\n\r\n")
        assert status == 413 and b"over this route's limit" in reply and time.perf_counter() - t < 5
        # ... and without Content-Length (chunked), while streaming, once past the limit.
        def chunks():
            for _ in range(10):
                yield b"\0" * (1024 * 1024)
        try:
            r = c.post(url, content=chunks(), headers=headers)
            bad(413, "chunked body over the limit", r)
        except httpx.TransportError:
            # The server may close while the client is still sending; the stream must still be fine.
            pass

        assert c.get(f"/v1/streams/{sid}").json()["frames_seen"] == 5
        for s, want in zip(good[5:], expected[5:]):
            r = push(c, sid, s)
            assert r.status_code == 200, r.text
        assert_same_forecast(r.json(), expected[-1].forecast)
        assert r.json()["frames_seen"] == len(good)

        m = c.get("/metrics").text
        for reason in ("bad_body", "too_large", "non_monotonic", "PoseJump",
                       "not_acceptable", "unknown_stream"):
            assert f'ogm_rejected_requests_total{{reason="{reason}"}}' in m, reason


def test_concurrent_pushes_to_one_stream_never_interleave(server, export_dir, scans):
    with server.client() as c:
        sid = create(c)

    # Separate connections, started 10 ms apart: the pushes overlap in the server (each takes
    # longer than that). Arrival order decides; a scan arriving after a later one is stale (409).
    bodies = [codec.encode_binary_scan(*s) for s in scans]
    clients = [server.client() for _ in scans]

    def send(i):
        time.sleep(0.01 * i)
        return clients[i].post(f"/v1/streams/{sid}/scans", content=bodies[i][0], headers=bodies[i][1])

    with ThreadPoolExecutor(len(scans)) as pool:
        replies = list(pool.map(send, range(len(scans))))
    for cc in clients:
        cc.close()
    accepted = []
    for s, r in zip(scans, replies):
        assert r.status_code in (200, 409), r.text
        if r.status_code == 200:
            accepted.append((s, r.json()))
    assert len(accepted) >= 3
    # The stream observed the accepted scans one at a time, in timestamp order, exactly as the
    # in-process runtime does when given them in that order.
    accepted.sort(key=lambda a: a[0][2])
    want = in_process(export_dir, [a[0] for a in accepted])
    for (_, doc), w in zip(accepted, want):
        assert (doc["frames_seen"], doc["reset"]) == (w.frames_seen, w.reset)
        if doc["status"] == "forecast":
            assert_same_forecast(doc, w.forecast)
        else:
            assert doc["status"] in ("warming_up", "superseded") and doc["forecast"] is None
    with server.client() as c:
        info = c.get(f"/v1/streams/{sid}").json()
    assert info["frames_seen"] == want[-1].frames_seen
    assert info["scans_superseded"] == sum(d["status"] == "superseded" for _, d in accepted)
    print(f"{len(accepted)} of {len(scans)} accepted, {info['scans_superseded']} superseded")


def test_health_metadata_openapi_and_metrics(server):
    with server.client() as c:
        assert c.get("/v2/health/live").json() == {"live": True}
        ready = c.get("/v2/health/ready").json()
        assert ready["ready"] is True
        # What the backend request resolved to, and why (the test pins onnxruntime).
        choice = ready["backends"]["tiny"]
        assert (choice["requested"], choice["backend"], choice["precision"]) == (
            "onnxruntime", "onnxruntime", "fp32")
        assert choice["reason"] == "named explicitly" and "flags" in choice["cpu"]
        assert c.get("/v2/models/tiny/ready").json()["backend_choice"] == choice
        assert c.get("/v2").json()["models"] == ["tiny"]
        md = c.get("/v2/models/tiny").json()
        assert md["parameters"]["backend_choice"] == choice
        assert md["name"] == "tiny" and md["platform"] == "onnxruntime_onnx"
        assert {o["name"]: o["shape"] for o in md["outputs"]}["probs"] == [10, 64, 64]
        assert md["parameters"]["tau_i"] == 10 and md["parameters"]["grid_spec"]["rows"] == 64
        assert md["parameters"]["calibration"] is None  # the tiny test model is not calibrated
        assert c.get("/v2/models/tiny/ready").json()["ready"] is True
        assert c.get("/v2/models/other").status_code == 404
        api = c.get("/openapi.json").json()
        push_op = api["paths"]["/v1/streams/{stream_id}/scans"]["post"]
        assert set(push_op["requestBody"]["content"]) == {codec.JSON, codec.BINARY}
        assert set(push_op["responses"]["200"]["content"]) == set(codec.RESPONSE_TYPES)
        schemas = api["components"]["schemas"]
        for name in ("PushResponse", "RosPushResponse", "JsonScan", "StreamInfo", "QuantisedProbs"):
            assert name in schemas, name
        m = c.get("/metrics")
        assert m.headers["content-type"].startswith("text/plain")
        text = m.text
        buckets = [line for line in text.splitlines()
                   if line.startswith("ogm_http_request_duration_seconds_bucket")]
        assert any('route="/v2/health/live"' in b and 'status="200"' in b for b in buckets)
        assert any('route="/v1/streams/{stream_id}/scans"' in b for b in buckets)
        assert "ogm_inference_duration_seconds_count" in text
        assert "ogm_active_streams" in text


# --- limits, TTL and authentication --------------------------------------------------------------
@pytest.fixture(scope="module")
def strict_server(export_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("strict")
    (d / "token").write_text("s3cret\n")
    # Settings from the environment (OGM_*) and flags together; flags win.
    s = Server(d / "server.log", ["--max-streams", "2", "--stream-ttl-s", "1.0",
                                   "--token-file", str(d / "token")],
               env={"OGM_MODEL_DIR": f"tiny={export_dir}", "OGM_MAX_STREAMS": "7"})
    yield s
    s.stop()


def test_bearer_token_guards_all_but_health(strict_server):
    with strict_server.client() as anon:
        assert anon.get("/v2/health/live").status_code == 200
        assert anon.get("/v2/health/ready").status_code == 200
        for path in ("/v1/streams", "/v2/models/tiny", "/metrics", "/openapi.json"):
            r = anon.get(path)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", path
        assert anon.get("/v1/streams", headers={"authorization": "Bearer wrong"}).status_code == 401
        assert anon.get("/v1/streams", headers={"authorization": "Basic s3cret"}).status_code == 401
    with strict_server.client(headers={"authorization": "Bearer s3cret"}) as c:
        assert c.get("/v1/streams").status_code == 200


def test_stream_limit_and_ttl_expiry(strict_server, scans):
    with strict_server.client(headers={"authorization": "Bearer s3cret"}) as c:
        a, b = create(c), create(c)
        r = c.post("/v1/streams", json={})
        # Retry-After: when the first idle stream would expire (TTL 1 s).
        assert r.status_code == 429 and r.headers["retry-after"] == "1" and "limit" in r.json()["error"]
        assert 0 < r.json()["retry_after_s"] <= 1.0
        assert c.delete(f"/v1/streams/{b}").status_code == 200
        assert c.delete(f"/v1/streams/{b}").status_code == 404
        b = create(c)
        # Stream a stays alive while used; b sits idle and expires after the 1 s TTL.
        for s in scans[:4]:
            assert push(c, a, s).status_code == 200
            time.sleep(0.4)
        assert c.get(f"/v1/streams/{b}").status_code == 404
        assert c.get(f"/v1/streams/{a}").json()["frames_seen"] == 4
        time.sleep(1.6)
        assert c.get(f"/v1/streams/{a}").status_code == 404
        assert push(c, a, scans[4]).status_code == 404
        assert c.get("/v1/streams").json() == []
        m = c.get("/metrics").text
        assert "ogm_streams_expired_total 2.0" in m
        assert "ogm_active_streams 0.0" in m
        create(c), create(c)  # both slots free again


def test_bad_settings_stop_the_server_with_a_message(tmp_path):
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "--max-streams", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "max_streams must be positive" in r.stderr
    # A token with a trailing space could never be presented: refused before anything loads.
    r = subprocess.run([sys.executable, "-c", NO_TORCH], capture_output=True, text=True,
                       timeout=60, env={**os.environ, "OGM_TOKEN": "s3cret "})
    assert r.returncode == 2 and "OGM_TOKEN: the token has leading or trailing whitespace" in r.stderr
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "--model-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "manifest.json" in r.stderr
