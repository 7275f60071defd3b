"""A fault of ours is a 500 with a JSON error body and its traceback in the log, never a 4xx; the
runtime's typed client errors stay 4xx. The runtime is patched in this process to fail."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from ogm_infer.errors import ConfigMismatch, InvalidScan
from ogm_infer.geometry import Pose2D
from ogm_infer import NonMonotonicTimestamp, PoseJump, StreamingPredictor
from ogm_service import codec
from serving import in_process_client
from tiny_export import tiny_export


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture
def client(export_dir):
    with in_process_client(export_dir, max_wait_s=60.0) as c:
        yield c


def scan(i: int) -> tuple[bytes, dict[str, str]]:
    points = np.random.default_rng(i).uniform(-20, 20, size=(500, 4)).astype(np.float32)
    return codec.encode_binary_scan(points, Pose2D(0.1 * i, 0.0, 0.0), 100.0 + 0.1 * i)


def raising(exc: BaseException):
    def fail(*args, **kwargs):
        raise exc
    return fail


@pytest.mark.parametrize("bug", [ValueError("boom in the runtime"),
                                 RuntimeError("boom in the runtime"),
                                 KeyError("boom in the runtime")])
def test_a_runtime_fault_in_a_push_is_a_500_with_its_traceback_logged(client, monkeypatch,
                                                                      caplog, bug):
    sid = client.post("/v1/streams", json={}).json()["stream_id"]
    assert client.post(f"/v1/streams/{sid}/scans", content=scan(0)[0],
                       headers=scan(0)[1]).status_code == 200
    monkeypatch.setattr(StreamingPredictor, "push", raising(bug))
    with caplog.at_level(logging.ERROR, logger="ogm_service"):
        r = client.post(f"/v1/streams/{sid}/scans", content=scan(1)[0], headers=scan(1)[1])
    assert r.status_code == 500, r.text
    assert r.headers["content-type"] == "application/json"
    assert set(r.json()) == {"error"} and "internal error" in r.json()["error"]
    assert "boom in the runtime" not in r.text  # the cause is in the log, not the answer
    logged = [rec for rec in caplog.records if rec.exc_info is not None]
    assert len(logged) == 1 and logged[0].exc_info[1] is bug
    assert "Traceback" in caplog.text and "boom in the runtime" in caplog.text
    assert 'ogm_rejected_requests_total{reason="internal"} 1.0' in client.get("/metrics").text


def test_a_runtime_fault_opening_a_stream_is_a_500_and_frees_its_slot(client, monkeypatch,
                                                                     caplog):
    monkeypatch.setattr(StreamingPredictor, "new_stream", raising(ValueError("boom")))
    with caplog.at_level(logging.ERROR, logger="ogm_service"):
        r = client.post("/v1/streams", json={})
        assert r.status_code == 500 and set(r.json()) == {"error"}, r.text
        r = client.put("/v1/streams/truck-1", json={})
        assert r.status_code == 500 and set(r.json()) == {"error"}, r.text
    assert caplog.text.count("Traceback") == 2
    monkeypatch.undo()
    assert client.get("/v1/streams").json() == []
    assert client.post("/v1/streams", json={}).status_code == 201


@pytest.mark.parametrize("error,status", [
    (PoseJump("pose moved 500 m"), 409),
    (NonMonotonicTimestamp("timestamp not after the last one"), 409),
    (InvalidScan("a scan must hold at least one point"), 422)])
def test_the_runtimes_client_errors_stay_4xx(client, monkeypatch, caplog, error, status):
    sid = client.post("/v1/streams", json={}).json()["stream_id"]
    monkeypatch.setattr(StreamingPredictor, "push", raising(error))
    with caplog.at_level(logging.ERROR, logger="ogm_service"):
        r = client.post(f"/v1/streams/{sid}/scans", content=scan(0)[0], headers=scan(0)[1])
    assert r.status_code == status, r.text
    assert set(r.json()) == {"error"}
    assert r.json()["error"].startswith(f"{type(error).__name__}: {error}")
    assert "Traceback" not in caplog.text


def test_a_mode_the_model_was_not_trained_for_stays_409(client, monkeypatch):
    monkeypatch.setattr(StreamingPredictor, "new_stream",
                        raising(ConfigMismatch("this model was trained in the segment formulation")))
    r = client.post("/v1/streams", json={})
    assert r.status_code == 409 and "segment formulation" in r.json()["error"], r.text
