"""A seeded, time-bounded fuzz of push bodies against a real uvicorn process on 127.0.0.1.

Random mutations of valid binary and JSON pushes (truncations, byte flips, lying length fields,
deep nesting, numeric extremes, wrong types) go to one stream. Every answer must be a 200 or a
4xx with a JSON ``error``, none may hang, and the stream's state must stay exactly what the
accepted pushes make it: each push the server accepted is parsed here with the same codec and
pushed into an in-process control, and the forecasts must be identical throughout.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest

from conftest import KITTI_DATE, KITTI_DRIVE
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamError, StreamingPredictor
from ogm_service import codec
from serving import Server
from tiny_export import tiny_export

SEED = 12
LENGTH = codec.HEADER_LENGTH.lower()
MAX_CASES = 300
MAX_SECONDS = 30.0
POINTS_PER_SCAN = 600
MAX_POINTS = 5000
EXTREMES = ["1e309", "-1e309", "1" + "0" * 400, "7" * 5000, "NaN", "-Infinity", "1e-400", "-0",
            "9" * 30, "true", "false", "null", '"1.5"', "[]", "{}", "[1.0]", "0.1e", "--1",
            "1" * 20 + ".5", "4294967297"]


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory)


@pytest.fixture(scope="module")
def server(export_dir, tmp_path_factory):
    # rewind_after is out of reach: refused pushes then change nothing, so the control only
    # needs the accepted ones.
    s = Server(tmp_path_factory.mktemp("fuzz") / "server.log",
               ["--model-dir", f"tiny={export_dir}", "--max-points", str(MAX_POINTS),
                "--max-body-bytes", str(1 << 20), "--rewind-after", "1000000",
                "--max-wait-s", "60", "--body-timeout-s", "5"])
    yield s
    s.stop()


def mutate(rng: np.random.Generator, body: bytes, headers: dict[str, str], is_json: bool
           ) -> tuple[bytes, dict[str, str], str]:
    """One random mutation of a valid push; returns the body, headers and what was done."""
    h = {k.lower(): v for k, v in headers.items()}
    kind = rng.choice(["truncate", "flip", "length", "nest", "extreme", "content_type",
                       "duplicate", "splice"])
    n_head = len(body) if is_json else int(h[LENGTH])
    if kind == "truncate":
        body = body[:int(rng.integers(0, len(body)))]
    elif kind == "flip":
        b = bytearray(body)
        # Mostly in the JSON text, where a flip is a parse problem; sometimes in the floats.
        hi = n_head if rng.random() < 0.8 else len(b)
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(0, hi))] = int(rng.integers(0, 256))
        body = bytes(b)
    elif kind == "length":
        if is_json:
            h["content-type"] = codec.BINARY
            h[LENGTH] = str(int(rng.integers(-5, len(body) + 10)))
        else:
            h[LENGTH] = rng.choice([str(n_head + int(rng.integers(-20, 20))), "0",
                                                 "-1", "1e3", "x", "+12", "9" * 40, ""])
    elif kind in ("nest", "extreme", "duplicate", "splice"):
        text = body[:n_head].decode()
        doc = json.loads(text)
        keys = ["timestamp", "pose", "points" if is_json else "num_points"]
        key = str(rng.choice(keys))
        if kind == "nest":
            depth = int(rng.choice([2, 50, 5000, 150_000]))
            value = "[" * depth + json.dumps(doc[key])[:50] + "]" * depth
        elif kind == "extreme":
            value = str(rng.choice(EXTREMES))
        elif kind == "duplicate":
            value = json.dumps(doc[key]) + f', "{key}": ' + str(rng.choice(EXTREMES))
        else:
            value = json.dumps(doc[key]) + ', "unknown": 1'
        if key == "pose" and kind == "extreme" and rng.random() < 0.5:
            sub = str(rng.choice(["x", "y", "yaw"]))
            doc["pose"][sub] = "@@"
            text = json.dumps(doc).replace('"@@"', str(rng.choice(EXTREMES)))
        elif key == "points" and kind == "extreme":
            text = text.replace(json.dumps(doc["points"][0][0]), str(rng.choice(EXTREMES)), 1)
        else:
            doc[key] = "@@"
            text = json.dumps(doc).replace('"@@"', value)
        head = text.encode()
        if not is_json:
            h[LENGTH] = str(len(head))
        body = head + body[n_head:]
    else:
        h["content-type"] = str(rng.choice(["text/plain", "application/json; charset=utf-8",
                                            "application/octet-stream;x=1", "", "*/*"]))
    return body, h, str(kind)


def test_fuzzed_pushes_never_5xx_never_hang_and_never_corrupt_the_stream(server, export_dir,
                                                                         kitti_root):
    rng = np.random.default_rng(SEED)
    d = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = d.poses()
    scans = []
    for i in range(d.num_frames):
        pts = d.scan(i)
        scans.append((pts[rng.choice(len(pts), POINTS_PER_SCAN, replace=False)], poses[i],
                      float(d.timestamps[i])))
    control = StreamingPredictor.from_export_dir(str(export_dir), backend="onnxruntime")
    counts: dict[str, int] = {}
    start = time.monotonic()
    with server.client(timeout=httpx.Timeout(10.0)) as c:
        sid = c.post("/v1/streams", json={}).json()["stream_id"]
        url = f"/v1/streams/{sid}/scans"

        def accepted(r: httpx.Response, body: bytes, headers: dict[str, str]) -> None:
            """Mirror an accepted push into the control, and compare the forecasts."""
            h = httpx.Headers(headers)
            scan = codec.parse_scan(body, h.get("content-type"), h.get(codec.HEADER_LENGTH),
                                    MAX_POINTS, 1e10)
            want = control.push(scan.points, scan.pose, scan.timestamp)
            doc, tensors = codec.decode_binary(r.content, int(r.headers[codec.HEADER_LENGTH]))
            assert doc["frames_seen"] == want.frames_seen and doc["reset"] == want.reset
            if want.forecast is not None:
                assert np.array_equal(tensors["probs"], want.forecast.probs)

        cases = 0
        i = 0
        while cases < MAX_CASES and time.monotonic() - start < MAX_SECONDS:
            pts, pose, ts = scans[i % len(scans)]
            # Timestamps go on increasing across laps of the drive; a lap's pose jump back is
            # refused (409), which is fine: it is one more input.
            ts += (i // len(scans)) * 10.0
            is_json = bool(rng.random() < 0.4)
            if is_json:
                body = json.dumps({"timestamp": ts, "pose": codec.pose_dict(pose),
                                   "points": pts.astype(float).tolist()}).encode()
                headers = {"content-type": codec.JSON}
            else:
                body, headers = codec.encode_binary_scan(pts, pose, ts)
            if rng.random() < 0.75:
                body, headers, kind = mutate(rng, body, headers, is_json)
            else:
                kind = "valid"
            headers = {**headers, "accept": codec.BINARY}
            try:
                r = c.post(url, content=body, headers=headers)
            except httpx.TimeoutException:
                pytest.fail(f"case {cases} ({kind}) hung")
            assert r.status_code < 500, (cases, kind, r.status_code, r.text[:300])
            counts[f"{kind} {r.status_code}"] = counts.get(f"{kind} {r.status_code}", 0) + 1
            if r.status_code == 200:
                accepted(r, body, headers)
                i += 1
            else:
                assert isinstance(r.json().get("error"), str), (kind, r.text[:300])
                if kind == "valid":
                    i += 1
            cases += 1
        # State intact: a last valid scan gives the control's forecast and history length.
        pts, pose, ts = scans[i % len(scans)]
        body, headers = codec.encode_binary_scan(pts, pose, ts + (i // len(scans)) * 10.0)
        r = c.post(url, content=body, headers={**headers, "accept": codec.BINARY})
        if r.status_code == 200:
            accepted(r, body, headers)
        else:  # a lap boundary (pose jump): the control refuses it too
            with pytest.raises(StreamError):
                scan = codec.parse_scan(body, headers["content-type"],
                                        headers[codec.HEADER_LENGTH], MAX_POINTS, 1e10)
                control.push(scan.points, scan.pose, scan.timestamp)
        assert c.get(f"/v1/streams/{sid}").json()["frames_seen"] == control.frames_seen
        m = c.get("/metrics").text
    assert 'status="5' not in m
    assert cases >= 60, f"only {cases} cases in {MAX_SECONDS} s"
    print(f"{cases} cases in {time.monotonic() - start:.1f} s:", dict(sorted(counts.items())))
