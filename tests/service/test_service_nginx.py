"""The production front (deploy/nginx/ogm.conf via scripts/serve_behind_nginx.sh): nginx on
127.0.0.1 in front of a real uvicorn process. Each timeout and limit that only the front can
enforce is shown here, with the front's timeouts shortened for the test."""

from __future__ import annotations

import shutil
import socket
import time

import httpx
import numpy as np
import pytest

from conftest import KITTI_DATE, KITTI_DRIVE
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import Server, closed_by_peer, raw_request
from tiny_export import tiny_export

HEADER_TIMEOUT_S, BODY_TIMEOUT_S, KEEPALIVE_S, LIMIT_CONN = 1, 2, 1, 4


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def front(export_dir, tmp_path_factory):
    if shutil.which("nginx") is None and not shutil.which("/usr/sbin/nginx"):
        pytest.fail("nginx is not installed (apt-get install nginx; .ci/run does)")
    s = Server(tmp_path_factory.mktemp("front") / "server.log",
               ["--model-dir", f"tiny={export_dir}", "--max-wait-s", "60"], front=True,
               front_env={"NGINX_HEADER_TIMEOUT": f"{HEADER_TIMEOUT_S}s",
                          "NGINX_BODY_TIMEOUT": f"{BODY_TIMEOUT_S}s",
                          "NGINX_KEEPALIVE_TIMEOUT": f"{KEEPALIVE_S}s",
                          "NGINX_LIMIT_CONN": str(LIMIT_CONN)})
    yield s
    s.stop()


def connect(front: Server) -> socket.socket:
    return socket.create_connection(("127.0.0.1", front.port), timeout=10)


def test_forecasts_pass_through_the_front(front, export_dir, kitti_root):
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = d.poses()
    scans = [(d.scan(i)[::4].copy(), poses[i], float(d.timestamps[i])) for i in range(11)]
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    with front.client() as c:
        assert c.head("/v2/health/ready").status_code == 200
        sid = c.post("/v1/streams", json={}).json()["stream_id"]
        for scan in scans:
            body, h = codec.encode_binary_scan(*scan)
            r = c.post(f"/v1/streams/{sid}/scans", content=body, headers={**h, "accept": codec.BINARY})
            assert r.status_code == 200, r.text
            want = control.push(*scan)
        doc, tensors = codec.decode_binary(r.content, int(r.headers[codec.HEADER_LENGTH]))
        assert doc["status"] == "forecast" and np.array_equal(tensors["probs"], want.forecast.probs)
        assert r.headers["server"] == "nginx"


def test_the_front_times_out_slow_request_heads(front):
    for sent in (b"", b"POST /v1/streams HTTP/1.1\r\nHost: x\r\n"):  # idle; headers never end
        with connect(front) as s:
            t = time.monotonic()
            s.sendall(sent)
            closed, _ = closed_by_peer(s, HEADER_TIMEOUT_S + 4)
            assert closed and time.monotonic() - t >= HEADER_TIMEOUT_S - 0.2


def push_requests(c: httpx.Client) -> float:
    """Push requests the app has answered, by its own metrics."""
    return sum(float(line.rsplit(" ", 1)[1]) for line in c.get("/metrics").text.splitlines()
               if line.startswith("ogm_http_request_duration_seconds_count")
               and 'route="/v1/streams/{stream_id}/scans"' in line)


def test_the_front_times_out_a_stalled_body_before_the_app_sees_it(front):
    with front.client() as c:
        sid = c.post("/v1/streams", json={}).json()["stream_id"]
        before = push_requests(c)
        with connect(front) as s:
            t = time.monotonic()
            s.sendall(f"POST /v1/streams/{sid}/scans HTTP/1.1\r\nHost: x\r\nContent-Type: "
                      f"{codec.BINARY}\r\n{codec.HEADER_LENGTH}: 10\r\nContent-Length: 5000\r\n"
                      f"\r\n{'x' * 100}".encode())
            closed, _ = closed_by_peer(s, BODY_TIMEOUT_S + 4)
            assert closed and time.monotonic() - t >= BODY_TIMEOUT_S - 0.2
        # nginx reads bodies in full before passing a request on: the app never saw this one.
        assert push_requests(c) == before
        assert c.get(f"/v1/streams/{sid}").json()["frames_seen"] == 0


def test_the_front_refuses_large_bodies_per_route(front):
    status, reply = raw_request(front.port, "POST /v1/streams/x/scans HTTP/1.1\r\nHost: x\r\n"
                                f"Content-Length: {17 << 20}\r\n\r\n")
    assert status == 413 and b'"error"' in reply and b"(nginx)" in reply
    status, reply = raw_request(front.port, "POST /v1/streams HTTP/1.1\r\nHost: x\r\n"
                                "Content-Type: application/json\r\nContent-Length: 100000\r\n\r\n")
    assert status == 413 and b"route's limit" in reply


def test_the_front_caps_connections_per_client_but_not_health_probes(front):
    held = []
    c = front.client(timeout=5)
    try:
        for _ in range(LIMIT_CONN):  # requests in progress: their bodies are still coming
            s = connect(front)
            s.sendall(b"POST /v1/streams HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                      b"\r\nContent-Length: 50\r\n\r\n{")
            held.append(s)
        time.sleep(0.2)
        r = c.get("/v1/streams")
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert "too many connections" in r.json()["error"]
        assert c.get("/v2/health/ready").status_code == 200
        for s in held:
            s.close()
        deadline = time.monotonic() + 5
        while c.get("/v1/streams").status_code != 200:
            assert time.monotonic() < deadline, "the cap did not clear"
            time.sleep(0.1)
    finally:
        c.close()
        for s in held:
            s.close()


def test_the_front_closes_idle_keep_alive_connections(front):
    with connect(front) as s:
        s.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
        time.sleep(0.1)
        assert s.recv(65536).startswith(b"HTTP/1.1 200")
        t = time.monotonic()
        closed, _ = closed_by_peer(s, KEEPALIVE_S + 4)
        assert closed and time.monotonic() - t >= KEEPALIVE_S - 0.2


def test_hundreds_of_idle_connections_do_not_starve_health(front):
    idle = [connect(front) for _ in range(300)]
    try:
        with front.client(timeout=5) as c:
            t = time.monotonic()
            assert c.get("/v2/health/ready").status_code == 200
            assert time.monotonic() - t < 2
        # ... and the front drops them once the header timeout has passed.
        time.sleep(HEADER_TIMEOUT_S + 1.5)
        assert all(closed_by_peer(s, 0.5)[0] for s in idle[:20])
    finally:
        for s in idle:
            s.close()
