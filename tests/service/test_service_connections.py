"""The bare server (``ogm-serve`` without a front, as the Docker image runs it) against idle and
slow connections: the header deadline, the connection cap with health answered past it, and JSON
for the refusals the server writes itself, logged once a minute at most
(ogm_service.connections). Deadlines are 1 s here."""

from __future__ import annotations

import json
import logging
import selectors
import socket
import time

import httpx
import pytest

from ogm_service.connections import INVALID_REQUEST, LogThrottle
from serving import Server, closed_by_peer, raw_request, read_reply, status_of
from tiny_export import tiny_export

DEADLINE_S = 1.0
CAP = 16


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    export = tiny_export(tmp_path_factory)
    s = Server(tmp_path_factory.mktemp("connections") / "server.log",
               ["--model-dir", f"tiny={export}", "--header-timeout-s", str(DEADLINE_S),
                "--body-timeout-s", str(DEADLINE_S), "--keep-alive-timeout-s", "1",
                "--max-connections", str(CAP)])
    yield s
    s.stop()


def connect(server: Server) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=10)


def json_error(reply: bytes) -> str:
    head, _, body = reply.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in head.lower(), reply[:300]
    return json.loads(body)["error"]


def closed(socks: list[socket.socket]) -> list[socket.socket]:
    """The sockets the server has closed by now (readable: nothing else is coming on them)."""
    with selectors.DefaultSelector() as sel:
        for s in socks:
            sel.register(s, selectors.EVENT_READ)
        return [key.fileobj for key, _ in sel.select(0)]


def wait_for(check, within_s: float) -> None:
    deadline = time.monotonic() + within_s
    while not check():
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_a_connection_that_sends_nothing_is_closed_at_the_header_deadline(server):
    with connect(server) as s:
        t = time.monotonic()
        closed, sent = closed_by_peer(s, DEADLINE_S + 3)
        assert closed and sent == b"" and time.monotonic() - t >= DEADLINE_S - 0.1


def test_a_trickled_head_is_answered_408_at_the_header_deadline(server):
    with connect(server) as s:
        t = time.monotonic()
        s.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n")
        s.settimeout(0.05)
        reply = b""
        # A header line every 0.25 s: each read is quick, the head never ends.
        while time.monotonic() - t < DEADLINE_S + 3 and not reply:
            try:
                s.sendall(b"X-Trickle: 1\r\n")
            except OSError:
                break
            try:
                reply = s.recv(65536)
            except socket.timeout:
                time.sleep(0.2)
        waited = time.monotonic() - t
    assert status_of(reply) == 408 and "header deadline" in json_error(reply), reply
    assert DEADLINE_S - 0.1 <= waited < DEADLINE_S + 1.5, waited


def test_the_head_deadline_after_a_keep_alive_answer_starts_at_its_first_byte(server):
    with connect(server) as s:
        s.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status_of(read_reply(s)) == 200
        time.sleep(0.6)                       # idle, within the keep-alive timeout
        s.sendall(b"GET /v2/health/live HTTP/1.1\r\n")
        t = time.monotonic()
        closed, reply = closed_by_peer(s, DEADLINE_S + 3)
        assert closed and status_of(reply) == 408, reply
        assert time.monotonic() - t >= DEADLINE_S - 0.1


def test_an_idle_flood_past_the_cap_leaves_health_and_requests_answered(server):
    idle: list[socket.socket] = []
    worst = 0.0
    start = time.monotonic()
    try:
        with server.client(timeout=5) as c:
            for _ in range(10):               # 200 idle connections, 20 at a time
                idle += [connect(server) for _ in range(20)]
                t = time.monotonic()
                assert c.get("/v2/health/ready").status_code == 200
                worst = max(worst, time.monotonic() - t)
            # A request that is not health is served too: it closed a connection that waited.
            assert c.get("/v1/streams").status_code == 200
        # The server holds at most the cap of them (the client's own is one): it closed the
        # rest as the flood came, not only at their header deadline.
        time.sleep(0.2)
        assert time.monotonic() - start < DEADLINE_S, "too slow a flood to tell"
        assert len(idle) - len(closed(idle)) <= CAP
        assert worst < 0.5, f"health took {worst:.3f} s under the flood"
    finally:
        for s in idle:
            s.close()


def test_with_every_connection_busy_only_health_is_answered_until_the_body_deadline(server):
    busy = []
    try:
        for _ in range(CAP):                  # requests in progress: their bodies trickle
            s = connect(server)
            s.sendall(b"POST /v1/streams HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                      b"\r\nContent-Length: 50\r\n\r\n{")
            busy.append(s)
        time.sleep(0.2)
        status, reply = raw_request(server.port, "GET /v2/health/ready HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 200, reply
        status, reply = raw_request(server.port, "GET /v1/streams HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 503 and "too many connections" in json_error(reply), reply
        assert b"retry-after: 1" in reply.lower() and b"connection: close" in reply.lower()
        # The body deadline ends the busy ones (408), and the server serves everyone again.
        for s in busy:
            closed, got = closed_by_peer(s, DEADLINE_S + 3)
            assert closed and status_of(got) == 408 and "body deadline" in json_error(got)
        wait_for(lambda: httpx.get(server.url + "/v1/streams", timeout=5).status_code == 200, 5)
    finally:
        for s in busy:
            s.close()


@pytest.mark.parametrize("sent,status,says", [
    (b"GET /v2/hea\x00lth/live HTTP/1.1\r\nHost: x\r\n\r\n", 400, "malformed"),
    (b"GET /v2/health/live%00 HTTP/1.1\r\nHost: x\r\n\r\n", 400, "control character"),
    (bytes.fromhex("160301012c010001280303") + bytes(64), 400, "no TLS"),   # a TLS ClientHello
    (b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n", 400, "HTTP/2.0"),
    (b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414, "request line"),
    (b"GET /v2/health/live?" + b"q=1&" * 10_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n", 414,
     "request line"),
    (b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n" + b"X-Big: " + b"b" * 20_000 + b"\r\n\r\n",
     431, "request head"),
], ids=["nul", "pct00", "tls", "h2-preface", "long-path", "long-query", "big-head"])
def test_the_servers_own_refusals_are_json(server, sent, status, says):
    with connect(server) as s:
        s.sendall(sent)
        reply = read_reply(s)
    assert status_of(reply) == status and says in json_error(reply), reply[:300]


def test_an_incomplete_head_over_the_size_limit_is_a_json_431(server):
    with connect(server) as s:
        s.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\nX-Big: " + b"b" * 20_000)
        reply = read_reply(s)
    assert status_of(reply) == 431 and "request head" in json_error(reply), reply[:300]


def test_malformed_requests_are_logged_once_a_minute_and_each_answered_json(tmp_path_factory):
    export = tiny_export(tmp_path_factory)
    log = tmp_path_factory.mktemp("garbage") / "server.log"
    s = Server(log, ["--model-dir", f"tiny={export}"])
    try:
        for _ in range(50):
            with connect(s) as sock:
                sock.sendall(b"GET /v2/hea\x00lth/live HTTP/1.1\r\nHost: x\r\n\r\n")
                reply = read_reply(sock)
            assert status_of(reply) == 400 and "malformed" in json_error(reply), reply[:300]
        # Still serving, and nothing of this in the log but the one line (and, on a machine slow
        # enough that a minute passed, one line with the count of those left out).
        assert httpx.get(s.url + "/v2/health/ready", timeout=5).status_code == 200
    finally:
        s.stop()
    lines = [line for line in log.read_text().splitlines() if INVALID_REQUEST in line]
    assert 1 <= len(lines) <= 2, lines
    assert "not logged" not in lines[0]
    assert all("not logged" in line for line in lines[1:]), lines


def test_the_log_throttle_keeps_one_line_a_minute_and_counts_the_rest(caplog):
    now = [0.0]
    throttle = LogThrottle(60.0, clock=lambda: now[0])
    logger = logging.getLogger("test.throttle")
    with caplog.at_level(logging.WARNING, logger="test.throttle"):
        for t in (0.0, 1.0, 30.0, 59.9, 61.0, 62.0, 200.0):
            now[0] = t
            throttle.warning(logger, INVALID_REQUEST)
    assert [r.getMessage() for r in caplog.records] == [
        INVALID_REQUEST,
        f"{INVALID_REQUEST} (3 more in the 61 s since the last one logged, not logged)",
        f"{INVALID_REQUEST} (1 more in the 139 s since the last one logged, not logged)",
    ]
