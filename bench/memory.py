"""Where a stream's memory goes: RSS of an in-process stream of the shipped model over N pushes
of the real KITTI scans (a new stream per lap of the drive), under one allocator setting.

    ogm-bench memory MODE N      # MODE: base | keep | trim | noarena | trace

* ``base``: the runtime with glibc's malloc as it is (a process that embeds it);
* ``keep``: with ``ogm_infer.allocator.keep_freed_memory()``, as ogm-predict and ogm-serve run;
* ``trim``: glibc ``malloc_trim(0)`` after every push (what freed heap glibc keeps);
* ``noarena``: onnxruntime sessions with ``enable_cpu_mem_arena = False``;
* ``trace``: ``tracemalloc`` on, printing the Python-side total and, at the end, the largest
  growths since push 20.

Prints RSS (and the traced total) every 10 pushes. A measurement script, not a test.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import os
import sys
import tracemalloc
from pathlib import Path

import ogm_infer.backends as backends
from ogm_infer.allocator import keep_freed_memory
from ogm_infer.cpu_features import CpuFeatures
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamingPredictor

REPO = Path(__file__).resolve().parents[1]
MODES = ("base", "keep", "trim", "noarena", "trace")
MAX_PUSHES = 2000


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-bench memory", description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=MODES, help="the allocator setting")
    ap.add_argument("pushes", type=int, help=f"pushes (at most {MAX_PUSHES})")
    args = ap.parse_args(argv)
    if not 0 < args.pushes <= MAX_PUSHES:
        ap.error(f"pushes: 1 to {MAX_PUSHES}")
    mode, n = args.mode, args.pushes
    print(f"{CpuFeatures.detect().describe()}; load average {os.getloadavg()[0]:.2f}")
    if mode == "noarena":
        plain = backends.session_options

        def no_arena(cfg):
            so = plain(cfg)
            so.enable_cpu_mem_arena = False
            return so
        backends.session_options = no_arena
    libc = ctypes.CDLL("libc.so.6") if mode == "trim" else None
    if mode == "keep" and not keep_freed_memory():
        sys.exit("keep_freed_memory: this C library does not take the setting")
    root = os.environ.get("OGM_KITTI_ROOT", str(REPO.parent / "shared" / "data" / "kitti_raw"))
    drive = KittiDrive.open(root, "2011_09_26", "0013")
    poses = drive.poses()
    scans = [drive.scan(i) for i in range(drive.num_frames)]
    proto = StreamingPredictor.from_export_dir(None)
    if mode == "trace":
        tracemalloc.start(10)
    before = None
    stream, t = proto.new_stream(), 0.0
    for k in range(n):
        i = k % len(scans)
        if i == 0 and k:
            stream = proto.new_stream()  # the drive's poses jump back at a new lap
        t += 0.1
        stream.push(scans[i], poses[i], t)
        if libc is not None:
            libc.malloc_trim(0)
        if k == 20 and mode == "trace":
            gc.collect()
            before = tracemalloc.take_snapshot()
        if k % 10 == 0:
            traced = f" traced {tracemalloc.get_traced_memory()[0] / 2**20:.1f} MB" \
                if mode == "trace" else ""
            print(f"{mode} push {k} rss {rss_mb():.1f} MB{traced}", flush=True)
    print(f"{mode} final rss {rss_mb():.1f} MB")
    if before is not None:
        gc.collect()
        for stat in tracemalloc.take_snapshot().compare_to(before, "lineno")[:8]:
            print(stat)
    return 0

