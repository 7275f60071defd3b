"""Runtime benchmark: per-step latency (PyTorch eager vs onnxruntime, same threads), per-scan
latency of the stream modes (exact, incremental, streaming) on real KITTI scans (grid building
and features included), steps per scan, and peak RSS per stream. Prints figures; not a test.

Streaming runs a copy of each export relabelled with the rolling formulation (latency does not
depend on the weights), along the drive with ``--turn`` degrees per scan added to its headings,
so that it re-anchors as on a turning drive (the real sample itself hardly turns).

    python scripts/bench_runtime.py [--sizes paper,reduced,default] [--threads 2] [--scans 30]

``paper`` is a Diff.2 Ext2 network at the paper's sizes (256 x 256 grid, ``ModelConfig()``
widths) with random weights (latency does not depend on the weights), ``reduced`` the same
widths on a 128 x 128 grid of 0.4 m (the same area); ``default`` is the export
shipped in ``ogm_infer/default_model`` (skipped with a note while none ships). ``--export DIR``
adds any other export directory. Other processes on the machine move these figures: run it on
a quiet machine and read medians.
"""

from __future__ import annotations

import os

# Neither side spins: onnxruntime sessions run with allow_spinning=0, and OpenMP (PyTorch's
# intra-op pool) must be told before torch loads. Busy-waiting threads on a shared 2-core machine
# made PyTorch steps swing between 20 and 600 ms.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from ogm_infer.data.kitti import KittiDrive  # noqa: E402
from ogm_infer.backends import SessionConfig  # noqa: E402
from ogm_infer.export_format import MANIFEST  # noqa: E402
from ogm_infer.exported_model import DEFAULT_MODEL_DIR, ExportedModel  # noqa: E402
from ogm_infer.predictor import PushRequest, StreamConfig, StreamingPredictor, push_batch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def random_export(tmp: Path, name: str, rows: int) -> Path:
    """A Diff.2 Ext2 export with the paper's widths on a ``rows x rows`` grid over the paper's
    51.2 m x 51.2 m area, random weights."""
    import torch
    from ogm_export.export import export_checkpoint
    from ogm_infer.features import FarnebackParams
    from ogm_infer.geometry import GridSpec
    from ogm_infer.scan_to_grid import PreprocessConfig
    from ogm_models.checkpoint import save_checkpoint
    from ogm_models.config import ModelConfig
    from ogm_models.nets import build_model

    torch.manual_seed(0)
    cfg = ModelConfig(grid_rows=rows, grid_cols=rows)
    ckpt = save_checkpoint(tmp / f"{name}.pt", build_model(cfg), metadata={
        "grid_spec": GridSpec.centered(rows, rows, 51.2 / rows).to_dict(),
        "preprocess": PreprocessConfig().to_dict(), "farneback": FarnebackParams().to_dict(),
        "dt": 0.1})
    return export_checkpoint(ckpt, tmp / name)


def _stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"median {np.median(a):7.1f} ms  p95 {np.percentile(a, 95):7.1f} ms  (n={len(a)})"


def step_latency(export_dir: Path, threads: int, reps: int) -> dict[str, tuple[float, float]]:
    """Median wall-clock and process-CPU ms of one model step at batch 1 (all graphs of the
    model), per backend."""
    out = {}
    for backend in ("torch", "onnxruntime"):
        m = ExportedModel.load(export_dir, backend=backend,
                               session=SessionConfig(intra_op_threads=threads))
        h, w = m.spec.shape
        rng = np.random.default_rng(0)
        x = (rng.random((1, h, w)) > 0.9).astype(np.float32)
        f = None if m.metadata.features == "none" else rng.random((1, 2, h, w)).astype(np.float32)
        state = m.zero_state(1)
        for _ in range(5):
            state = m.step(x, f, state).state
        wall, cpu = [], []
        for _ in range(reps):
            t, c = time.perf_counter(), time.process_time()
            state = m.step(x, f, state).state
            wall.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
        out[backend] = (float(np.median(wall)), float(np.median(cpu)))
    return out


MODES = ("exact", "incremental", "streaming")


def mode_dir(export_dir: Path, mode: str, tmp: Path) -> Path:
    """``export_dir``, or a copy relabelled with the formulation that runs ``mode``."""
    from ogm_infer.formulation import MODES_OF, Formulation
    md = ExportedModel.load(export_dir, session=SessionConfig(warmup=False)).metadata
    if mode in md.formulation.modes:
        return export_dir
    from ogm_export.export import relabel_formulation
    kind = next(k for k, modes in MODES_OF.items() if mode in modes)
    out = tmp / f"{export_dir.name}_{kind}"
    if not (out / MANIFEST).is_file():
        relabel_formulation(export_dir, out, Formulation.make_rolling() if kind == "rolling"
                            else Formulation())
    return out


def _poses(drive: KittiDrive, turn_deg: float) -> list:
    from ogm_infer.geometry import Pose2D
    return [Pose2D(p.x, p.y, p.yaw + np.radians(turn_deg) * i) for i, p in enumerate(drive.poses())]


def scan_latency(export_dir: Path, drive: KittiDrive, mode: str, threads: int,
                 scans: int, turn_deg: float = 0.0
                 ) -> tuple[list[float], list[float], list[int], list[int]]:
    """Wall-clock and process CPU ms per push of a real scan once the stream is warm (forecast
    every scan), and the steps every push ran (on the caller's thread, on the re-anchor worker).
    CPU time is what other processes on a shared machine cannot inflate; it counts the worker's
    time too (this process)."""
    p = StreamingPredictor.from_export_dir(str(export_dir), threads=threads,
                                           config=StreamConfig(mode=mode))
    poses, ts = _poses(drive, turn_deg), drive.timestamps
    tau_i = p.model.metadata.tau_i
    n = min(drive.num_frames, tau_i + scans)
    data = [drive.scan(i) for i in range(n)]
    wall, cpu, steps, background = [], [], [], []
    for i in tqdm(range(n), desc=f"{mode} scans", leave=False):
        t, c = time.perf_counter(), time.process_time()
        r = p.push(data[i], poses[i], ts[i])
        if r.forecast is not None:
            wall.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
            steps.append(r.steps)
            background.append(r.background_steps)
    return wall, cpu, steps, background


def batch_latency(export_dir: Path, drive: KittiDrive, mode: str, threads: int, streams: int,
                  scans: int) -> list[float]:
    """ms per scan and stream when ``streams`` streams push together through push_batch."""
    base = StreamingPredictor.from_export_dir(str(export_dir), threads=threads,
                                              config=StreamConfig(mode=mode))
    group = [base] + [base.new_stream() for _ in range(streams - 1)]
    poses, ts = drive.poses(), drive.timestamps
    n = min(drive.num_frames, base.model.metadata.tau_i + scans)
    data = [drive.scan(i) for i in range(n)]
    times = []
    for i in tqdm(range(n), desc=f"{mode} batch of {streams}", leave=False):
        t = time.perf_counter()
        res = push_batch([PushRequest(s, data[i], poses[i], ts[i]) for s in group])
        if res[0].forecast is not None:
            times.append((time.perf_counter() - t) * 1e3 / streams)
    return times


RSS_SCRIPT = """
import sys
from ogm_infer.data.kitti import KittiDrive
from ogm_infer.predictor import StreamConfig, StreamingPredictor

def status(key):  # VmHWM / VmRSS of this process; ru_maxrss would include the parent's (fork)
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return float(line.split()[1]) / 1024.0

export_dir, root, mode, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
drive = KittiDrive.open(root, "2011_09_26", "0013")
poses, ts = drive.poses(), drive.timestamps
scans = [drive.scan(i) for i in range(12)]
base = StreamingPredictor.from_export_dir(export_dir, threads=1, config=StreamConfig(mode=mode))
streams = [base] + [base.new_stream() for _ in range(n - 1)]
rss = []
for s in streams:
    for i, scan in enumerate(scans):
        s.push(scan, poses[i], ts[i])
    rss.append(status("VmRSS"))
assert "torch" not in sys.modules
print(status("VmHWM"), rss[0], (rss[-1] - rss[0]) / max(1, n - 1))
"""


def rss_mb(export_dir: Path, root: Path, mode: str, streams: int) -> tuple[float, float, float]:
    """(peak RSS, RSS with one warm stream, RSS added per further warm stream), MB, in a fresh
    runtime-only process."""
    r = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(export_dir), str(root), mode,
                        str(streams)], capture_output=True, text=True, check=True)
    peak, one, per = (float(v) for v in r.stdout.split()[-3:])
    return peak, one, per


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="paper,reduced,default")
    ap.add_argument("--export", type=Path, action="append", default=[])
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per backend")
    ap.add_argument("--scans", type=int, default=30, help="timed scans per mode")
    ap.add_argument("--streams", type=int, default=4, help="streams for the RSS-per-stream figure")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--turn", type=float, default=2.0,
                    help="degrees per scan added to the headings in streaming mode")
    a = ap.parse_args(argv)

    drive = KittiDrive.open(a.kitti_root, "2011_09_26", "0013")
    with tempfile.TemporaryDirectory() as tmp:
        targets: list[tuple[str, Path]] = []
        for size in a.sizes.split(","):
            if size == "paper":
                targets.append(("paper (Diff.2 Ext2, 256x256 x 0.2 m, random weights)",
                                random_export(Path(tmp), "paper", 256)))
            elif size == "reduced":
                targets.append(("reduced (Diff.2 Ext2 paper widths, 128x128 x 0.4 m, random weights)",
                                random_export(Path(tmp), "reduced", 128)))
            elif size == "default":
                if (DEFAULT_MODEL_DIR / MANIFEST).is_file():
                    targets.append(("deployed default", DEFAULT_MODEL_DIR))
                else:
                    print(f"note: no shipped default model in {DEFAULT_MODEL_DIR}; skipped")
            else:
                ap.error(f"unknown size {size!r}")
        targets += [(str(d), d) for d in a.export]
        for name, d in targets:
            md = ExportedModel.load(d, session=SessionConfig(warmup=False)).metadata
            cfg = md.model_config
            print(f"\n== {name}: {md.model_kind}/{md.features} {md.grid_spec.rows}x{md.grid_spec.cols}, "
                  f"core {cfg.get('core_channels')}x{cfg.get('core_layers')}, "
                  f"threads {a.threads} (intra-op = torch.set_num_threads)")
            st = step_latency(d, a.threads, a.steps)
            (tw, tc), (ow, oc) = st["torch"], st["onnxruntime"]
            print(f"per step, batch 1: PyTorch eager {tw:.1f} ms (CPU {tc:.0f}), onnxruntime "
                  f"{ow:.1f} ms (CPU {oc:.0f}); onnxruntime/PyTorch {ow / tw:.2f} wall, "
                  f"{oc / tc:.2f} CPU")
            modes = a.modes.split(",")
            for mode in modes:
                turn = a.turn if mode == "streaming" else 0.0
                wall, cpu, steps, bg = scan_latency(mode_dir(d, mode, Path(tmp)), drive, mode,
                                                    a.threads, a.scans, turn)
                print(f"per scan, {mode:11s}: {_stats(wall)}; CPU {np.median(cpu):.0f} ms "
                      f"(all threads); steps mean {np.mean(steps):.1f} max {max(steps)}"
                      + (f", re-anchors {sum(b > 0 for b in bg)} of up to {max(bg)} background "
                         f"steps ({turn} deg/scan)" if mode == "streaming" else ""))
            for mode in modes:
                ms = batch_latency(mode_dir(d, mode, Path(tmp)), drive, mode, a.threads,
                                   a.streams, max(3, a.scans // 3))
                print(f"per scan and stream, {a.streams} streams in push_batch, {mode}: {_stats(ms)}")
            for mode in modes:
                peak, one, per = rss_mb(mode_dir(d, mode, Path(tmp)), a.kitti_root, mode, a.streams)
                print(f"memory, {mode:11s}: RSS with 1 warm stream {one:.0f} MB, +{per:.1f} MB per "
                      f"further stream, peak {peak:.0f} MB with {a.streams} streams")
    return 0


if __name__ == "__main__":
    sys.exit(main())
