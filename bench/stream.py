"""Per-scan latency of one stream fed at a sensor's rate, as a planner process would see it.

    ogm-bench stream --model realtime                                  # the real sample, recorded times
    ogm-bench stream --model realtime --drive SIM/2001_01_01/2001_01_01_drive_0001_sync
    ogm-bench stream --model realtime --kitti-root ROOT --drive 0013 --hz 20 --passes 3
    ogm-bench stream --model realtime --hz 20 --forecast-every 2
    ogm-bench stream --model realtime --hz 0                           # back to back

Any drive in KITTI raw's layout, named as ``ogm-predict`` takes it (``--drive`` a
``<date>_drive_<nnnn>_sync`` folder, or ``--kitti-root ROOT --drive NUMBER``; the real sample
without either); a simulated drive (``ogm-prepare synth``) brings its own lidar and mount. Its
scans are read into memory, then replayed ``--passes`` times (each pass a reset stream) through
the replay loop of ``ogm-predict --realtime`` (:mod:`ogm_evaluation.sensor_replay`): each scan
arrives at its recorded time (``--rate`` plays faster), at ``--hz`` instead, or back to back
(``--hz 0``: no idle time, nothing superseded); latest wins while the runtime is busy, and after
a forecast the runtime gets the time until the next scan (where ``--reanchor idle``, the default
but back to back, runs the re-anchors). Printed: deadline misses, superseded scans, latency
(arrival to forecast) p50 / p95 / max of the other scans and of the re-anchor scans apart, their
ratios, and the process CPU time of the forecast pushes (the worker's share counts). The scans
of each pass before the stream has seen ``tau_i`` are pushed but not counted; scans the stream
refuses (a pose jump, a pose out of bounds) are counted by error type and the replay goes on. ``--forecast-every
N`` asks for a forecast on every N-th scan and only observes the others (``push(...,
forecast=False)``: one step instead of ``tau_p``), what a planner that needs forecasts at a lower
rate than its sensor's does; those pushes get a line of their own, and the mean push over all
scans says whether the stream keeps up with the sensor on average. ``--json FILE`` writes the
report. The backend is ``auto``, as in every entry point of the product; ``--backend
onnxruntime`` gives the fp32 path. Run it on a quiet machine; load moves p95 more than anything measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.kitti import KittiDrive
from ogm_evaluation.replay import REANCHOR, kitti_drive_dir
from ogm_evaluation.sensor_replay import (BACK_TO_BACK, Pushed, PredictorPusher, SensorReplay,
                                          WallClock, drive_scans, periodic_arrivals,
                                          recorded_arrivals, replay_at_sensor_rate, summary)
from ogm_infer import StreamConfig, StreamingPredictor
from ogm_infer.allocator import keep_freed_memory
from ogm_infer.backends import AUTO, PRECISIONS, SessionConfig
from ogm_infer.cpu_features import CpuFeatures

KITTI = Path(__file__).resolve().parents[2] / "shared/data/kitti_raw/2011_09_26/2011_09_26_drive_0013_sync"


class TimedPusher:
    """A pusher that also records each push's wall and process CPU time, in push order (the
    order of the replay's outcomes)."""

    def __init__(self, inner: PredictorPusher) -> None:
        self.inner = inner
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def push(self, index: int, forecast: bool) -> Pushed:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return self.inner.push(index, forecast)
        finally:
            self.wall.append(time.perf_counter() - t0)
            self.cpu.append(time.process_time() - c0)

    def idle(self, until: float) -> None:
        self.inner.idle(until)


def _ms(values: list[float]) -> str:
    if not values:
        return "-"
    a = 1e3 * np.asarray(values)
    return f"{np.median(a):.1f} / {np.percentile(a, 95):.1f}"


def _ratio(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="ogm-bench stream", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="realtime", help="shipped model name or export directory")
    ap.add_argument("--drive", help="a <date>_drive_<nnnn>_sync folder, or with --kitti-root the "
                                    "drive number (default: the real sample)")
    ap.add_argument("--kitti-root", type=Path, help="KITTI raw root holding <date>/<date>_drive_*_sync")
    ap.add_argument("--date", help="with --kitti-root: the date folder, when a number is ambiguous")
    ap.add_argument("--frames", type=int, help="replay only the first N scans")
    ap.add_argument("--hz", type=float, help="scans at this fixed rate instead of their recorded "
                                             "times; 0 = back to back")
    ap.add_argument("--rate", type=float, default=1.0,
                    help="play the recorded times this many times faster (default 1)")
    ap.add_argument("--passes", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backend", default=AUTO,
                    help="auto (default: OpenVINO bf16 where the CPU has bf16 in hardware, "
                         "onnxruntime fp32 elsewhere), onnxruntime or openvino")
    ap.add_argument("--precision", choices=PRECISIONS,
                    help="run-time precision (default: auto with --backend auto, fp32 with a "
                         "named backend)")
    ap.add_argument("--reanchor", choices=sorted(REANCHOR), default=None,
                    help="where a re-anchor runs: idle (between scans; the default), worker (a "
                         "second thread; the default back to back), slices (a share of each push)")
    ap.add_argument("--spin", action="store_true",
                    help="let idle intra-op threads spin (SessionConfig.allow_spinning)")
    ap.add_argument("--forecast-every", type=int, default=1, metavar="N",
                    help="a forecast on every N-th scan, the others only observed")
    ap.add_argument("--json", type=Path, metavar="FILE", help="write the report here")
    args = ap.parse_args(argv)
    if args.forecast_every < 1 or args.passes < 1:
        ap.error("--forecast-every and --passes must be >= 1")
    if args.hz is not None and args.hz < 0:
        ap.error("--hz must be positive, or 0 for back to back")
    keep_freed_memory()   # our own process, as ogm-predict's (ogm_infer.allocator)

    if args.kitti_root is not None:
        if args.drive is None:
            ap.error("--kitti-root needs --drive NUMBER")
        path = kitti_drive_dir(args.kitti_root, args.drive, args.date)
    else:
        path = Path(args.drive) if args.drive is not None else KITTI
    drive = KittiDrive(path)
    count = min(drive.num_frames, args.frames or drive.num_frames)
    scans = drive_scans(drive, count)

    back_to_back = args.hz == 0
    reanchor = args.reanchor or ("worker" if back_to_back else "idle")
    async_, idle = REANCHOR[reanchor]
    session = SessionConfig(intra_op_threads=args.threads, allow_spinning=args.spin,
                            precision=args.precision)
    loaded = StreamingPredictor.from_export_dir(
        args.model, backend=args.backend, session=session,
        config=StreamConfig(reanchor_async=async_, reanchor_idle=idle))
    own = loaded.model.metadata.preprocess.sensor_setup()
    setup = drive_sensor_setup(drive.path, own)   # a simulated drive's lidar and mount
    stream = StreamingPredictor(loaded.model, loaded.config,
                                sensor=None if setup == own else setup)

    if back_to_back:
        arrivals = BACK_TO_BACK
    elif args.hz is not None:
        arrivals = periodic_arrivals(count, args.hz)
    else:
        arrivals = recorded_arrivals([s[2] for s in scans], args.rate)
    every = args.forecast_every
    run = SensorReplay()
    cpu: list[float] = []
    wall: list[float] = []
    for _ in range(args.passes):
        stream.reset()
        clock = WallClock()
        pusher = TimedPusher(PredictorPusher(stream, scans, clock.now))
        replay = replay_at_sensor_rate(arrivals, pusher, clock, count=count,
                                       forecast_wanted=lambda i: i % every == 0)
        run.outcomes += replay.outcomes
        cpu += pusher.cpu
        wall += pusher.wall
    rep = run.report()

    counted = [k for k, o in enumerate(run.outcomes) if not o.warming_up and o.refused is None]
    forecast_cpu = [cpu[k] for k in counted if run.outcomes[k].forecast]
    observed = [wall[k] for k in counted if not run.outcomes[k].wanted]
    pacing = ("back to back" if back_to_back else f"{args.hz:g} Hz" if args.hz is not None
              else "recorded times" + (f" x{args.rate:g}" if args.rate != 1 else ""))
    print(f"# {CpuFeatures.detect().describe()}; load avg {os.getloadavg()[0]:.2f}; model "
          f"{args.model}, {stream.model.backend.name} {stream.model.backend.precision}, "
          f"{args.threads} threads{' spinning' if args.spin else ''}; {drive.name}, {count} scans "
          f"x {args.passes} passes at {pacing}; re-anchors: {reanchor}"
          f"{f'; a forecast every {every} scans' if every > 1 else ''}")
    print(f"{summary(rep)}; re-anchor p95 / other p50 {_ratio(rep['reanchor_p95_over_other_p50'])}"
          f", other p95 / p50 {_ratio(rep['other_p95_over_other_p50'])}")
    lat = rep["latency_ms"]
    miss_rate = rep["deadline_miss_rate"]
    print("| scans counted | forecasts | superseded | deadline misses | other scans p50 / p95 / max ms"
          " | re-anchor scans p50 / p95 / max ms | forecast push CPU p50 / p95 ms |")
    print("|---:|---:|---:|---|---|---|---|")

    def group(g: dict) -> str:
        return "-" if g["n"] == 0 else f"{g['p50']:.1f} / {g['p95']:.1f} / {g['max']:.1f} (n {g['n']})"

    print(f"| {len(counted)} | {rep['forecasts']} | {rep['superseded']} | "
          f"{rep['deadline_misses']}{'' if miss_rate is None else f' ({100 * miss_rate:.1f} %)'} | "
          f"{group(lat['other'])} | {group(lat['reanchor'])} | {_ms(forecast_cpu)} |")
    if observed:
        print(f"observe-only pushes: {len(observed)}, wall p50 / p95 {_ms(observed)} ms; mean push "
              f"over all scans {1e3 * np.mean([wall[k] for k in counted]):.1f} ms"
              + (f" against a {1e3 / args.hz:.0f} ms period" if args.hz else ""))
    if args.json is not None:
        doc = {"drive": str(drive.path), "scans": count, "passes": args.passes, "pacing": pacing,
               "model": args.model, "backend": stream.model.backend.name,
               "precision": stream.model.backend.precision,
               "backend_choice": stream.model.backend_choice.to_dict(), "threads": args.threads,
               "reanchor": reanchor, "forecast_every": every,
               "load_average": os.getloadavg()[0], "cpu": CpuFeatures.detect().describe(),
               "report": rep}
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
