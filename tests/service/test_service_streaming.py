"""Streaming mode over HTTP: a stream of a rolling-formulation model opens in streaming mode by
default and answers what the in-process runtime answers (in the rolling frame when asked), a
segment model refuses streaming with 409, and PUT's same-settings check covers output_frame."""

from __future__ import annotations

import pytest
from conftest import KITTI_DATE, KITTI_DRIVE
from test_service import assert_same_forecast

from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamConfig, StreamingPredictor
from serving import Server
from tiny_export import tiny_export

N_SCANS = 11


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    return tiny_export(tmp_path_factory), tiny_export(tmp_path_factory, formulation="rolling")


@pytest.fixture(scope="module")
def scans(kitti_root):
    drive = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = drive.poses()
    return [(drive.scan(i)[::20].copy(), poses[i], float(drive.timestamps[i]))
            for i in range(N_SCANS)]


@pytest.fixture(scope="module")
def server(exports, tmp_path_factory):
    seg, roll = exports
    s = Server(tmp_path_factory.mktemp("serve_streaming") / "server.log",
               ["--model-dir", f"seg={seg}", "--model-dir", f"roll={roll}", "--max-wait-s", "60"])
    yield s
    s.stop()


def test_streaming_mode_over_http_is_the_runtimes(server, exports, scans):
    _, roll = exports
    want = StreamingPredictor.from_export_dir(str(roll), config=StreamConfig(output_frame="rolling"), backend="onnxruntime")
    expected = [want.push(*s) for s in scans]
    assert want.mode_name == "streaming"
    with server.client() as c:
        r = c.post("/v1/streams", json={"model": "seg", "mode": "streaming"})
        assert r.status_code == 409 and "formulation" in r.text, r.text
        r = c.post("/v1/streams", json={"model": "roll"})
        assert r.status_code == 201 and r.json()["mode"] == "streaming", r.text
        body = {"model": "roll", "output_frame": "rolling"}
        r = c.put("/v1/streams/car-1", json=body)
        assert r.status_code == 201, r.text
        assert c.put("/v1/streams/car-1", json=body).status_code == 200
        r = c.put("/v1/streams/car-1", json={"model": "roll", "output_frame": "ego"})
        assert r.status_code == 409 and "output_frame" in r.text, r.text
        for (pts, pose, ts), res in zip(scans, expected):
            r = c.post("/v1/streams/car-1/scans", json={
                "timestamp": ts, "pose": {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
                "points": pts.tolist()})
            assert r.status_code == 200, r.text
            doc = r.json()
            assert doc["mode"] == "streaming" and doc["steps"] == res.steps
        assert expected[-1].forecast is not None and expected[-1].forecast.frame == "rolling"
        assert_same_forecast(doc, expected[-1].forecast)
        assert doc["forecast"]["frame"]["kind"] == "rolling"
