"""ogm-serve under hostile clients (issue 12), against a real uvicorn process on 127.0.0.1.

Every failure the issue lists has a case here asserting the status, a JSON body naming the
problem, and that the attacked stream's next forecast equals a control stream's: the same scans
pushed into an in-process runtime. The front proxy's limits are in test_service_nginx.py, the
fuzz test in test_service_fuzz.py.
"""

from __future__ import annotations

import json
import re
import select
import socket
import time

import httpx
import numpy as np
import pytest

from ogm_infer.geometry import Pose2D
from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import Server, closed_by_peer, kitti_scans, raw_request, read_reply, rss_mb, status_of
from tiny_export import tiny_export

TOKENS = {"car-a": "token-of-car-a", "car-b": "token-of-car-b"}
BODY_TIMEOUT_S = 1.5
QUOTA = 3
STEP = 4  # every 4th point of a KITTI scan: small bodies, the same code paths


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def scans(kitti_root) -> list[tuple[np.ndarray, Pose2D, float]]:
    return kitti_scans(kitti_root, STEP)


@pytest.fixture(scope="module")
def server(export_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    (d / "tokens").write_text("".join(f"{n}:{t}\n" for n, t in TOKENS.items()))
    s = Server(d / "server.log", ["--model-dir", f"tiny={export_dir}", "--token-file",
                                  str(d / "tokens"), "--max-streams", "8",
                                  "--max-streams-per-principal", str(QUOTA),
                                  "--max-body-bytes", str(4 * 1024 * 1024),
                                  "--body-timeout-s", str(BODY_TIMEOUT_S), "--max-wait-s", "60"])
    yield s
    s.stop()


def client(server: Server, who: str) -> httpx.Client:
    return server.client(headers={"authorization": f"Bearer {TOKENS[who]}"})


class Victim:
    """A stream of car-a under attack, and its control: the same accepted scans pushed into an
    in-process runtime over the same export."""

    def __init__(self, c: httpx.Client, export_dir, scans, warm: int = 10) -> None:
        self.c = c
        self.scans = scans
        r = c.post("/v1/streams", json={})
        assert r.status_code == 201, r.text
        self.sid = r.json()["stream_id"]
        self.url = f"/v1/streams/{self.sid}/scans"
        self.control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
        self.i = 0
        for _ in range(warm):
            self.step()

    def next_scan(self):
        return self.scans[self.i]

    def step(self) -> dict:
        """Push the next scan into both; the forecasts must be identical."""
        scan = self.scans[self.i]
        self.i += 1
        body, headers = codec.encode_binary_scan(*scan)
        r = self.c.post(self.url, content=body, headers={**headers, "accept": codec.BINARY})
        assert r.status_code == 200, r.text
        doc, tensors = codec.decode_binary(r.content, int(r.headers[codec.HEADER_LENGTH]))
        want = self.control.push(*scan)
        assert doc["frames_seen"] == want.frames_seen
        if want.forecast is not None:
            assert doc["status"] == "forecast"
            assert np.array_equal(tensors["probs"], want.forecast.probs)
            assert np.array_equal(tensors["no_evidence"], want.forecast.no_evidence)
        return doc


def refused(r: httpx.Response, status: int, *names: str) -> dict:
    """``r`` is ``status`` with a JSON ``error`` that mentions each of ``names``."""
    assert r.status_code == status, (r.status_code, r.text)
    doc = r.json()
    assert isinstance(doc.get("error"), str), doc
    for n in names:
        assert n in doc["error"], (n, doc["error"])
    return doc


@pytest.fixture(scope="module")
def victim(server, export_dir, scans):
    with client(server, "car-a") as c:
        yield Victim(c, export_dir, scans)


def header_push(header: bytes, points: np.ndarray) -> tuple[bytes, dict[str, str]]:
    """A binary push with a hand-written JSON header."""
    return header + points.astype("<f4").tobytes(), {
        "content-type": codec.BINARY, codec.HEADER_LENGTH: str(len(header))}


def pose_json(p: Pose2D) -> str:
    return json.dumps(codec.pose_dict(p))


# --- bodies that made 500s: now 4xx naming the field, the stream unchanged --------------------------
def test_push_bodies_that_made_500s_are_refused_naming_the_field(victim):
    pts, pose, ts = victim.next_scan()
    big = "1" + "0" * 400           # an integer too large for a float
    digits = "7" * 5000             # past Python's 4300-digit int limit
    row = "[1.0, 2.0, 0.5, 0.1]"
    jpose = pose_json(pose)
    binary = [
        (f'{{"timestamp": {big}, "pose": {jpose}, "num_points": {len(pts)}}}', "$.timestamp"),
        (f'{{"timestamp": {digits}, "pose": {jpose}, "num_points": {len(pts)}}}', "$.timestamp"),
        (f'{{"timestamp": {ts}, "pose": {jpose}, "num_points": {digits}}}', "$.num_points"),
        (f'{{"timestamp": {ts}, "pose": {"[" * 100_000}{"]" * 100_000}, '
         f'"num_points": {len(pts)}}}', "$.pose"),
    ]
    for header, field in binary:
        body, h = header_push(header.encode(), pts)
        refused(victim.c.post(victim.url, content=body, headers=h), 422, field)
    json_cases = [
        (f'{{"timestamp": {big}, "pose": {jpose}, "points": [{row}]}}', "$.timestamp"),
        (f'{{"timestamp": {ts}, "pose": {jpose}, "points": [[{big}, 2, 0.5, 0.1]]}}',
         "$.points[0][0]"),
        (f'{{"timestamp": {digits}, "pose": {jpose}, "points": [{row}]}}', "$.timestamp"),
        (f'{{"timestamp": {ts}, "pose": {jpose}, "points": {"[" * 200_000}{"]" * 200_000}}}',
         "$.points[0][0]"),
    ]
    for doc, field in json_cases:
        r = victim.c.post(victim.url, content=doc.encode(), headers={"content-type": codec.JSON})
        refused(r, 422, field)
    victim.step()


def test_a_refused_push_keeps_the_connection_usable(server, victim):
    pts, pose, ts = victim.next_scan()
    body, h = header_push(f'{{"timestamp": 1{"0" * 400}, "pose": {pose_json(pose)}, '
                          f'"num_points": {len(pts)}}}'.encode(), pts)
    head = (f"POST {victim.url} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKENS['car-a']}\r\n"
            f"Content-Type: {codec.BINARY}\r\n{codec.HEADER_LENGTH}: {h[codec.HEADER_LENGTH]}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n")
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(head.encode() + body)
        reply = read_reply(s)
        assert status_of(reply) == 422 and b"connection: close" not in reply.lower()
        # The same connection serves the next request.
        s.sendall(f"GET /v1/streams/{victim.sid} HTTP/1.1\r\nHost: x\r\n"
                  f"Authorization: Bearer {TOKENS['car-a']}\r\n\r\n".encode())
        assert status_of(read_reply(s)) == 200
    victim.step()


def test_strings_and_booleans_are_not_numbers(victim):
    pts, pose, ts = victim.next_scan()
    jpose = pose_json(pose)
    for points, got in (('[["1.0", "2.0", "0.5", "0.1"]]', "got `str`"),
                        ("[[true, false, 0.5, 0.1]]", "got `bool`")):
        r = victim.c.post(victim.url, headers={"content-type": codec.JSON},
                          content=f'{{"timestamp": {ts}, "pose": {jpose}, "points": {points}}}'.encode())
        refused(r, 422, "$.points[0][0]", got)
    n = len(pts)
    for field, header in (
            ("timestamp", f'{{"timestamp": "12.5", "pose": {jpose}, "num_points": {n}}}'),
            ("timestamp", f'{{"timestamp": true, "pose": {jpose}, "num_points": {n}}}'),
            ("num_points", f'{{"timestamp": {ts}, "pose": {jpose}, "num_points": 1.5}}'),
            ("num_points", f'{{"timestamp": {ts}, "pose": {jpose}, "num_points": -3}}'),
            ("pose.yaw", f'{{"timestamp": {ts}, "pose": {{"x": 1, "y": 2, "yaw": null}}, '
                         f'"num_points": {n}}}'),
            ("reset", f'{{"timestamp": {ts}, "pose": {jpose}, "num_points": {n}, "reset": "yes"}}'),
            ("max_wait_s", f'{{"timestamp": {ts}, "pose": {jpose}, "num_points": {n}, '
                           f'"max_wait_s": 0}}')):
        body, h = header_push(header.encode(), pts)
        refused(victim.c.post(victim.url, content=body, headers=h), 422, f"$.{field}")
    victim.step()


# --- memory: every route has a body limit --------------------------------------------------------
def test_every_route_has_a_body_limit(server, victim):
    before = rss_mb(server.server_pid)
    auth = f"Authorization: Bearer {TOKENS['car-a']}\r\n"
    # 300 MiB declared: refused from the header, before any of it is sent.
    status, reply = raw_request(server.port, f"POST /v1/streams HTTP/1.1\r\nHost: x\r\n{auth}"
                                f"Content-Type: application/json\r\nContent-Length: {300 << 20}\r\n\r\n")
    assert status == 413 and b"limit of 65536 bytes" in reply and b"connection: close" in reply
    # 300 MiB chunked: refused once past the limit; the client stops long before 300 MiB.
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(f"POST /v1/streams HTTP/1.1\r\nHost: x\r\n{auth}Content-Type: application/json"
                  f"\r\nTransfer-Encoding: chunked\r\n\r\n".encode())
        chunk = b"4000\r\n" + b" " * 0x4000 + b"\r\n"
        sent = 0
        # Look for the answer after every 16 KiB, so that the client stops sending once it has
        # come (data the server never read would make its close a reset that loses the answer).
        while sent < (300 << 20) and not select.select([s], [], [], 0.02)[0]:
            s.sendall(chunk)
            sent += 0x4000
        reply = read_reply(s)
    assert status_of(reply) == 413 and b"over this route's limit" in reply
    assert sent < (8 << 20), sent
    # A route that takes no body answers, and closes rather than drain an endless upload.
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(f"GET /v1/streams HTTP/1.1\r\nHost: x\r\n{auth}Transfer-Encoding: chunked\r\n"
                  f"\r\n10\r\n{'x' * 16}\r\n".encode())
        reply = read_reply(s)
        assert status_of(reply) == 200 and b"connection: close" in reply.lower()
        assert closed_by_peer(s, 5)[0]
    assert rss_mb(server.server_pid) - before < 50
    victim.step()


# --- connections: the app's body deadline (without nginx in front) ---------------------------------
def test_a_short_or_trickled_body_gets_408_within_the_deadline(server, victim):
    pts, pose, ts = victim.next_scan()
    body, h = codec.encode_binary_scan(pts, pose, ts)
    head = (f"POST {victim.url} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKENS['car-a']}\r\n"
            f"Content-Type: {codec.BINARY}\r\n{codec.HEADER_LENGTH}: {h[codec.HEADER_LENGTH]}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    for what in ("short", "trickle"):
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            t = time.monotonic()
            s.sendall(head + body[:100])
            if what == "trickle":  # one byte every 50 ms: each read is quick, the body never ends
                s.settimeout(0.05)
                for b in body[100:200]:
                    s.sendall(bytes([b]))
                    try:
                        if s.recv(1, socket.MSG_PEEK):
                            break
                    except socket.timeout:
                        pass
            s.settimeout(10)
            reply = read_reply(s)
            waited = time.monotonic() - t
            assert status_of(reply) == 408 and b"body deadline" in reply, reply[:300]
            assert b"connection: close" in reply.lower()
            assert BODY_TIMEOUT_S - 0.1 < waited < BODY_TIMEOUT_S + 3, waited
            assert closed_by_peer(s, 5)[0]
    victim.step()


def test_a_client_abort_is_counted_as_an_abort(server, victim):
    pts, pose, ts = victim.next_scan()
    body, h = codec.encode_binary_scan(pts, pose, ts)
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall((f"POST {victim.url} HTTP/1.1\r\nHost: x\r\n"
                   f"Authorization: Bearer {TOKENS['car-a']}\r\nContent-Type: {codec.BINARY}\r\n"
                   f"{codec.HEADER_LENGTH}: {h[codec.HEADER_LENGTH]}\r\n"
                   f"Content-Length: {len(body)}\r\n\r\n").encode() + body[:1000])
        time.sleep(0.2)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        m = victim.c.get("/metrics").text
        if "ogm_client_aborts_total 1.0" in m:
            break
        time.sleep(0.1)
    assert "ogm_client_aborts_total 1.0" in m
    assert re.search(r'route="/v1/streams/\{stream_id\}/scans",status="499"', m)
    assert 'status="500"' not in m
    victim.step()


# --- isolation: principals and ownership ---------------------------------------------------------
def test_one_principal_cannot_see_or_touch_anothers_streams(server, victim, scans):
    with client(server, "car-b") as b, server.client() as anon:
        assert anon.get("/v1/streams").status_code == 401
        assert victim.sid not in [s["stream_id"] for s in b.get("/v1/streams").json()]
        assert victim.sid in [s["stream_id"] for s in victim.c.get("/v1/streams").json()]
        unknown = refused(b.get("/v1/streams/0123456789abcdef"), 404)["error"]
        body, h = codec.encode_binary_scan(*victim.next_scan())
        for r in (b.get(f"/v1/streams/{victim.sid}"), b.delete(f"/v1/streams/{victim.sid}"),
                  b.post(victim.url, content=body, headers=h)):
            # Exactly what an unknown id gets: nothing says the stream exists.
            assert refused(r, 404)["error"] == unknown.replace("0123456789abcdef", victim.sid)
        # Each principal has its own quota: car-b filling its own leaves car-a able to create.
        mine = [b.post("/v1/streams", json={}) for _ in range(QUOTA)]
        assert all(r.status_code == 201 for r in mine)
        r = b.post("/v1/streams", json={})
        doc = refused(r, 429, "principal 'car-b'", f"limit of {QUOTA}")
        assert int(r.headers["retry-after"]) >= 1 and doc["retry_after_s"] > 0
        other = victim.c.post("/v1/streams", json={})
        assert other.status_code == 201
        assert victim.c.delete(f"/v1/streams/{other.json()['stream_id']}").status_code == 200
        for r in mine:
            assert b.delete(f"/v1/streams/{r.json()['stream_id']}").status_code == 200
    victim.step()


def test_head_works_on_the_health_routes(server):
    with server.client() as anon:
        for path in ("/v2/health/live", "/v2/health/ready"):
            r = anon.head(path)
            assert r.status_code == 200 and r.content == b"", path


# --- timestamps --------------------------------------------------------------------------------
def test_a_single_late_scan_is_409_and_changes_nothing(victim):
    pts, pose, _ = victim.next_scan()
    last = victim.c.get(f"/v1/streams/{victim.sid}").json()["last_timestamp"]
    for behind, names in ((0.05, ("late or repeated",)), (5.0, ("5.000 s behind", "2 more"))):
        body, h = codec.encode_binary_scan(pts, pose, last - behind)
        refused(victim.c.post(victim.url, content=body, headers=h), 409, *names)
    body, h = codec.encode_binary_scan(pts, pose, 1e300)
    refused(victim.c.post(victim.url, content=body, headers=h), 422, "timestamp", "outside")
    # The scan 5 s behind started no restart count that an ordinary scan would not clear.
    victim.step()
    victim.step()


def test_a_wild_timestamp_does_not_poison_the_stream(server, export_dir, scans):
    with client(server, "car-a") as c:
        v = Victim(c, export_dir, scans, warm=10)
        pts, pose, ts = v.next_scan()
        # A clock that jumps far ahead: accepted (as the runtime restarts after any long gap).
        wild = ts + 1e6
        body, h = codec.encode_binary_scan(pts, pose, wild)
        assert c.post(v.url, content=body, headers=h).json()["reset"] is True
        v.control.push(pts, pose, wild)
        v.i += 1
        # Real scans again: the first ones are refused, then the clock restart is taken.
        for k in range(3):
            pts, pose, ts = v.next_scan()
            v.i += 1
            body, h = codec.encode_binary_scan(pts, pose, ts)
            r = c.post(v.url, content=body, headers=h)
            if k < 2:
                refused(r, 409, f"{2 - k} more scan(s) in a row")
        assert r.status_code == 200, r.text
        assert r.json()["reset"] and "new clock" in r.json()["reset_reason"]
        assert r.json()["frames_seen"] == 1
        v.control.reset()
        v.control.push(pts, pose, ts)
        for _ in range(10):  # the history fills again; forecasts equal the control's
            v.step()
        # An explicit reset onto a relative clock: negative timestamps are fine.
        base = -100.0
        pts, pose, _ = v.next_scan()
        body, h = codec.encode_binary_scan(pts, pose, base, reset=True)
        r = c.post(v.url, content=body, headers=h)
        assert r.status_code == 200 and r.json()["reset"], r.text
        assert r.json()["reset_reason"] == "reset requested by the client"
        v.control.reset()
        v.control.push(pts, pose, base)
        v.i += 1
        v.scans = v.scans[:v.i] + [(p, q, base + 0.1 * (k + 1))
                                   for k, (p, q, _) in enumerate(v.scans[v.i:])]
        for _ in range(10):
            v.step()
        assert c.delete(f"/v1/streams/{v.sid}").status_code == 200


def test_a_push_may_set_its_own_freshness_deadline(victim):
    # A deadline of a microsecond: no scan reaches a worker that fast, so it is observed only.
    pts, pose, ts = victim.next_scan()
    body, h = codec.encode_binary_scan(pts, pose, ts, max_wait_s=1e-6)
    r = victim.c.post(victim.url, content=body, headers=h)
    assert r.status_code == 200 and r.json()["status"] == "stale" and r.json()["forecast"] is None
    victim.control.push(pts, pose, ts)
    victim.i += 1
    assert victim.c.get(f"/v1/streams/{victim.sid}").json()["scans_stale"] == 1
    victim.step()


# --- descriptors running out: one line per period, not a flood -------------------------------------
def test_running_out_of_descriptors_logs_one_line_not_a_flood(export_dir, tmp_path):
    server = Server(tmp_path / "server.log", ["--model-dir", f"tiny={export_dir}"], nofile=128)
    try:
        socks = []
        for _ in range(200):  # more than the server has descriptors for
            s = socket.socket()
            s.settimeout(2)
            try:
                s.connect(("127.0.0.1", server.port))
            except OSError:
                s.close()
                break
            socks.append(s)
        time.sleep(2.5)
        for s in socks:
            s.close()
        deadline = time.monotonic() + 15
        ok = False
        while time.monotonic() < deadline and not ok:
            try:
                ok = httpx.get(server.url + "/v2/health/ready", timeout=1).status_code == 200
            except httpx.TransportError:
                time.sleep(0.2)
        assert ok, "the server did not recover once the connections closed"
    finally:
        server.stop()
    log = server.log.read_text()
    lines = [line for line in log.splitlines() if "out of system resource" in line]
    assert 1 <= len(lines) <= 3, log[-3000:]
    assert "held back" in log or len(lines) == 1
    assert "Traceback" not in log and len(log) < 20_000
    assert "max_connections lowered" in log
