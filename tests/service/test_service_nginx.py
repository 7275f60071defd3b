"""The production front (deploy/nginx/ogm.conf via deploy/serve_behind_nginx.sh): nginx on
127.0.0.1 in front of a real uvicorn process. Each timeout and limit that only the front can
enforce is shown here, with the front's timeouts shortened for the test."""

from __future__ import annotations

import shutil
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from conftest import KITTI_DATE, KITTI_DRIVE
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import Server, closed_by_peer, raw_request, read_reply, status_of
from tiny_export import tiny_export

HEADER_TIMEOUT_S, BODY_TIMEOUT_S, KEEPALIVE_S, LIMIT_CONN, LIMIT_CONN_ADDR = 1, 2, 1, 4, 8
# The app's whole-body deadline, shorter than the front's between-reads one: the app cuts.
APP_BODY_TIMEOUT_S = 1
LINGERING_TIME_S = 2   # deploy/nginx/ogm.conf's lingering_time


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def front(export_dir, tmp_path_factory):
    if shutil.which("nginx") is None and not shutil.which("/usr/sbin/nginx"):
        pytest.fail("nginx is not installed (apt-get install nginx; .ci/run does)")
    s = Server(tmp_path_factory.mktemp("front") / "server.log",
               ["--model-dir", f"tiny={export_dir}", "--max-wait-s", "60",
                "--body-timeout-s", str(APP_BODY_TIMEOUT_S)], front=True,
               front_env={"NGINX_HEADER_TIMEOUT": f"{HEADER_TIMEOUT_S}s",
                          "NGINX_BODY_TIMEOUT": f"{BODY_TIMEOUT_S}s",
                          "NGINX_KEEPALIVE_TIMEOUT": f"{KEEPALIVE_S}s",
                          "NGINX_LIMIT_CONN": str(LIMIT_CONN),
                          "NGINX_LIMIT_CONN_ADDR": str(LIMIT_CONN_ADDR)})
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


def trickle(front: Server, sid: str, token: str | None = None) -> socket.socket:
    """A push whose body has begun and will not end (5000 bytes declared, 100 sent)."""
    s = connect(front)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    s.sendall(f"POST /v1/streams/{sid}/scans HTTP/1.1\r\nHost: x\r\n{auth}Content-Type: "
              f"{codec.BINARY}\r\n{codec.HEADER_LENGTH}: 10\r\nContent-Length: 5000\r\n"
              f"\r\n{'x' * 100}".encode())
    return s


def test_a_stalled_or_trickled_body_is_cut_by_the_apps_body_deadline(front):
    """nginx passes bodies on as they arrive; the app's whole-body deadline cuts them (408),
    also a trickle whose every read comes well within nginx's between-reads timeout."""
    with front.client() as c:
        sid = c.post("/v1/streams", json={}).json()["stream_id"]
        for trickled in (False, True):
            with trickle(front, sid) as s:
                t = time.monotonic()
                s.settimeout(0.3)
                reply = b""
                while trickled and not reply and time.monotonic() - t < 5:
                    s.sendall(b"x")        # a byte every 0.3 s: never BODY_TIMEOUT_S apart
                    try:
                        reply = s.recv(65536)
                    except socket.timeout:
                        pass
                closed, rest = closed_by_peer(s, APP_BODY_TIMEOUT_S + 4)
                reply += rest
                waited = time.monotonic() - t
            assert closed and b" 408 " in reply.split(b"\r\n")[0] and b"body deadline" in reply
            assert APP_BODY_TIMEOUT_S - 0.2 <= waited < APP_BODY_TIMEOUT_S + 1.5, waited
        assert c.get(f"/v1/streams/{sid}").json()["frames_seen"] == 0


def test_a_trickler_holds_its_principals_share_and_no_other_clients(front, export_dir,
                                                                    kitti_root):
    """Requests in progress are limited per principal (its token) and per address: a vehicle
    trickling bodies holds at most LIMIT_CONN connections, for at most the app's body deadline,
    and another principal behind the same address is served meanwhile."""
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    scan = (d.scan(0)[::8].copy(), d.poses()[0], float(d.timestamps[0]))
    with front.client() as c:
        sid = c.post("/v1/streams", json={}).json()["stream_id"]
        held = [trickle(front, sid, "trickler") for _ in range(LIMIT_CONN)]
        try:
            time.sleep(0.2)
            body, h = codec.encode_binary_scan(*scan)
            r = c.post(f"/v1/streams/{sid}/scans", content=body,
                       headers={**h, "authorization": "Bearer trickler"})
            assert r.status_code == 503 and "too many requests in progress" in r.json()["error"]
            r = c.post(f"/v1/streams/{sid}/scans", content=body,
                       headers={**h, "authorization": "Bearer another-vehicle"})
            assert r.status_code == 200 and r.json()["frames_seen"] == 1, r.text
            # The app's body deadline cuts the trickles (408); nginx then drains each for at
            # most its lingering time, even though the trickler keeps its sockets open, and
            # the trickler is served again.
            t = time.monotonic()
            for s in held:
                closed, reply = closed_by_peer(s, APP_BODY_TIMEOUT_S + 4)
                assert closed and b"body deadline" in reply
            body, h = codec.encode_binary_scan(scan[0], scan[1], scan[2] + 0.1)
            while True:
                r = c.post(f"/v1/streams/{sid}/scans", content=body,
                           headers={**h, "authorization": "Bearer trickler"})
                if r.status_code != 503:
                    break
                assert time.monotonic() - t < LINGERING_TIME_S + 1, "the trickler's slots stay held"
                time.sleep(0.1)
            assert r.status_code == 200 and r.json()["frames_seen"] == 2, r.text
        finally:
            for s in held:
                s.close()


def test_a_refusal_before_the_body_is_read_reaches_the_client_through_the_front(front,
                                                                               kitti_root):
    """The app answers a push to an unknown stream before reading its body; it reads and drops
    the rest before answering, so the close does not reset the connection under the answer
    (nginx, passing the body on as it comes, would then answer 502)."""
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    body, h = codec.encode_binary_scan(d.scan(0), d.poses()[0], float(d.timestamps[0]))

    def pushes(_) -> list[int]:
        with front.client() as c:
            return [c.post("/v1/streams/not-open/scans", content=body, headers=h).status_code
                    for _ in range(10)]

    with ThreadPoolExecutor(LIMIT_CONN) as pool:
        statuses = [s for batch in pool.map(pushes, range(LIMIT_CONN)) for s in batch]
    assert statuses == [404] * len(statuses), statuses


@pytest.mark.parametrize("sent,status", [
    (b"GET /v2/hea\x00lth/live HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    (b"GET /v2/health/live%00 HTTP/1.1\r\nHost: x\r\n\r\n", 400),
    (bytes.fromhex("160301012c010001280303") + bytes(64), 400),     # a TLS ClientHello
    (b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n", 400),
    (b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414),
    (b"GET /v2/health/live?" + b"q=1&" * 10_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414),
    (b"POST /v1/streams/a%2Fb/scans HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\n",
     404),
    (b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\nX-Big: " + b"b" * 9000 + b"\r\n\r\n", 431),
], ids=["nul", "pct00", "tls", "h2-preface", "long-path", "long-query", "encoded-slash",
        "big-header"])
def test_request_line_and_head_errors_are_json_from_the_front(front, sent, status):
    with connect(front) as s:
        s.sendall(sent)
        reply = read_reply(s)
    head, _, body = reply.partition(b"\r\n\r\n")
    assert status_of(reply) == status, reply[:300]
    assert b"content-type: application/json" in head.lower() and b"(nginx)" in body, reply[:300]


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
        assert "too many requests in progress" in r.json()["error"]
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
