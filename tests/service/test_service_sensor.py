"""A stream's sensor setup over HTTP: ``sensor`` in the stream-creation body. A setup the model's
sensor limits accept opens the stream; one outside them is refused (409) naming what differs
(the tiny model, like the shipped ones, accepts only its own setup), a malformed one is a 422;
a stream keeps the setup it began with."""

from __future__ import annotations

import pytest
from serving import in_process_client
from tiny_export import tiny_export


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
                                    {"extrinsic": {"pitch": 3.0}}])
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
