"""Time everything a scan costs outside the networks, on one core, over real KITTI scans:
scan -> grid, the warps into the current frame, the motion features of every step, the forecast's
calibration and no-evidence mask, and the JSON answer's encoding. Prints figures; not a test.

    ogm-bench preprocess [--root ../shared/data/kitti_raw] [--repeats 3] [--sizes 128 256]

Per grid spec (256 x 256 @ 0.2 m, the paper's; 128 x 128 @ 0.4 m, the real-time profile) and
mode: ``exact`` warps the last tau_i = 10 grids (occupancy and visibility, nearest) and computes
two-channel difference features for the 19 steps. Both shipped models also add constant velocity's change to their
compensation and show it to their learner on fed-back steps (``ogm_infer.advection``): a
Farneback flow per observed step and an advection per prediction step; the ``prior`` rows time
that on the same grids, and the totals are given without and with it. ``streaming`` runs the
shipped model of the grid spec (``default`` at 256, ``realtime`` at 128) through the runtime itself and subtracts the time its backend spends in
the networks: what is left is everything else a scan costs in that mode (rasterising into the
rolling frame, the whole-cell shifts, features, the re-anchors' re-rasterised history, the warp
of the answer into the ego frame, calibration; not the compensation's warp, which runs when the
compensation is first read and is printed beside), once with re-anchors in slices on the pushing
thread (all of it on one core) and once on their worker thread (the default: what the pushing
thread pays). The goal: at most 10 ms per scan at 128 x 128 and 20 ms at 256 x 256.
``--stages`` adds, per size, the streaming push stage by stage and a re-anchor scan's stages
(:mod:`ogm_bench.stages`). ``--malloc-default`` leaves glibc's malloc as it is (``ogm_infer.allocator``). Threads are
pinned to one before numpy and OpenCV load, so every figure is a single
core's; CPU time is the thread's (other processes on a shared machine do not inflate it).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ogm_infer.advection import ConstantVelocity  # noqa: E402
from ogm_infer.allocator import keep_freed_memory  # noqa: E402
from ogm_infer.calibration import Calibration  # noqa: E402
from ogm_infer.cpu_features import CpuFeatures  # noqa: E402
from ogm_datasets.kitti import KittiDrive  # noqa: E402
from ogm_infer.exported_model import resolve_export_dir  # noqa: E402
from ogm_infer.features import motion_features  # noqa: E402
from ogm_infer.geometry import GridSpec  # noqa: E402
from ogm_infer import Forecast, StreamConfig, StreamingPredictor  # noqa: E402
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig  # noqa: E402
from ogm_infer.warp import frames_to_common_frame  # noqa: E402
from . import stages  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TAU = 10


def _time(fn, args_list) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and thread-CPU ms per call of ``fn(*args)``."""
    wall, cpu = [], []
    for args in args_list:
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(*args)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * np.asarray(wall), 1e3 * np.asarray(cpu)


def _fmt(wall: np.ndarray, cpu: np.ndarray) -> str:
    return (f"{np.median(wall):6.2f} ms (p95 {np.percentile(wall, 95):6.2f}) wall, "
            f"{np.median(cpu):6.2f} ms CPU")


class _NetworkClock:
    """Wraps a backend and adds up the wall and thread-CPU time its ``run`` takes on the thread
    that created it (a re-anchor worker's steps are its own thread's)."""

    def __init__(self, backend) -> None:
        self.backend, self.wall, self.cpu = backend, 0.0, 0.0
        self.thread = threading.get_ident()

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def run(self, graph, feeds):
        if threading.get_ident() != self.thread:
            return self.backend.run(graph, feeds)
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return self.backend.run(graph, feeds)
        finally:
            self.wall += time.perf_counter() - t0
            self.cpu += time.thread_time() - c0


def _streaming_outside(model_name: str, scans, poses, timestamps, repeats: int, worker: bool):
    """Per-scan wall and CPU ms on the pushing thread of a streaming push minus its network time
    (shipped model); re-anchors on their worker thread (``worker``) or in slices on this one."""
    stream = StreamingPredictor.from_export_dir(
        str(resolve_export_dir(model_name)), config=StreamConfig(reanchor_async=worker))
    clock = _NetworkClock(stream.model.backend)
    stream.model.backend = clock
    wall, cpu, comp_cpu = [], [], []
    for _ in range(repeats):
        stream.reset()
        for p, pose, t in zip(scans, poses, timestamps):
            t0, c0, nw, nc = time.perf_counter(), time.thread_time(), clock.wall, clock.cpu
            res = stream.push(p, pose, float(t))
            if res.forecast is not None:  # warm-up scans run no prediction phase: not counted
                wall.append(time.perf_counter() - t0 - (clock.wall - nw))
                cpu.append(time.thread_time() - c0 - (clock.cpu - nc))
                c0 = time.thread_time()
                res.forecast.compensation    # its warp into the ego frame runs on first read
                comp_cpu.append(time.thread_time() - c0)
    return 1e3 * np.asarray(wall), 1e3 * np.asarray(cpu), 1e3 * np.asarray(comp_cpu), stream.model.spec


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="ogm-bench preprocess", description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "data" / "kitti_raw"))
    ap.add_argument("--date", default="2011_09_26")
    ap.add_argument("--drive", default="0013")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes over the drive")
    ap.add_argument("--sizes", type=int, nargs="+", choices=(128, 256), default=[128, 256],
                    help="grid sizes to run (128: the real-time profile, 256: the paper's)")
    ap.add_argument("--stages", action="store_true",
                    help="also each stage of a streaming push, the re-anchor scans apart "
                         "(ogm_bench.stages)")
    ap.add_argument("--malloc-default", action="store_true",
                    help="leave glibc's malloc as it is (ogm_infer.allocator not applied)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    allocator = "glibc default" if args.malloc_default else (
        "keep_freed_memory" if keep_freed_memory() else "keep_freed_memory unavailable")
    from ogm_service import codec

    drive = KittiDrive.open(args.root, args.date, args.drive)
    center, width = drive.camera_fov()
    config = PreprocessConfig(fov_center_deg=center, fov_width_deg=width)
    scans = [drive.scan(i) for i in range(drive.num_frames)]
    poses = drive.poses()
    print(f"{CpuFeatures.detect().describe()}; {drive.name}: {len(scans)} scans, "
          f"{args.repeats} passes, 1 thread, malloc: "
          f"{allocator}, load average {os.getloadavg()[0]:.2f}")
    timestamps = np.asarray(drive.timestamps, dtype=np.float64) - float(drive.timestamps[0])
    calib = Calibration(slope=tuple(np.linspace(0.5, 0.9, TAU)),
                        intercept=tuple(np.linspace(-1.0, -0.5, TAU)), source="bench", cells=1)
    rng = np.random.default_rng(0)
    for rows, res, shipped in ((128, 0.4, "realtime"), (256, 0.2, "default")):
        if rows not in args.sizes:
            continue
        spec = GridSpec.centered(rows, rows, res)
        builder = GridBuilder(spec, config)
        for p in scans[:5]:
            builder(p)  # warm-up: page in code and caches
        frames = [builder(p) for p in scans]
        print(f"\n== {rows} x {rows} @ {res} m")

        w, c = _time(builder, [(p,) for p in scans] * args.repeats)
        print(f"  scan_to_grid                        {_fmt(w, c)}")
        parts = {"scan_to_grid": (w, c)}

        idx = list(range(TAU - 1, len(frames))) * args.repeats
        w, c = _time(lambda t: frames_to_common_frame(frames[t - TAU + 1:t + 1],
                                                      poses[t - TAU + 1:t + 1], poses[t], spec),
                     [(t,) for t in idx])
        print(f"  warp {TAU} grids (exact)               {_fmt(w, c)}")
        parts["warp_exact"] = (w, c)

        occ, vis = frames_to_common_frame(frames[:TAU], poses[:TAU], poses[TAU - 1], spec)
        x = (occ & vis).astype(np.float32)
        probs = rng.random((TAU, rows, rows)).astype(np.float32)
        pairs = [(x[k - 1], x[k]) for k in range(1, TAU)] + [(probs[k - 1], probs[k]) for k in range(1, TAU)]
        w, c = _time(lambda: [motion_features("diff", a, b) for a, b in pairs],
                     [()] * (10 * args.repeats))
        print(f"  diff features, 18 steps (exact)     {_fmt(w, c)}")
        parts["features_exact"] = (w, c)

        def prior(observed_pairs: int) -> None:
            """The prior's flows for the last ``observed_pairs`` observed steps, then the last
            one's advections for the prediction phase (its deltas and advected features)."""
            for k in range(TAU - observed_pairs, TAU):
                cv = ConstantVelocity(x[k], x[k - 1])
                cv.delta(0)
            for n in range(1, TAU):
                cv.delta(n), cv.change(n)
        w, c = _time(prior, [(TAU - 1,)] * (2 * args.repeats))
        print(f"  prior, 9 flows + 9 advections (exact) {_fmt(w, c)}")
        parts["prior_exact"] = (w, c)

        def forecast() -> Forecast:
            return Forecast(probs=calib.apply(probs), raw_probs=probs, calibrated=True,
                            no_evidence=~vis.any(axis=0), t0_pose=poses[TAU - 1], t0_timestamp=0.0,
                            timestamps=0.1 * np.arange(1, TAU + 1), spec=spec,
                            compensation_source=probs)
        w, c = _time(forecast, [()] * (10 * args.repeats))
        print(f"  forecast: calibration + mask        {_fmt(w, c)}")
        parts["forecast"] = (w, c)
        fc = forecast()
        w, c = _time(lambda: codec.forecast_json(fc, "velodyne"), [()] * (10 * args.repeats))
        print(f"  JSON answer encoding                {_fmt(w, c)}")
        parts["encode"] = (w, c)

        names = ("scan_to_grid", "warp_exact", "features_exact", "forecast", "encode")
        wall = sum(float(np.median(parts[n][0])) for n in names)
        cpu = sum(float(np.median(parts[n][1])) for n in names)
        print(f"  total per scan, exact               {wall:6.2f} ms wall (sum of medians), "
              f"{cpu:6.2f} ms CPU")
        p_wall, p_cpu = (float(np.median(a)) for a in parts["prior_exact"])
        print(f"  total per scan, exact, prior        {wall + p_wall:6.2f} ms wall (sum of medians), "
              f"{cpu + p_cpu:6.2f} ms CPU")
        for worker, where in ((False, "re-anchors in slices here"),
                              (True, "re-anchors on the worker, not counted")):
            w, c, comp, model_spec = _streaming_outside(shipped, scans, poses, timestamps,
                                                        args.repeats, worker)
            if model_spec != spec:
                raise SystemExit(f"shipped model {shipped!r} is {model_spec}, not {spec}")
            print(f"  streaming ({shipped}), {where}: push minus networks {_fmt(w, c)}; "
                  f"+ {np.median(comp):.2f} ms CPU to read the compensation")
        if args.stages:
            print(stages.report(shipped, list(zip(scans, poses, timestamps)), args.repeats))
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")

