"""Helpers for the service tests: ``ogm-serve`` (and its nginx front) as real processes on
127.0.0.1, the app in this process (where a test patches the runtime), and raw HTTP for what
httpx would tidy up (a lying Content-Length, a trickle)."""

from __future__ import annotations

import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from conftest import KITTI_DATE, KITTI_DRIVE, REPO
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor
from ogm_service import codec

# Loaded in the server process before anything else: the service must run without torch.
NO_TORCH = "import sys; sys.modules['torch'] = None; from ogm_service.cli import main; sys.exit(main())"


def in_process_client(export_dir: Path, **settings):
    """A test client of the app in this process serving ``export_dir`` as model ``tiny``; use it
    as a context manager (the models load on entry)."""
    from fastapi.testclient import TestClient

    from ogm_service import ModelSource, ServiceSettings, create_app

    # onnxruntime fp32 like the tests' controls, unless a test names another backend.
    settings = {"backend": "onnxruntime", **settings}
    app = create_app(ServiceSettings(models=(ModelSource("tiny", str(export_dir)),), **settings))
    return TestClient(app)


def kitti_scans(kitti_root, step: int, count: int | None = None) -> list:
    """The real sample's first ``count`` scans (all by default), every ``step``-th point of each
    (small bodies, the same code paths), as ``(points, pose, timestamp)`` pushes."""
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = d.poses()
    n = d.num_frames if count is None else count
    return [(d.scan(i)[::step].copy(), poses[i], float(d.timestamps[i])) for i in range(n)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_ports(n: int) -> int:
    """The first of ``n`` consecutive free ports (replica i of a fleet listens on first + i)."""
    for _ in range(100):
        first = free_port()
        try:
            socks = []
            for p in range(first, first + n):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free ports")


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for {pid}")


class Server:
    """``ogm-serve`` in a subprocess with torch made unimportable. ``nofile``: a descriptor
    limit (soft and hard) for the server process. ``front``: run it behind nginx through
    ``deploy/serve_behind_nginx.sh`` (``url`` is then nginx's), with ``front_env`` for it, and
    ``replicas`` ogm-serve processes behind it on ``upstream_port`` + i."""

    def __init__(self, log: Path, args: list[str], env: dict[str, str] | None = None,
                 nofile: int | None = None, front: bool = False,
                 front_env: dict[str, str] | None = None, replicas: int = 1) -> None:
        self.port = free_port()
        self.upstream_port = free_ports(replicas) if front else self.port
        self.replicas = replicas
        self.args = args
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("OGM_")}
        # The tests compare the server's forecasts with an onnxruntime fp32 control; "auto"
        # would pick OpenVINO bf16 on a CPU with bf16.
        full_env["OGM_BACKEND"] = "onnxruntime"
        full_env.update(env or {})
        serve = [sys.executable, "-c", NO_TORCH]
        if front:
            self.run_dir = log.parent / "nginx"
            full_env.update({"NGINX_LISTEN": f"127.0.0.1:{self.port}",
                             "OGM_PORT": str(self.upstream_port), "RUN_DIR": str(self.run_dir),
                             "OGM_REPLICAS": str(replicas),
                             **(front_env or {})})
            # The script word-splits OGM_SERVE; a -c program with spaces needs a wrapper file.
            wrapper = log.parent / "ogm-serve-no-torch"
            wrapper.write_text(f"#!/bin/sh\nexec {sys.executable} -c \"{NO_TORCH}\" \"$@\"\n")
            wrapper.chmod(0o755)
            full_env["OGM_SERVE"] = str(wrapper)
            cmd = ["bash", str(REPO / "deploy" / "serve_behind_nginx.sh"), "--log-level",
                   "warning", *args]
        else:
            cmd = [*serve, "--port", str(self.port), "--log-level", "warning", *args]
        limit = None if nofile is None else (lambda: resource.setrlimit(
            resource.RLIMIT_NOFILE, (nofile, nofile)))
        with open(log, "wb") as f:
            # A session of its own, so that stop() ends the script and both its children.
            self.proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=full_env,
                                         cwd=REPO, preexec_fn=limit, start_new_session=True)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ogm-serve exited with {self.proc.returncode}:\n{log.read_text()}")
            try:
                if httpx.get(self.url + "/v2/health/ready", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"ogm-serve not ready after 60 s:\n{log.read_text()}")

    @property
    def server_pid(self) -> int:
        """The ogm-serve process itself (with a front, the script's child)."""
        if self.upstream_port == self.port:
            return self.proc.pid
        out = subprocess.run(["pgrep", "-f", "-P", str(self.proc.pid), "ogm_service.cli"],
                             capture_output=True, text=True).stdout.split()
        return int(out[0])

    def replica_url(self, i: int) -> str:
        return f"http://127.0.0.1:{self.upstream_port + i}"

    def replica_pid(self, i: int) -> int:
        """The ogm-serve process of replica ``i``, a child of the front's script."""
        want = f"--port\0{self.upstream_port + i}\0".encode()
        for proc in Path("/proc").glob("[0-9]*"):
            try:
                ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
                if ppid == self.proc.pid and want in (proc / "cmdline").read_bytes():
                    return int(proc.name)
            except (OSError, ValueError, IndexError):
                continue
        raise RuntimeError(f"no replica {i} (port {self.upstream_port + i}) under {self.proc.pid}")

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, **{"timeout": 30, **kw})

    def stop(self) -> None:
        try:
            os.killpg(self.proc.pid, 15)
        except ProcessLookupError:
            return
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()


def read_reply(s: socket.socket) -> bytes:
    """One HTTP answer with a Content-Length body, or what came before the peer closed."""
    reply = b""
    while True:
        head, sep, rest = reply.partition(b"\r\n\r\n")
        if sep:
            length = [int(line.split(b":")[1]) for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")]
            if length and len(rest) >= length[0]:
                return reply
        chunk = s.recv(65536)
        if not chunk:
            return reply
        reply += chunk


def status_of(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1])


def raw_request(port: int, head: str, body: bytes = b"") -> tuple[int, bytes]:
    """Send bytes as they are (httpx would fix a lying Content-Length); the status and reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head.encode() + body)
        reply = read_reply(s)
    return status_of(reply), reply


def closed_by_peer(s: socket.socket, within_s: float) -> tuple[bool, bytes]:
    """Wait up to ``within_s`` for the peer to close; whether it did, and what it sent first."""
    s.settimeout(0.2)
    got = b""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            chunk = s.recv(65536)
        except socket.timeout:
            continue
        except ConnectionResetError:
            return True, got
        if not chunk:
            return True, got
        got += chunk
    return False, got


class Victim:
    """A stream under attack, opened by ``c``, and its control: the same accepted scans pushed
    into an in-process runtime over the same export."""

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
