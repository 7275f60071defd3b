"""Several ogm-serve replicas behind the nginx front: deploy/serve_behind_nginx.sh
with OGM_REPLICAS=2, each stream routed by its id (``hash ... consistent``).

Eight vehicles drive; one replica is killed mid-drive. Its vehicles get 404 for their streams
(the next replica in the ring does not hold them), open them again and warm up anew; the other
vehicles' forecasts stay equal, cell for cell, to their in-process controls throughout. When
the replica is started again its vehicles hash back and lose their state a second time: the cost
the README's rolling-update procedure (new replicas beside the old, one nginx reload) keeps to
one move, as the last test but one shows. Two cores prove correctness here, not scaling."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import tritonclient.http as httpclient

from ogm_infer import StreamingPredictor
from ogm_service import codec
from serving import NO_TORCH, Server, free_ports, kitti_scans
from tiny_export import tiny_export

N_VEHICLES = 8
FAIL_TIMEOUT_S = 1
STEP = 8  # every 8th point of a KITTI scan: small bodies, the same code paths


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def scans(kitti_root):
    return kitti_scans(kitti_root, STEP, 40)


@pytest.fixture(scope="module")
def fleet(export_dir, tmp_path_factory):
    if shutil.which("nginx") is None and not shutil.which("/usr/sbin/nginx"):
        pytest.fail("nginx is not installed (apt-get install nginx; .ci/run does)")
    s = Server(tmp_path_factory.mktemp("fleet") / "server.log",
               # onnxruntime like the controls, also for the replicas started by hand below.
               ["--model-dir", f"tiny={export_dir}", "--max-wait-s", "60",
                "--max-streams-per-principal", "32", "--backend", "onnxruntime"], front=True,
               replicas=2, front_env={"NGINX_FAIL_TIMEOUT": f"{FAIL_TIMEOUT_S}s"})
    for i in range(2):
        wait_ready(s.replica_url(i))
    yield s
    s.stop()


def wait_ready(url: str, within_s: float = 60) -> None:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/v2/health/ready", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"{url} not ready after {within_s} s")


def held_by(fleet: Server, i: int) -> set[str]:
    """The streams replica ``i`` holds, asked directly rather than through the front."""
    return {s["stream_id"] for s in httpx.get(fleet.replica_url(i) + "/v1/streams").json()}


class Vehicle:
    """A car's client as the README describes it: PUT its stream, push scans, and on 404 (the
    stream is gone: its replica was lost or came back) PUT again and go on with the next scan.
    ``control`` is an in-process runtime fed what the server's stream was fed since it opened."""

    def __init__(self, name: str, export_dir, scans) -> None:
        self.name, self.export_dir, self.scans = name, export_dir, scans
        self.restarts = 0
        self.open_control()

    def open_control(self) -> None:
        self.control = StreamingPredictor.from_export_dir(str(self.export_dir),
                                                          backend="onnxruntime")

    def push(self, c: httpx.Client, scan) -> str:
        body, h = codec.encode_binary_scan(*scan)
        url = f"/v1/streams/{self.name}/scans"
        r = c.post(url, content=body, headers={**h, "accept": codec.BINARY})
        if r.status_code == 404:
            assert "no stream" in r.json()["error"]
            assert c.put(f"/v1/streams/{self.name}", json={}).status_code == 201
            self.restarts += 1
            self.open_control()
            r = c.post(url, content=body, headers={**h, "accept": codec.BINARY})
        assert r.status_code == 200, r.text
        doc, tensors = codec.decode_binary(r.content, int(r.headers[codec.HEADER_LENGTH]))
        want = self.control.push(*scan)
        if want.forecast is None:
            assert doc["status"] == "warming_up"
        else:
            assert doc["status"] == "forecast"
            assert np.array_equal(tensors["probs"], want.forecast.probs)
            assert np.array_equal(tensors["no_evidence"], want.forecast.no_evidence)
        return doc["status"]


def open_fleet(c: httpx.Client, fleet: Server, prefix: str, export_dir, scans) -> list[Vehicle]:
    """Eight vehicles, at least two on each replica. Where an id lands depends on the replicas'
    addresses (free ports, new each run), so 16 candidates are opened and 8 kept."""
    names = [f"{prefix}-{k}" for k in range(2 * N_VEHICLES)]
    # The tests share one nginx: a connection error in an earlier test marks a replica failed
    # for FAIL_TIMEOUT_S, and meanwhile the hash sends its ids to the other replica.
    time.sleep(FAIL_TIMEOUT_S + 0.2)
    for n in names:
        assert c.put(f"/v1/streams/{n}", json={}).status_code == 201
    on = [held_by(fleet, i) for i in range(2)]
    assert on[0] | on[1] == set(names) and not on[0] & on[1]
    keep = sorted(on[0])[:N_VEHICLES // 2]
    keep += sorted(on[1])[:N_VEHICLES - len(keep)]
    keep += sorted(on[0])[N_VEHICLES // 2:][:N_VEHICLES - len(keep)]
    assert len(keep) == N_VEHICLES and min(len(on[0] & set(keep)), len(on[1] & set(keep))) >= 2
    for n in set(names) - set(keep):
        assert c.delete(f"/v1/streams/{n}").status_code == 200
    return [Vehicle(n, export_dir, scans) for n in sorted(keep)]


def drive(c, cars, scans, frames) -> dict[str, list[str]]:
    """One round per frame: each car pushes its scan (car k is k frames ahead of car 0)."""
    out = {v.name: [] for v in cars}
    for f in frames:
        for k, v in enumerate(cars):
            out[v.name].append(v.push(c, scans[f + k]))
    return out


def test_the_front_refuses_what_it_cannot_route(fleet):
    with fleet.client() as c:
        r = c.post("/v1/streams", json={})
        assert r.status_code == 400 and "PUT /v1/streams/{id}" in r.json()["error"]
        r = c.post("/v2/models/tiny/infer", json={"inputs": []})
        assert r.status_code == 400 and "OGM-Stream" in r.json()["error"]


def test_triton_sequences_route_by_the_header(fleet, export_dir, scans):
    client = httpclient.InferenceServerClient(fleet.url.removeprefix("http://"))
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    try:
        for i, (points, pose, t) in enumerate(scans[:11]):
            ins = [httpclient.InferInput("points", list(points.shape), "FP32"),
                   httpclient.InferInput("pose", [3], "FP64"),
                   httpclient.InferInput("timestamp", [1], "FP64")]
            ins[0].set_data_from_numpy(points)
            ins[1].set_data_from_numpy(np.array([pose.x, pose.y, pose.yaw]))
            ins[2].set_data_from_numpy(np.array([t]))
            r = client.infer("tiny", ins, sequence_id="truck-v2", sequence_start=i == 0,
                             sequence_end=i == 10, headers={"OGM-Stream": "truck-v2"})
            want = control.push(points, pose, t)
            if i == 9:  # every request reached the one replica that holds the sequence
                assert sum("truck-v2" in held_by(fleet, k) for k in range(2)) == 1
        assert np.array_equal(r.as_numpy("probs"), want.forecast.probs)
        assert not any("truck-v2" in held_by(fleet, k) for k in range(2))
    finally:
        client.close()


def test_a_rolling_update_by_one_reload_moves_each_vehicle_once(fleet, export_dir, scans):
    """The README's procedure: the new replicas start beside the old, the rendered config's
    server lines are pointed at them, nginx reloads. Each vehicle gets one 404, warms up once on
    its new replica, and then forecasts as its control does."""
    conf = fleet.run_dir / "nginx.conf"
    before = conf.read_text()
    new = free_ports(2)
    news = []
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"

    def reload(text: str) -> None:
        conf.write_text(text)
        subprocess.run([nginx, "-p", str(fleet.run_dir), "-c", str(conf), "-e",
                        str(fleet.run_dir / "error.log"), "-s", "reload"], check=True)

    with fleet.client() as c:
        vans = open_fleet(c, fleet, "van", export_dir, scans)
        try:
            drive(c, vans, scans, range(0, 3))
            for i in range(2):
                news.append(subprocess.Popen(
                    [sys.executable, "-c", NO_TORCH, "--host", "127.0.0.1", "--port",
                     str(new + i), "--log-level", "warning", *fleet.args],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            for i in range(2):
                wait_ready(f"http://127.0.0.1:{new + i}")
            text = before
            for i in range(2):
                text = text.replace(f"127.0.0.1:{fleet.upstream_port + i} ", f"127.0.0.1:{new + i} ")
            assert text != before
            reload(text)
            # The reload is a signal: wait until nginx's new workers answer (the new replicas
            # hold none of the vans' streams yet).
            # An old worker closes its idle keep-alive connection as it exits, so a poll can
            # meet a closed socket: a GET is idempotent, and a client retries it on a new one.
            deadline = time.monotonic() + 10
            while True:
                try:
                    if c.get(f"/v1/streams/{vans[0].name}").status_code == 404:
                        break
                except httpx.TransportError:
                    pass
                assert time.monotonic() < deadline, "nginx did not reload"
                time.sleep(0.1)
            status = drive(c, vans, scans, range(3, 14))
            for v in vans:
                assert v.restarts == 1
                assert status[v.name] == ["warming_up"] * 9 + ["forecast"] * 2
            on_new = [{s["stream_id"] for s in httpx.get(f"http://127.0.0.1:{new + i}/v1/streams").json()}
                      for i in range(2)]
            assert on_new[0] | on_new[1] == {v.name for v in vans}
        finally:
            reload(before)
            for p in news:
                p.terminate()
                p.wait(10)
            # The old replicas' copies (what stopping them would have dropped).
            for i in range(2):
                for sid in held_by(fleet, i):
                    httpx.delete(f"{fleet.replica_url(i)}/v1/streams/{sid}")
        deadline = time.monotonic() + 10
        while True:  # back on the old replicas before the next test
            try:
                if c.put("/v1/streams/probe", json={}).status_code == 201:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "nginx did not reload back"
            time.sleep(0.1)
        assert c.delete("/v1/streams/probe").status_code == 200


# Last: it leaves replica 0 down.
def test_losing_and_restarting_a_replica_moves_only_its_streams(fleet, export_dir, scans):
    replacement = None
    with fleet.client() as c:
        cars = open_fleet(c, fleet, "car", export_dir, scans)
        everyone = {v.name for v in cars}
        on = [held_by(fleet, i) for i in range(2)]
        lost = [v for v in cars if v.name in on[0]]
        kept = [v for v in cars if v.name in on[1]]

        status = drive(c, cars, scans, range(0, 11))
        assert all(s[-2:] == ["forecast"] * 2 for s in status.values())

        # Replica 0 dies between two rounds (no request in flight).
        fleet_pid = fleet.replica_pid(0)
        subprocess.run(["kill", "-9", str(fleet_pid)], check=True)
        time.sleep(0.5)
        try:
            status = drive(c, cars, scans, range(11, 22))
            for v in lost:  # restarted once, warmed up again from scratch, then forecast
                assert v.restarts == 1
                assert status[v.name][:9] == ["warming_up"] * 9 and status[v.name][9:] == ["forecast"] * 2
            for v in kept:  # never noticed: every forecast is the control's, cell for cell
                assert v.restarts == 0 and status[v.name] == ["forecast"] * 11
            assert held_by(fleet, 1) == everyone

            # Replica 0 comes back on its port (what a supervisor would do) ...
            replacement = subprocess.Popen(
                [sys.executable, "-c", NO_TORCH, "--host", "127.0.0.1", "--port",
                 str(fleet.upstream_port), "--log-level", "warning", *fleet.args],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wait_ready(fleet.replica_url(0))
            time.sleep(FAIL_TIMEOUT_S + 0.5)   # ... and nginx tries it again
            status = drive(c, cars, scans, range(22, 25))
            for v in lost:  # hashed back: their state lost a second time
                assert v.restarts == 2 and status[v.name] == ["warming_up"] * 3
            for v in kept:
                assert v.restarts == 0 and status[v.name] == ["forecast"] * 3
            assert held_by(fleet, 0) == {v.name for v in lost}
            # Their copies on replica 1 are orphans now (no request routes there): they hold
            # memory and count towards the principal's quota until their idle TTL closes them.
            assert held_by(fleet, 1) == everyone
            for v in cars:
                assert c.delete(f"/v1/streams/{v.name}").status_code == 200
        finally:
            if replacement is not None:
                replacement.terminate()
                replacement.wait(10)
