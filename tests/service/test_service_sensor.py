"""A stream's sensor setup over HTTP: ``sensor`` in the stream-creation body, and on KServe v2
the ``sensor`` parameter of a sequence start (the same record as a JSON string). A setup the
model's sensor limits accept opens the stream; one outside them is refused (409) naming what
differs (the tiny model, like the shipped ones, accepts only its own setup), a malformed one is a
422; a refused request opens no stream; a stream keeps the setup it began with."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from serving import in_process_client, kitti_scans
from tiny_export import tiny_export, with_metadata

from ogm_infer import StreamingPredictor
from ogm_infer.exported_model import ExportedModel
from ogm_infer.lidar_presets import VLP_16
from ogm_infer.sensor import SensorLimits


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with in_process_client(tiny_export(tmp_path_factory), max_streams=16) as c:
        yield c


def test_the_models_own_setup_opens_a_stream(client):
    r = client.post("/v1/streams", json={"sensor": {"sensor_height": 1.73}})
    assert r.status_code == 201, r.text


@pytest.mark.parametrize("sensor,named", [
    ({"preset": "vlp16"}, "lidar"),
    ({"sensor_height": 1.95}, "sensor_height"),
    ({"extrinsic": {"pitch_deg": 3.0}}, "extrinsic"),
])
def test_a_setup_outside_the_models_limits_is_refused_naming_the_limit(client, sensor, named):
    r = client.post("/v1/streams", json={"sensor": sensor})
    assert r.status_code == 409, r.text
    assert named in r.json()["error"], r.json()


@pytest.mark.parametrize("sensor", [{"preset": "no-such-lidar"}, {"height": 1.9},
                                    {"preset": "vlp16", "ouster_metadata": {}},
                                    {"extrinsic": {"pitch": 3.0}},
                                    {"ouster_metadata": {"config_params": {"lidar_mode": "1024x10"}}}])
def test_a_malformed_setup_is_a_422(client, sensor):
    r = client.post("/v1/streams", json={"sensor": sensor})
    assert r.status_code == 422, r.text
    assert r.json()["error"]


def test_a_stream_keeps_its_setup(client):
    assert client.put("/v1/streams/car-7", json={}).status_code == 201
    r = client.put("/v1/streams/car-7", json={"sensor": {"sensor_height": 1.73}})
    assert r.status_code == 200, r.text
    r = client.put("/v1/streams/car-7", json={"sensor": {"preset": "vlp16"}})
    assert r.status_code == 409 and "sensor differs" in r.json()["error"], r.text


# --- KServe v2: the sensor parameter of a sequence start -----------------------------------------
OUSTER = {"beam_intrinsics": {"beam_altitude_angles": [22.5 - 45.0 * i / 63 for i in range(64)]},
          "config_params": {"lidar_mode": "1024x10"}, "sensor_info": {"prod_line": "OS-1-64"}}


@pytest.fixture(scope="module")
def scans(kitti_root):
    return kitti_scans(kitti_root, 4, 12)


def infer_body(scan, sequence_id: str, **params) -> dict:
    """A KServe v2 JSON inference request for one scan."""
    pts, pose, ts = scan
    return {"inputs": [{"name": "points", "datatype": "FP32", "shape": list(pts.shape),
                        "data": pts.ravel().tolist()},
                       {"name": "pose", "datatype": "FP64", "shape": [3],
                        "data": [pose.x, pose.y, pose.yaw]},
                       {"name": "timestamp", "datatype": "FP64", "shape": [1], "data": [ts]}],
            "parameters": {"sequence_id": sequence_id, **params}}


def infer(client, scan, sid, **params):
    return client.post("/v2/models/tiny/infer", json=infer_body(scan, sid, **params))


def test_v2_the_models_own_setup_as_a_sensor_parameter_opens_the_sequence(client, scans):
    r = infer(client, scans[0], "v2-own", sequence_start=True,
              sensor=json.dumps({"sensor_height": 1.73}))
    assert r.status_code == 200, r.text
    assert client.get("/v1/streams/v2-own").json()["frames_seen"] == 1


@pytest.mark.parametrize("sensor,named", [
    ({"preset": "vlp16"}, "lidar"),
    ({"sensor_height": 1.95}, "sensor_height"),
    ({"ouster_metadata": OUSTER}, "lidar"),
])
def test_v2_a_setup_outside_the_limits_is_a_409_naming_it_and_opens_no_stream(client, scans,
                                                                             sensor, named):
    r = infer(client, scans[0], "v2-outside", sequence_start=True, sensor=json.dumps(sensor))
    assert r.status_code == 409, r.text
    assert named in r.json()["error"], r.json()
    assert client.get("/v1/streams/v2-outside").status_code == 404


@pytest.mark.parametrize("sensor,words", [
    ("{not json", ["parameter 'sensor'", "not valid JSON"]),
    (json.dumps({"height": 1.9}), ["parameter 'sensor'", "height"]),
    (json.dumps({"preset": 16}), ["parameter 'sensor'", "preset"]),
    (json.dumps(["vlp16"]), ["parameter 'sensor'"]),
    (json.dumps({"preset": "no-such-lidar"}), ["no-such-lidar"]),
    (json.dumps({"ouster_metadata": {"config_params": {"lidar_mode": "1024x10"}}}),
     ["beam_altitude_angles"]),
    (json.dumps({"extrinsic": {"pitch": 3.0}}), ["pitch"]),
    ({"preset": "vlp16"}, ["sensor"]),      # an object, not the JSON string KServe carries
])
def test_v2_a_malformed_sensor_parameter_is_a_422_and_opens_no_stream(client, scans, sensor,
                                                                      words):
    r = infer(client, scans[0], "v2-malformed", sequence_start=True, sensor=sensor)
    assert r.status_code == 422, r.text
    assert all(w in r.json()["error"] for w in words), r.json()
    assert client.get("/v1/streams/v2-malformed").status_code == 404


def test_v2_a_sensor_parameter_needs_a_sequence_start_and_a_stream_keeps_its_setup(client, scans):
    assert infer(client, scans[0], "v2-keeps", sequence_start=True).status_code == 200
    r = infer(client, scans[1], "v2-keeps", sensor=json.dumps({"sensor_height": 1.73}))
    assert r.status_code == 422 and "sequence_start=true" in r.json()["error"], r.text
    # Not even a sequence that does not exist yet is opened by it.
    r = infer(client, scans[0], "v2-no-start", sensor=json.dumps({"sensor_height": 1.73}))
    assert r.status_code == 422 and client.get("/v1/streams/v2-no-start").status_code == 404
    # A restart may repeat the setup the stream has, not change it.
    r = infer(client, scans[1], "v2-keeps", sequence_start=True,
              sensor=json.dumps({"sensor_height": 1.73}))
    assert r.status_code == 200 and r.json()["parameters"]["reset"] is True, r.text
    r = infer(client, scans[2], "v2-keeps", sequence_start=True,
              sensor=json.dumps({"preset": "vlp16"}))
    assert r.status_code == 409 and "keeps its setup" in r.json()["error"], r.text
    assert client.get("/v1/streams/v2-keeps").json()["frames_seen"] == 1


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    """The tiny model with sensor limits spanning its own setup and a VLP-16 at 1.9 m."""
    src = tiny_export(tmp_path_factory)
    md = ExportedModel.load(src, backend="onnxruntime").metadata
    own = md.preprocess.sensor_setup()
    limits = SensorLimits.spanning([own, dataclasses.replace(own, lidar=VLP_16,
                                                             sensor_height=1.9)])
    return with_metadata(src, tmp_path_factory.mktemp("sensor_v2") / "export",
                         dataclasses.replace(md, sensor_limits=limits))


def test_v2_a_sequence_runs_with_the_setup_its_start_named(limited, scans):
    model = ExportedModel.load(limited, backend="onnxruntime")
    own = model.preprocess.sensor_setup()
    theirs = dataclasses.replace(own, lidar=VLP_16, sensor_height=1.9)
    control = StreamingPredictor(model, sensor=theirs)
    plain = StreamingPredictor(model)
    sensor = json.dumps({"preset": "vlp16", "sensor_height": 1.9})
    with in_process_client(limited) as c:
        for i, scan in enumerate(scans[:10]):
            r = infer(c, scan, "vlp-car", sequence_start=i == 0, **({"sensor": sensor} if i == 0 else {}))
            assert r.status_code == 200, r.text
            want, other = control.push(*scan), plain.push(*scan)
        doc = r.json()
    assert doc["parameters"]["status"] == "forecast"
    probs = {o["name"]: np.array(o["data"], np.float32) for o in doc["outputs"]}["probs"]
    assert np.array_equal(probs, want.forecast.probs.ravel())
    assert not np.array_equal(probs, other.forecast.probs.ravel())
