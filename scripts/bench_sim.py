#!/usr/bin/env python
"""Time the simulator: one drive of ``--frames`` frames (default 100) written to a temporary
folder, on one core. Prints the planning time (roads, structure, traffic), the time per scan
(ray casting, tracklet boxes, writing) and the whole drive. Not a timed test: the machine is
shared, so the figures are indicative; CPU time is printed next to wall time.

    python scripts/bench_sim.py [--frames 100] [--seed 0] [--drives 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

from ogm_datasets.sim.drive import SimConfig, simulate_drive


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drives", type=int, default=1, help="repeat with drives 1..N")
    args = ap.parse_args(argv)
    cfg = SimConfig(frames=args.frames)
    print(f"lidar: {cfg.lidar.beams} beams x {cfg.lidar.columns} columns = "
          f"{cfg.lidar.beams * cfg.lidar.columns} rays per scan, {os.cpu_count()} CPUs visible, "
          "one used")
    for d in range(1, args.drives + 1):
        stamps: list[tuple[float, float]] = []
        with tempfile.TemporaryDirectory() as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            truth = simulate_drive(cfg, args.seed, d, tmp,
                                   on_frame=lambda _f: stamps.append((time.perf_counter(),
                                                                      time.process_time())))
            t1, c1 = time.perf_counter(), time.process_time()
        wall = np.diff([t0] + [s[0] for s in stamps])
        cpu = np.diff([c0] + [s[1] for s in stamps])
        # The first interval includes planning the scene before the first scan.
        per_scan_wall = wall[1:] if len(wall) > 1 else wall
        per_scan_cpu = cpu[1:] if len(cpu) > 1 else cpu
        plan = wall[0] - float(np.median(per_scan_wall))
        print(f"drive {d}: {args.frames} frames, {len(truth.agents)} agents, "
              f"{len(truth.static.boxes)} boxes + {len(truth.static.cylinders)} cylinders static; "
              f"{truth.points_per_scan.mean():.0f} points per scan")
        print(f"  planning ~{plan:.2f} s; per scan {np.median(per_scan_wall) * 1e3:.0f} ms wall "
              f"(p90 {np.percentile(per_scan_wall, 90) * 1e3:.0f} ms), "
              f"{np.median(per_scan_cpu) * 1e3:.0f} ms CPU")
        print(f"  whole drive: {t1 - t0:.1f} s wall, {c1 - c0:.1f} s CPU "
              f"(writing the OXTS and tracklet files included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
