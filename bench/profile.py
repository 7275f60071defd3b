"""Per-operator time of each step graph, from the backend's own profiler, beside the FLOPs and
bytes counted from the graph. Prints figures; not a test.

    ogm-bench profile [EXPORT_DIR] [--backends onnxruntime,openvino] [--threads 2]

onnxruntime: ``enable_profiling`` (kernel time per node, after its graph fusions); OpenVINO:
``PERF_COUNT`` (real time per executed node; fused nodes show under the node that absorbed them,
the others as ``NOT_RUN``). Batch 1, ``--reps`` timed steps after warm-up, medians per node.
Default export: the shipped model (paper-size Diff.2 Ext2).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from .graph_cost import graph_cost
from ogm_infer.backends import SessionConfig, make_backend
from ogm_infer.cpu_features import CpuFeatures
from ogm_infer.exported_model import ExportedModel


def feeds(model: ExportedModel, graph: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Batch-1 inputs of a plausible range: a sparse grid, small features and state."""
    H, W = model.spec.shape
    g = model.metadata.graph(graph)
    out = {}
    for name in g.inputs:
        if name in g.state_names:
            shape = g.state_shapes[g.state_names.index(name)]
            out[name] = (0.5 * rng.standard_normal((1, *shape))).astype(np.float32)
        elif name == "features":
            out[name] = (0.1 * rng.standard_normal((1, 2, H, W))).astype(np.float32)
        else:
            out[name] = (rng.random((1, 1, H, W)) > 0.97).astype(np.float32)
    return out


def ort_profile(model_dir: Path, graph: str, f: dict, threads: int, reps: int) -> dict[str, float]:
    """Median ms per op type and step, from onnxruntime's profile."""
    import onnxruntime as ort

    from ogm_infer.backends import session_options

    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(SessionConfig(intra_op_threads=threads, profile=True))
        so.profile_file_prefix = os.path.join(tmp, graph)
        sess = ort.InferenceSession(str(model_dir / f"{graph}.onnx"), so,
                                    providers=["CPUExecutionProvider"])
        for _ in range(3):
            sess.run(None, f)
        runs = []
        for _ in range(reps):
            sess.run(None, f)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_run: dict[str, list[float]] = defaultdict(list)
    # Node events in run order; the last `reps` model_run spans bound the timed runs.
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in events if e.get("name") == "model_run"][-reps:]
    for lo, hi in spans:
        acc: dict[str, float] = defaultdict(float)
        for e in events:
            if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and lo <= e["ts"] <= hi:
                acc[e["args"]["op_name"]] += e["dur"] / 1e3
        for k, v in acc.items():
            per_run[k].append(v)
        runs.append((hi - lo) / 1e3)
    out = {k: float(np.median(v)) for k, v in per_run.items()}
    out["(whole run)"] = float(np.median(runs))
    return out


def ov_profile(model_dir: Path, graph: str, f: dict, threads: int, reps: int,
               precision: str = "fp32") -> dict[str, float]:
    be = make_backend("openvino", model_dir, [graph],
                      SessionConfig(intra_op_threads=threads, precision=precision, profile=True))
    req = be.request(graph, 1)
    f = be.device_feeds(graph, f)
    for _ in range(3):
        req.infer(f)
    per_run: dict[str, list[float]] = defaultdict(list)
    totals = []
    for _ in range(reps):
        req.infer(f)
        acc: dict[str, float] = defaultdict(float)
        for p in req.get_profiling_info():
            if p.status.name == "EXECUTED":
                acc[f"{p.node_type} [{p.exec_type}]"] += p.real_time.total_seconds() * 1e3
        for k, v in acc.items():
            per_run[k].append(v)
        totals.append(sum(acc.values()))
    out = {k: float(np.median(v)) for k, v in per_run.items()}
    out["(whole run)"] = float(np.median(totals))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-bench profile", description=__doc__.splitlines()[0])
    ap.add_argument("export_dir", nargs="?", type=Path)
    ap.add_argument("--backends", default="onnxruntime,openvino",
                    help="comma-separated; openvino:bf16 profiles OpenVINO's bf16 inference")
    ap.add_argument("--graphs", default=None, help="comma-separated (default: all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=10)
    a = ap.parse_args(argv)
    model = ExportedModel.load(a.export_dir, session=SessionConfig(warmup=False))
    d = model.export_dir
    print(f"{d}, batch 1, {a.threads} threads, load average {os.getloadavg()[0]:.2f}, "
          f"{CpuFeatures.detect().describe()}")
    rng = np.random.default_rng(0)
    graphs = a.graphs.split(",") if a.graphs else [g.name for g in model.metadata.graphs]
    for g in graphs:
        cost = graph_cost(d / f"{g}.onnx")
        print(f"\n== {g}: {cost.flops / 1e9:.2f} GFLOP ({cost.matrix_flops / 1e9:.2f} in "
              f"convolutions), {cost.bytes / 1e6:.0f} MB moved if every node is its own pass")
        for op, (fl, by) in sorted(cost.by_op_type().items(), key=lambda kv: -kv[1][1]):
            print(f"   graph {op:14s} {fl / 1e6:9.1f} MFLOP {by / 1e6:7.1f} MB")
        f = feeds(model, g, rng)
        for backend in a.backends.split(","):
            name, _, precision = backend.partition(":")
            if name == "onnxruntime" and precision in ("", "fp32"):
                prof = ort_profile(d, g, f, a.threads, a.reps)
            elif name == "openvino":
                prof = ov_profile(d, g, f, a.threads, a.reps, precision or "fp32")
            else:
                raise SystemExit(f"ogm-bench profile: no profile for {backend!r} "
                                 "(onnxruntime, openvino, openvino:bf16)")
            whole = prof.pop("(whole run)")
            kernels = sum(prof.values())
            print(f"  {backend}: {whole:.1f} ms per run (kernels {kernels:.1f} ms), median of "
                  f"{a.reps}")
            for op, ms in sorted(prof.items(), key=lambda kv: -kv[1]):
                print(f"     {op:40s} {ms:7.2f} ms  {100 * ms / kernels:5.1f} %")
    return 0

