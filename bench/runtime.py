"""Runtime benchmark: one table from one run. Per size x backend/precision: per-step latency
(p50/p95 wall, CPU), achieved GFLOP/s (FLOPs counted from the graphs), the ratio to PyTorch
eager at the same thread count, per-scan latency of the stream modes (exact,
streaming) on real KITTI scans (grid building, warps, features and every step counted), peak RSS;
the roofline of the same backend and precision beside it. Prints figures; not a test.

Streaming runs the same sessions with the metadata relabelled as the rolling formulation
(latency does not depend on how the weights were trained), along the drive with ``--turn``
degrees per scan added to its headings, so that it re-anchors as on a turning drive (the real
sample hardly turns); its note gives the steps per scan (mean, max on the caller's thread, and
the re-anchors' steps on the worker). Its CPU time includes the worker's.

    ogm-bench runtime [--sizes paper,reduced] [--threads 2] [--scans 10]
        [--configs onnxruntime:fp32,openvino:fp32,openvino:bf16,onnxruntime:int8,openvino:int8]
    ogm-bench runtime --models default,realtime ...    # the shipped exports

``paper`` is a Diff.2 Ext2 network at the paper's sizes (256 x 256 grid of 0.2 m,
``ModelConfig()`` widths), ``reduced`` the same widths on a 128 x 128 grid of 0.4 m (the
real-time profile, the same 51.2 m area); both with random weights (latency does not depend on
the weights). int8 is ``ogm_export.quantize`` of that export (Core RNN convolutions; ``int8all``
the classifier's too), calibrated on real-sample segments of its grid spec. ``--models`` times
export directories or shipped models by name instead (their own weights and widths; a rolling
export streams with its own state-age bound). A configuration the backend refuses on this CPU gets
a line saying why. Every line names the CPU features and the load average when it finished:
other processes on the machine move wall-clock figures; CPU times move less.
"""

from __future__ import annotations

import os

# Neither side spins: backends run without spinning, and OpenMP (PyTorch's intra-op pool) must be
# told before torch loads. Busy-waiting threads on a shared 2-core machine made PyTorch steps
# swing between 20 and 600 ms.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from ogm_infer.allocator import keep_freed_memory  # noqa: E402
from ogm_infer.backends import SessionConfig  # noqa: E402
from ogm_infer.cpu_features import CpuFeatures  # noqa: E402
from ogm_datasets.kitti import KittiDrive  # noqa: E402
from ogm_infer.errors import BackendUnavailable  # noqa: E402
from ogm_infer.export_format import ModelMetadata, read_export_manifest  # noqa: E402
from ogm_infer.exported_model import ExportedModel, resolve_export_dir  # noqa: E402
from ogm_infer import StreamConfig, StreamingPredictor  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SIZES = {"paper": (256, "256x256 @ 0.2 m"), "reduced": (128, "128x128 @ 0.4 m")}
DEFAULT_CONFIGS = ("onnxruntime:fp32,openvino:fp32,openvino:bf16,onnxruntime:int8,"
                   "openvino:int8,onnxruntime:int8all,openvino:int8all")


def random_export(tmp: Path, name: str, rows: int, widths: dict | None = None) -> Path:
    """A Diff.2 Ext2 export with the paper's widths (or ``widths``, ``ModelConfig`` fields) on a
    ``rows x rows`` grid over the paper's 51.2 m x 51.2 m area, random weights."""
    import torch

    from ogm_export.export import export_checkpoint
    from ogm_infer.features import FarnebackParams
    from ogm_infer.geometry import GridSpec
    from ogm_infer.scan_to_grid import PreprocessConfig
    from ogm_models.checkpoint import save_checkpoint
    from ogm_models.config import ModelConfig
    from ogm_models.nets import build_model

    torch.manual_seed(0)
    cfg = ModelConfig(grid_rows=rows, grid_cols=rows, **(widths or {}))
    ckpt = save_checkpoint(tmp / f"{name}.pt", build_model(cfg), metadata={
        "grid_spec": GridSpec.centered(rows, rows, 51.2 / rows).to_dict(),
        "preprocess": PreprocessConfig().to_dict(), "farneback": FarnebackParams().to_dict(),
        "dt": 0.1})
    return export_checkpoint(ckpt, tmp / name)


def export_target(name: str) -> tuple[str, Path]:
    """A table label and the directory of an export given by name or path; the grid comes from
    its manifest, so no backend is started for it."""
    d = resolve_export_dir(name)
    spec = ModelMetadata.from_dict(read_export_manifest(d)["metadata"]).grid_spec
    return f"{name} ({spec.rows}x{spec.cols} @ {spec.resolution} m)", d


def int8_export(tmp: Path, src: Path, drive_dir: Path, whole_step: bool) -> Path:
    """``ogm_export.quantize`` of ``src`` (the Core RNN, or with ``whole_step`` the classifier
    too), calibrated on two real-sample segments of its spec."""
    from ogm_export.quantize import quantize_export
    from ogm_datasets.segments import build_dataset

    md = ExportedModel.load(src, session=SessionConfig(warmup=False)).metadata
    data = tmp / f"{src.name}_calib"
    if not data.is_dir():
        build_dataset([drive_dir], data, md.grid_spec, md.preprocess, {"kind": "kitti"},
                      stride=40, progress=False)
    graphs = tuple(g.name for g in md.graphs) if whole_step else None
    return quantize_export(src, tmp / f"{src.name}_{'int8all' if whole_step else 'int8'}",
                           data, graphs)


@dataclass
class Timing:
    wall: list[float]
    cpu: list[float]
    steps: list[int] = field(default_factory=list)
    background: list[int] = field(default_factory=list)

    def p(self, q: float) -> float:
        return float(np.percentile(self.wall, q))

    @property
    def cpu50(self) -> float:
        return float(np.median(self.cpu))


def _timed(fn, reps: int) -> Timing:
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return Timing(wall, cpu)


def step_timings(models: dict[str, ExportedModel], reps: int) -> dict[str, Timing]:
    """One model step (every graph) at batch 1, state carried, for every model, interleaved
    round-robin so that a change of machine load hits all of them alike."""
    any_model = next(iter(models.values()))
    h, w = any_model.spec.shape
    rng = np.random.default_rng(0)
    x = (rng.random((1, h, w)) > 0.97).astype(np.float32)
    f = None if any_model.metadata.features == "none" else \
        (0.1 * rng.standard_normal((1, 2, h, w))).astype(np.float32)
    states = {k: m.zero_state(1) for k, m in models.items()}
    out = {k: Timing([], []) for k in models}
    for rep in range(reps + 3):
        for k, m in models.items():
            t, c = time.perf_counter(), time.process_time()
            states[k] = m.step(x, f, states[k]).state
            if rep >= 3:  # warm-up
                out[k].wall.append((time.perf_counter() - t) * 1e3)
                out[k].cpu.append((time.process_time() - c) * 1e3)
    return out


def scan_timings(models: dict[str, ExportedModel], scans: list, poses, ts,
                 mode: str) -> dict[str, Timing]:
    """Per push of a real scan once each stream is warm (a forecast every scan), every model's
    stream pushed the same scan in turn."""
    streams = {k: StreamingPredictor(m, StreamConfig(mode=mode)) for k, m in models.items()}
    tau_i = next(iter(models.values())).metadata.tau_i
    out = {k: Timing([], []) for k in models}
    for i in range(len(scans)):
        for k, p in streams.items():
            t, c = time.perf_counter(), time.process_time()
            r = p.push(scans[i], poses[i], ts[i])
            if i >= tau_i - 1:
                assert r.forecast is not None
                out[k].wall.append((time.perf_counter() - t) * 1e3)
                out[k].cpu.append((time.process_time() - c) * 1e3)
                out[k].steps.append(r.steps)
                out[k].background.append(r.background_steps)
    return out


def as_rolling(m: ExportedModel, max_age: int | None = None) -> ExportedModel:
    """The same sessions, labelled with the rolling formulation (with its state-age bound), to
    time streaming mode. A model trained rolling keeps its own formulation."""
    from ogm_infer.formulation import ROLLING, Formulation
    if m.metadata.formulation.kind == ROLLING and max_age is None:
        return m
    md = replace(m.metadata, formulation=Formulation.make_rolling(max_age=max_age))
    return ExportedModel(m.export_dir, md, m.manifest, m.backend)


def turned(poses: list, deg_per_scan: float) -> list:
    from ogm_infer.geometry import Pose2D
    return [Pose2D(p.x, p.y, p.yaw + np.radians(deg_per_scan) * i) for i, p in enumerate(poses)]


RSS_SCRIPT = """
import sys
from ogm_infer.backends import SessionConfig
from ogm_datasets.kitti import KittiDrive
from ogm_infer import StreamConfig, StreamingPredictor

export_dir, root, backend, precision, threads = sys.argv[1:6]
drive = KittiDrive.open(root, "2011_09_26", "0013")
poses, ts = drive.poses(), drive.timestamps
p = StreamingPredictor.from_export_dir(export_dir, backend=backend, config=StreamConfig(
    mode="exact"), session=SessionConfig(intra_op_threads=int(threads), precision=precision))
for i in range(11):
    p.push(drive.scan(i), poses[i], ts[i])
assert "torch" not in sys.modules
for line in open("/proc/self/status"):   # ru_maxrss would include the parent's (fork)
    if line.startswith("VmHWM"):
        print(float(line.split()[1]) / 1024.0)
"""


def peak_rss_mb(export_dir: Path, root: Path, backend: str, precision: str, threads: int) -> float:
    """Peak RSS of a fresh runtime-only process with one warm exact-mode stream, MB."""
    r = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(export_dir), str(root), backend,
                        precision, str(threads)], capture_output=True, text=True, check=True)
    return float(r.stdout.split()[-1])


def roofline_lines(export_dir: Path, backend: str, precision: str, threads: int,
                   step_ms: dict[str, float]) -> list[str]:
    """The roofline of one backend/precision on one export, and each graph against it."""
    from .graph_cost import conv_shapes, graph_cost
    from .roofline import add_bandwidth, conv_rate, copy_bandwidth, matmul_rate

    s = SessionConfig(intra_op_threads=threads, precision=precision, warmup=False)
    mm = matmul_rate(1024, backend, s)
    bw = add_bandwidth(64, backend, s)
    cp = copy_bandwidth()
    lines = [f"  roofline {backend} {precision}: dense MatMul 1024^3 {mm.per_s / 1e9:.0f} GFLOP/s; "
             f"elementwise Add {bw.per_s / 1e9:.1f} GB/s; memcpy 1 core {cp.per_s / 1e9:.1f} GB/s"]
    for g, ms in step_ms.items():
        path = export_dir / f"{g}.onnx"
        cost = graph_cost(path)
        bound_ms = 0.0
        for shape, flops in conv_shapes(path):
            r = conv_rate(shape, backend, s)
            t = flops / r.per_s * 1e3
            bound_ms += t
            lines.append(f"    {g}: {shape.label:36s} {r.per_s / 1e9:6.1f} GFLOP/s alone, "
                         f"{flops / 1e9:.2f} GFLOP in the graph = {t:5.1f} ms")
        other = cost.bytes - sum(n.bytes for n in cost.nodes if n.op_type in ("Conv", "ConvTranspose"))
        mem_ms = other / bw.per_s * 1e3
        lines.append(f"    {g}: {cost.flops / 1e9:.2f} GFLOP, {cost.bytes / 1e6:.0f} MB if unfused; "
                     f"measured {ms:.1f} ms = {cost.flops / ms / 1e6:.0f} GFLOP/s; convolutions "
                     f"alone {bound_ms:.1f} ms + non-conv bytes at Add bandwidth {mem_ms:.1f} ms "
                     f"= {bound_ms + mem_ms:.1f} ms")
    return lines


def graph_ms(model: ExportedModel, reps: int) -> dict[str, float]:
    """Median wall ms of each graph alone at batch 1 (the roofline's comparison)."""
    h, w = model.spec.shape
    rng = np.random.default_rng(1)
    out = {}
    for g in model.metadata.graphs:
        feeds = {}
        for name in g.inputs:
            if name in g.state_names:
                shape = (1, *g.state_shapes[g.state_names.index(name)])
            else:
                shape = (1, 2 if name == "features" else 1, h, w)
            feeds[name] = (0.3 * rng.standard_normal(shape)).astype(np.float32)
        for _ in range(2):
            model.backend.run(g.name, feeds)
        out[g.name] = float(np.median(_timed(lambda: model.backend.run(g.name, feeds), reps).wall))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-bench runtime", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="paper,reduced",
                    help="random-weight Diff.2 Ext2 exports at the paper's widths")
    ap.add_argument("--models", help="instead of --sizes: export directories or shipped model "
                    "names, comma-separated (e.g. default,realtime)")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help="backend:precision, comma-separated; "
                    "int8 runs the int8 export (Core RNN quantised), int8all the one with the "
                    "classifier quantised too, both at the backend's fp32")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_raw")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    ap.add_argument("--scans", type=int, default=10, help="timed scans per mode")
    ap.add_argument("--no-roofline", action="store_true")
    ap.add_argument("--max-age", type=int, help="streaming: the rolling formulation's state-age "
                    "bound in scans (default: none)")
    ap.add_argument("--turn", type=float, default=2.0,
                    help="degrees per scan added to the headings in streaming mode")
    a = ap.parse_args(argv)
    keep_freed_memory()   # as ogm-predict and ogm-serve run (ogm_infer.allocator)

    cpu = CpuFeatures.detect()
    feat = " ".join(cpu.flags) or "-"
    drive = KittiDrive.open(a.kitti_root, "2011_09_26", "0013")
    poses, ts = drive.poses(), drive.timestamps
    scans = [drive.scan(i) for i in range(min(drive.num_frames, 10 + a.scans - 1))]
    command = "ogm-bench runtime " + " ".join(shlex.quote(x) for x in (argv or sys.argv[2:]))
    print(f"{command}\n{cpu.describe()}, {a.threads} threads, batch 1, load average at start "
          f"{os.getloadavg()[0]:.2f}")
    rows, notes, roof = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        from .graph_cost import graph_cost

        if a.models:
            targets = [export_target(name) for name in a.models.split(",")]
        else:
            targets = [(SIZES[s][1], random_export(Path(tmp), s, SIZES[s][0]))
                       for s in a.sizes.split(",")]
        for label, fp32_dir in targets:
            step_flops = sum(graph_cost(fp32_dir / f"{g}.onnx").flops
                             for g in ("diff_learner", "classifier"))
            int8_dirs: dict[str, Path] = {}
            models: dict[str, ExportedModel] = {}
            dirs: dict[str, tuple[Path, str]] = {}
            for cfg in a.configs.split(","):
                backend, precision = cfg.split(":")
                if precision in ("int8", "int8all"):
                    if precision not in int8_dirs:
                        int8_dirs[precision] = int8_export(Path(tmp), fp32_dir, drive.path,
                                                           precision == "int8all")
                    d, run_precision = int8_dirs[precision], "fp32"
                else:
                    d, run_precision = fp32_dir, precision
                try:
                    models[cfg] = ExportedModel.load(d, backend=backend, session=SessionConfig(
                        intra_op_threads=a.threads, precision=run_precision))
                except BackendUnavailable as e:
                    notes.append(f"{label}, {backend} {precision}: not run: {e}")
                    continue
                dirs[cfg] = (d, run_precision)
            torch_model = ExportedModel.load(fp32_dir, backend="torch",
                                             session=SessionConfig(intra_op_threads=a.threads))
            steps = step_timings({"torch": torch_model, **models}, a.steps)
            del torch_model
            ts_ = steps.pop("torch")
            rows.append(f"| {label} | PyTorch eager fp32 | {ts_.p(50):.1f} / {ts_.p(95):.1f} "
                        f"| {ts_.cpu50:.0f} | {step_flops / ts_.p(50) / 1e6:.0f} | 1.00 "
                        f"| - | - | - | {feat} | {os.getloadavg()[0]:.1f} |")
            exact = scan_timings(models, scans, poses, ts, "exact")
            rolling = {k: as_rolling(m, a.max_age) for k, m in models.items()}
            strm = scan_timings(rolling, scans, turned(poses, a.turn), ts, "streaming")
            for cfg, m in models.items():
                backend, precision = cfg.split(":")
                d, run_precision = dirs[cfg]
                st, ex, sm = steps[cfg], exact[cfg], strm[cfg]
                max_age = rolling[cfg].metadata.formulation.rolling.max_age
                notes.append(f"{label}, {cfg}, streaming (max_age {max_age}) along a {a.turn} "
                             f"deg/scan turn: steps per "
                             f"scan mean {np.mean(sm.steps):.1f}, max {max(sm.steps)} (exact "
                             f"{max(ex.steps)}); "
                             f"{sum(b > 0 for b in sm.background)} re-anchors of up to "
                             f"{max(sm.background)} steps on the worker")
                rss = peak_rss_mb(d, a.kitti_root, backend, run_precision, a.threads)
                rows.append(
                    f"| {label} | {backend} {precision} | {st.p(50):.1f} / {st.p(95):.1f} | {st.cpu50:.0f} "
                    f"| {step_flops / st.p(50) / 1e6:.0f} | {st.p(50) / ts_.p(50):.2f} "
                    f"| {ex.p(50):.0f} / {ex.p(95):.0f} (CPU {ex.cpu50:.0f}) "
                    f"| {sm.p(50):.0f} / {sm.p(95):.0f} (CPU {sm.cpu50:.0f}) | {rss:.0f} "
                    f"| {feat} | {os.getloadavg()[0]:.1f} |")
                if not a.no_roofline and not precision.startswith("int8"):
                    roof.append(f"{label}, {backend} {precision} (load average "
                                f"{os.getloadavg()[0]:.1f}):")
                    roof += roofline_lines(d, backend, run_precision, a.threads, graph_ms(m, a.steps))
            models.clear()
    print("\n| grid | backend, precision | per step p50 / p95 ms | step CPU ms | GFLOP/s "
          "| / PyTorch | per scan exact p50 / p95 ms "
          "| per scan streaming p50 / p95 ms | peak RSS MB | CPU features | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print("int8 rows compare with PyTorch fp32; GFLOP/s = FLOPs counted from the graphs / p50 "
          "wall.")
    for n in notes:
        print(n)
    if roof:
        print("\nRoofline (each kernel alone, same backend, precision and threads):")
        print("\n".join(roof))
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0

