"""A KITTI drive through ogm-serve with Triton's stock HTTP client (KServe v2 inference), one
sequence per vehicle:

    ogm-serve &                                   # or: OGM_REPLICAS=2 deploy/serve_behind_nginx.sh
    python examples/triton_client.py [--url 127.0.0.1:8000] [--vehicle truck-7] [--scans 15]

The sequence id is the vehicle's name (the stream id in the caller's namespace), and it is sent
in the ``OGM-Stream`` header too, which a front with several replicas routes by (one server
ignores it). A 404 means the server no longer holds the sequence (it restarted, or the vehicle's
replica was lost): the client starts the sequence again and warms up anew.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from ogm_datasets.kitti import KittiDrive

REPO = Path(__file__).resolve().parents[1]


def inputs(points: np.ndarray, pose, t: float) -> list[httpclient.InferInput]:
    ins = [httpclient.InferInput("points", list(points.shape), "FP32"),
           httpclient.InferInput("pose", [3], "FP64"),
           httpclient.InferInput("timestamp", [1], "FP64")]
    ins[0].set_data_from_numpy(points.astype(np.float32))   # binary tensor extension
    ins[1].set_data_from_numpy(np.array([pose.x, pose.y, pose.yaw]))
    ins[2].set_data_from_numpy(np.array([t]))
    return ins


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="127.0.0.1:8000", help="host:port (no scheme)")
    ap.add_argument("--model", default="default")
    ap.add_argument("--vehicle", default="truck-7", help="sequence id (the stream's name)")
    ap.add_argument("--kitti-root", default=os.environ.get(
        "OGM_KITTI_ROOT", str(REPO.parent / "shared" / "data" / "kitti_raw")))
    ap.add_argument("--scans", type=int, default=15)
    ap.add_argument("--token", default=os.environ.get("OGM_TOKEN"), help="bearer token, if any")
    args = ap.parse_args()

    headers = {"OGM-Stream": args.vehicle}
    if args.token:
        headers["Authorization"] = f"Bearer {args.token}"
    drive = KittiDrive.open(args.kitti_root, "2011_09_26", "0013")
    poses = drive.poses()
    client = httpclient.InferenceServerClient(args.url)
    md = client.get_model_metadata(args.model, headers=headers)
    print(f"model {md['name']} {md['versions'][0]}: inputs "
          f"{[(t['name'], t['datatype'], t['shape']) for t in md['inputs']]}")
    start = True
    for i in range(min(args.scans, drive.num_frames)):
        ins = inputs(drive.scan(i), poses[i], float(drive.timestamps[i]))
        try:
            r = client.infer(args.model, ins, sequence_id=args.vehicle, sequence_start=start,
                             sequence_end=i == args.scans - 1, headers=headers)
        except InferenceServerException as e:
            if e.status() != "404":
                raise
            print(f"scan {i:3d}: {e.message()}; starting the sequence again")
            r = client.infer(args.model, ins, sequence_id=args.vehicle, sequence_start=True,
                             headers=headers)
        start = False
        p = r.get_response()["parameters"]
        probs = r.as_numpy("probs")
        extra = "" if probs is None else (
            f"probs {probs.shape}, p>=0.5 in {int((probs[-1] >= 0.5).sum())} cells at "
            f"+{r.as_numpy('timestamps')[-1] - p['t0_timestamp']:.1f} s")
        print(f"scan {i:3d}: {p['status']:<10} frames_seen {p['frames_seen']:3d}  {extra}")
    client.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
