"""Per-push latency of one stream fed at a sensor's rate, as a planner process would see it.

    ogm-bench stream --model realtime --hz 20 --passes 4
    ogm-bench stream --model realtime --hz 0       # back to back
    ogm-bench stream --model realtime --hz 20 --forecast-every 2

Scans of the real KITTI sample (64 scans; the drive is replayed ``--passes`` times, each pass a
reset stream) are pushed at ``--hz``: each push starts at its scan's slot, so whatever the
stream runs after a push returns (a re-anchor on its worker) has the time until the next scan,
as on a car. ``--hz 0`` pushes back to back, which is what ``ogm-predict`` does and leaves no
such time. Prints p50/p95/max of the wall time of the pushes that returned a forecast, their
CPU time (process-wide, so the worker's share counts), and how many slots a push overran. The
first pass's first ``tau_i`` pushes (start-up) are left out. ``--forecast-every N`` asks for a
forecast on every N-th scan and only observes the others (``push(..., forecast=False)``: one
step instead of ``tau_p``), what a planner that needs forecasts at a lower rate than its sensor's
does; those pushes get a line of their own, and the mean push over all scans (warm-up left
out) says whether the stream keeps up with the sensor on average. Run it on a quiet machine;
load moves p95 more than anything measured here.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from ogm_infer.backends import SessionConfig
from ogm_infer.cpu_features import CpuFeatures
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor

KITTI = Path(__file__).resolve().parents[2] / "shared/data/kitti_raw/2011_09_26/2011_09_26_drive_0013_sync"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="ogm-bench stream", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="realtime", help="shipped model name or export directory")
    ap.add_argument("--drive", type=Path, default=KITTI)
    ap.add_argument("--hz", type=float, default=20.0, help="sensor rate; 0 = back to back")
    ap.add_argument("--passes", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backend", default="onnxruntime")
    ap.add_argument("--spin", action="store_true",
                    help="let idle intra-op threads spin (SessionConfig.allow_spinning)")
    ap.add_argument("--forecast-every", type=int, default=1, metavar="N",
                    help="a forecast on every N-th scan, the others only observed")
    args = ap.parse_args(argv)
    if args.forecast_every < 1:
        ap.error("--forecast-every must be >= 1")

    drive = KittiDrive(args.drive)
    scans = [drive.scan(i) for i in range(drive.num_frames)]
    poses, stamps = drive.poses(), drive.timestamps
    session = SessionConfig(intra_op_threads=args.threads, allow_spinning=args.spin)
    stream = StreamingPredictor.from_export_dir(args.model, backend=args.backend, session=session)
    tau_i = stream.model.metadata.tau_i
    period = 1.0 / args.hz if args.hz > 0 else 0.0
    wall, cpu, observed, warm, overruns, pushes = [], [], [], [], 0, 0
    slot = time.perf_counter()
    for k in range(args.passes):
        stream.reset()
        for i, scan in enumerate(scans):
            slot += period
            if period:
                time.sleep(max(0.0, slot - time.perf_counter()))
            t0, c0 = time.perf_counter(), time.process_time()
            want = i % args.forecast_every == 0
            r = stream.push(scan, poses[i], float(stamps[i]), forecast=want)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if period and dt > period:
                overruns += 1
                slot = time.perf_counter()   # a late sensor slot does not pile up
            pushes += 1
            if not r.warming_up:
                warm.append(dt * 1e3)   # every push after the warm-up
                if not want:
                    observed.append(dt * 1e3)
            if r.forecast is not None and (k or i >= tau_i):
                wall.append(dt * 1e3)
                cpu.append(dc * 1e3)
    w, c = np.array(wall), np.array(cpu)
    print(f"# {CpuFeatures.detect().describe()}; load avg {os.getloadavg()[0]:.2f}; model "
          f"{args.model}, {args.backend}, {args.threads} threads{' spinning' if args.spin else ''}, "
          f"{'back to back' if not period else f'{args.hz:g} Hz'}"
          f"{f', a forecast every {args.forecast_every} scans' if args.forecast_every > 1 else ''}")
    print("| forecasts | wall p50 / p95 / max ms | CPU p50 / p95 ms | pushes over their slot |")
    print("|---:|---|---|---:|")
    print(f"| {len(w)} | {np.median(w):.1f} / {np.percentile(w, 95):.1f} / {w.max():.1f} | "
          f"{np.median(c):.1f} / {np.percentile(c, 95):.1f} | "
          f"{overruns if period else '-'} of {pushes} |")
    if observed:
        o = np.array(observed)
        print(f"observe-only pushes: {len(o)}, wall p50 / p95 / max {np.median(o):.1f} / "
              f"{np.percentile(o, 95):.1f} / {o.max():.1f} ms; mean push over all scans "
              f"{np.mean(warm):.1f} ms" + (f" against a {1e3 * period:.0f} ms period" if period else ""))

