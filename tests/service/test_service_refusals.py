"""A refused request changes nothing, and what a hostile client or a web page can no longer do:
against a real ``ogm-serve`` without a token (the case a cross-site request exploits), one
inference worker and a queue of one scan, so that a second scan meets a full queue.

Each case asserts the status, a JSON error naming the problem, and that a control stream's next
forecast equals an in-process runtime's fed the same accepted scans (serving.Victim)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time

import pytest

from ogm_service import codec
from serving import Server, Victim, kitti_scans, raw_request, refused
from tiny_export import tiny_export

STEP = 8
DASHBOARD = "http://dash.example:8080"


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def scans(kitti_root):
    return kitti_scans(kitti_root, STEP)


@pytest.fixture(scope="module")
def server(export_dir, tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("refusals") / "server.log",
               ["--model-dir", f"tiny={export_dir}", "--workers", "1", "--max-queue", "1",
                "--max-wait-s", "60", "--allowed-origin", DASHBOARD])
    yield s
    s.stop()


@pytest.fixture(scope="module")
def victim(server, export_dir, scans):
    with server.client() as c:
        yield Victim(c, export_dir, scans)


def infer_body(scan, sequence_id: str, **params) -> bytes:
    """A KServe v2 JSON inference request for one scan."""
    pts, pose, ts = scan
    return json.dumps({
        "inputs": [{"name": "points", "datatype": "FP32", "shape": list(pts.shape),
                    "data": pts.ravel().tolist()},
                   {"name": "pose", "datatype": "FP64", "shape": [3],
                    "data": [pose.x, pose.y, pose.yaw]},
                   {"name": "timestamp", "datatype": "FP64", "shape": [1], "data": [ts]}],
        "parameters": {"sequence_id": sequence_id, **params}}).encode()


def open_ids(c) -> set[str]:
    return {s["stream_id"] for s in c.get("/v1/streams").json()}


# --- a refused request opens nothing ----------------------------------------------------------
@contextlib.contextmanager
def busy_worker(server: Server, scans):
    """Another vehicle's scans, pushed one after another in a thread, so that the one inference
    worker is mostly busy and the queue of one scan mostly full."""
    done = threading.Event()
    failures: list[str] = []

    def push_forever():
        with server.client() as c:
            sid = c.post("/v1/streams", json={}).json()["stream_id"]
            lap = 0
            while not done.is_set():   # the drive again and again, each lap a restart (a gap)
                for pts, pose, ts in scans:
                    if done.is_set():
                        break
                    body, h = codec.encode_binary_scan(pts, pose, ts + 1000.0 * lap)
                    r = c.post(f"/v1/streams/{sid}/scans", content=body, headers=h)
                    if r.status_code not in (200, 503):
                        failures.append(r.text)
                lap += 1
            c.delete(f"/v1/streams/{sid}")

    busy = threading.Thread(target=push_forever)
    busy.start()
    try:
        yield
    finally:
        done.set()
        busy.join()
    assert not failures, failures


def test_a_sequence_start_refused_for_a_full_queue_opens_no_stream(server, victim, scans):
    """While another vehicle's scan runs, a new vehicle's sequence_start meets a full queue
    (503). Before, each such refusal left its stream open, filling the quota."""
    refusals = []
    with busy_worker(server, scans), server.client() as c:
        for k in range(300):
            if len(refusals) >= 3:
                break
            sid = f"vehicle-{k}"
            r = c.post("/v2/models/tiny/infer", content=infer_body(
                scans[0], sid, sequence_start=True, sequence_end=True))
            if r.status_code == 503:
                refused(r, 503, "queue full")
                refusals.append(sid)
            else:
                assert r.status_code == 200, r.text
    assert len(refusals) >= 3, "the queue was never full"
    with server.client() as c:
        for sid in refusals:
            refused(c.get(f"/v1/streams/{sid}"), 404, sid)
        assert open_ids(c) == {victim.sid}
    victim.step()


def test_a_stream_whose_client_left_before_the_answer_is_not_left_open(server, victim, scans):
    """The client sends its request in full and closes the connection at once; the server reads
    the request, then sees the close while the new stream's predictor waits for the busy
    worker: no stream stays open for a client that never learnt of it."""
    heads = [f"PUT /v1/streams/left-{k} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
             f"\r\nContent-Length: 2\r\n\r\n{{}}" for k in range(10)]
    heads += ["POST /v1/streams HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n"] * 10
    heads += [f"POST /v2/models/tiny/infer HTTP/1.1\r\nHost: x\r\nContent-Length: {len(b)}"
              f"\r\n\r\n{b.decode()}" for b in (infer_body(scans[0], f"gone-{k}",
                                                             sequence_start=True)
                                                  for k in range(10))]
    with busy_worker(server, scans):
        for head in heads:
            with socket.create_connection(("127.0.0.1", server.port)) as s:
                s.sendall(head.encode())
        time.sleep(0.5)
    with server.client() as c:
        # The server may still be answering the last of them (and closing what they opened)
        # when the worker frees: wait for that, not for a stream's expiry (minutes).
        deadline = time.monotonic() + 10.0
        while open_ids(c) != {victim.sid} and time.monotonic() < deadline:
            time.sleep(0.1)
        assert open_ids(c) == {victim.sid}
        aborts = [line for line in c.get("/metrics").text.splitlines()
                  if line.startswith("ogm_client_aborts_total")]
        assert aborts and float(aborts[0].split()[1]) > 0
    victim.step()


# --- cross-site requests ------------------------------------------------------------------------
def test_a_web_page_cannot_reset_close_or_open_streams(server, victim, scans):
    c = victim.c
    before = open_ids(c)
    end = infer_body(victim.next_scan(), victim.sid, sequence_start=True, sequence_end=True)
    # What a page sends without a preflight: a CORS-safelisted type, or no type and its Origin.
    for kind in ("text/plain", "application/x-www-form-urlencoded",
                 "multipart/form-data; boundary=x"):
        refused(c.post("/v2/models/tiny/infer", content=end, headers={"content-type": kind}),
                415, kind.split(";")[0])
        refused(c.post("/v1/streams", content=b"{}", headers={"content-type": kind}), 415)
        refused(c.put("/v1/streams/page-made", content=b"{}", headers={"content-type": kind}),
                415)
    for headers, says in (({"origin": "https://evil.example"}, "Origin 'https://evil.example'"),
                          ({"sec-fetch-site": "cross-site"}, "Sec-Fetch-Site"),
                          ({"origin": "null"}, "Origin 'null'")):
        refused(c.post("/v2/models/tiny/infer", content=end, headers=headers), 403, says)
        refused(c.post("/v1/streams", json={}, headers=headers), 403, says)
    assert open_ids(c) == before
    victim.step()


def test_an_allowed_origin_gets_cors_and_a_typeless_body_stays_accepted(server, victim):
    c = victim.c
    r = c.options("/v1/streams", headers={"origin": DASHBOARD,
                                          "access-control-request-method": "POST"})
    assert r.status_code == 204 and r.headers["access-control-allow-origin"] == DASHBOARD
    assert "authorization" in r.headers["access-control-allow-headers"]
    r = c.get(f"/v1/streams/{victim.sid}", headers={"origin": DASHBOARD})
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == DASHBOARD
    refused(c.options("/v1/streams", headers={"origin": "https://evil.example",
                                              "access-control-request-method": "POST"}), 403)
    # tritonclient sends no Content-Type: the request is served as ever.
    body = infer_body(victim.next_scan(), victim.sid)
    r = c.post("/v2/models/tiny/infer", content=body, headers={"content-type": ""})
    assert r.status_code == 200, r.text
    victim.control.push(*victim.next_scan())
    victim.i += 1
    victim.step()


# --- poses --------------------------------------------------------------------------------------
def test_a_wild_pose_is_refused_even_as_a_stream_s_first(server, export_dir, scans):
    with server.client() as c:
        v = Victim(c, export_dir, scans, warm=0)
        pts, pose, ts = v.next_scan()
        for x, y, yaw, field in ((1e15, pose.y, pose.yaw, "pose.x"),
                                 (pose.x, 1e308, pose.yaw, "pose.y"),
                                 (pose.x, pose.y, 1e300, "pose.yaw")):
            doc = {"timestamp": ts, "pose": {"x": x, "y": y, "yaw": yaw},
                   "points": pts[:4].tolist()}
            refused(c.post(v.url, json=doc), 422, f"'{field}'", "outside")
        r = c.post("/v2/models/tiny/infer", content=infer_body(
            (pts, type(pose)(1e15, pose.y, pose.yaw), ts), "wild-first", sequence_start=True))
        refused(r, 422, "pose[0] (x)")
        refused(c.get("/v1/streams/wild-first"), 404)
        assert c.get(f"/v1/streams/{v.sid}").json()["frames_seen"] == 0
        for _ in range(11):   # the real scans: warm-up, then forecasts equal the control's
            v.step()
        assert c.delete(f"/v1/streams/{v.sid}").status_code == 200


def test_after_a_wrong_first_pose_the_stream_recovers_past_max_gap_s(server, export_dir, scans):
    """A wrong pose within the bound is accepted as a first pose; the real scans after it are
    pose jumps (409) until one comes more than max_gap_s after it, which restarts the stream."""
    with server.client() as c:
        v = Victim(c, export_dir, scans, warm=0)
        pts, pose, ts = v.next_scan()
        wrong = type(pose)(pose.x + 5000.0, pose.y, pose.yaw)
        body, h = codec.encode_binary_scan(pts, wrong, ts)
        assert c.post(v.url, content=body, headers=h).json()["status"] == "warming_up"
        v.control.push(pts, wrong, ts)
        v.i += 1
        while v.next_scan()[2] - ts <= v.control.config.max_gap_s:
            body, h = codec.encode_binary_scan(*v.next_scan())
            refused(c.post(v.url, content=body, headers=h), 409, "PoseJump", "restarts by itself",
                    "max_gap_s")
            v.i += 1
        doc = v.step()
        assert doc["reset"] and doc["frames_seen"] == 1
        for _ in range(10):
            v.step()
        assert c.delete(f"/v1/streams/{v.sid}").status_code == 200


# --- ids, strings, headers, paths ---------------------------------------------------------------
def test_dot_ids_control_characters_repeated_auth_and_encoded_slashes(server, victim):
    c = victim.c
    for sid in (".", ".."):
        status, reply = raw_request(server.port, f"PUT /v1/streams/{sid} HTTP/1.1\r\nHost: x\r\n"
                                    "Content-Length: 0\r\n\r\n")
        assert status == 422 and b"not '.' or '..'" in reply, reply
        refused(c.post("/v2/models/tiny/infer", content=infer_body(
            victim.next_scan(), sid, sequence_start=True)), 422, "not '.' or '..'")
    for doc, field in (({"frame_id": "velo\u0000dyne"}, "$.frame_id"),
                       ({"model": "tiny\n"}, "$.model"), ({"frame_id": "a\u0085b"}, "$.frame_id")):
        refused(c.put("/v1/streams/ctl", json=doc), 422, field)
    body = json.loads(infer_body(victim.next_scan(), victim.sid))
    refused(c.post("/v2/models/tiny/infer", json={**body, "id": "req\u001b[2J"}), 422, "$.id")
    status, reply = raw_request(server.port, "GET /v1/streams HTTP/1.1\r\nHost: x\r\n"
                                "Authorization: Bearer a\r\nAuthorization: Bearer b\r\n\r\n")
    assert status == 400 and b"'authorization' sent more than once" in reply, reply
    push, h = codec.encode_binary_scan(*victim.next_scan())
    assert len(push) > 65536           # over every other route's body limit
    r = c.post(f"/v1/streams/{victim.sid[:4]}%2F{victim.sid[4:]}/scans", content=push, headers=h)
    refused(r, 404, "%2F")
    assert open_ids(c) == {victim.sid}
    victim.step()


def test_made_up_methods_do_not_grow_the_metrics(server):
    with server.client() as c:
        def series() -> int:
            return sum(line.startswith("ogm_http_request_duration_seconds_count")
                       for line in c.get("/metrics").text.splitlines())

        c.request("BREW", "/v2/health/live")
        series()                           # the GET /metrics itself is one series
        before = series()
        for k in range(50):
            assert c.request(f"BREW{k}", "/v2/health/live").status_code == 405
        assert series() == before
