"""Time scan -> occupancy + visibility on one core over every scan of a KITTI drive.

    python scripts/bench_scan_to_grid.py [--root ../shared/data/kitti_raw] [--repeats 5]

Prints the median and 95th percentile per scan (the target is 10 ms or less for a full 64-beam
scan of about 120k points). Threads are pinned to one before numpy and OpenCV load, so the
figure is a single core's.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ogm_infer.geometry import GridSpec  # noqa: E402
from ogm_infer.data.kitti import KittiDrive  # noqa: E402
from ogm_infer.scan_to_grid import GridBuilder, PreprocessConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "data" / "kitti_raw"))
    ap.add_argument("--date", default="2011_09_26")
    ap.add_argument("--drive", default="0013")
    ap.add_argument("--repeats", type=int, default=5, help="timed passes over the drive")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    drive = KittiDrive.open(args.root, args.date, args.drive)
    center, width = drive.camera_fov()
    config = PreprocessConfig(fov_center_deg=center, fov_width_deg=width)
    builder = GridBuilder(GridSpec(), config)
    scans = [drive.scan(i) for i in range(drive.num_frames)]
    for points in scans:  # warm-up: page in code and caches
        builder(points)

    wall, cpu = _time(builder, scans * args.repeats)
    points = np.array([len(p) for p in scans])
    print(f"{drive.name}: {len(scans)} scans, {points.min()}-{points.max()} points, "
          f"{args.repeats} passes, 1 thread")
    _report("scan_to_grid per scan", wall, cpu)
    # A full 64-beam scan keeps the points behind the car that KITTI's sample dropped. Most of
    # them fall outside the crop but still cost the checks and the crop test, so time the same
    # scans again with a mirrored copy of their front half appended.
    mirror = np.array([-1, -1, 1, 1], np.float32)
    full = [np.concatenate([p, p[p[:, 0] > 0] * mirror]) for p in scans]
    wall, cpu = _time(builder, full)
    _report(f"with the rear half filled in ({int(np.median([len(p) for p in full]))} points)",
            wall, cpu)


def _time(builder: GridBuilder, scans: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and CPU milliseconds per call. On a shared machine the wall clock also counts
    time spent waiting for the core; the thread's CPU time does not."""
    wall, cpu = [], []
    for points in scans:
        t0, c0 = time.perf_counter(), time.thread_time()
        builder(points)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * np.asarray(wall), 1e3 * np.asarray(cpu)


def _report(what: str, wall: np.ndarray, cpu: np.ndarray) -> None:
    print(f"{what}: median {np.median(wall):.2f} ms, p95 {np.percentile(wall, 95):.2f} ms wall; "
          f"median {np.median(cpu):.2f} ms, p95 {np.percentile(cpu, 95):.2f} ms CPU")


if __name__ == "__main__":
    main()
