"""What this CPU can do, measured in the same backend and precision as the model: the
convolutions of the model's own shapes (each alone), a dense matrix product, and memory
bandwidth. ``ogm-bench runtime`` prints each graph's achieved GFLOP/s against these.

Every kernel is a one-node ONNX graph written to a temporary directory and run through the
runtime's own backend (:func:`ogm_infer.backends.make_backend`), so the roofline and the model
use the same engine, threads and precision.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from ogm_infer.backends import SessionConfig, make_backend

from .graph_cost import ConvShape


@dataclass(frozen=True)
class Rate:
    what: str
    work: float        # FLOPs or bytes per call
    ms: float          # median per call

    @property
    def per_s(self) -> float:
        return self.work / (self.ms / 1e3)


def _median_ms(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t))


def _run_graph(graph: onnx.GraphProto, feeds: dict[str, np.ndarray], backend: str,
               session: SessionConfig, reps: int) -> float:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    with tempfile.TemporaryDirectory() as tmp:
        onnx.save(model, str(Path(tmp) / "k.onnx"))
        be = make_backend(backend, Path(tmp), ["k"], session)
        return _median_ms(lambda: be.run("k", feeds), reps)


def conv_rate(shape: ConvShape, backend: str, session: SessionConfig, reps: int = 10) -> Rate:
    """One convolution of ``shape`` alone, random weights; FLOPs as :mod:`graph_cost` counts."""
    rng = np.random.default_rng(0)
    w = (0.1 * rng.standard_normal(shape.weight)).astype(np.float32)
    x = rng.standard_normal(shape.input).astype(np.float32)
    node = helper.make_node(shape.op_type, ["x", "w"], ["y"], strides=list(shape.strides),
                            pads=list(shape.pads), group=shape.group,
                            kernel_shape=list(shape.weight[2:]))
    g = helper.make_graph([node], "conv", [helper.make_tensor_value_info("x", TensorProto.FLOAT,
                                                                         list(shape.input))],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                          [numpy_helper.from_array(w, "w")])
    if shape.op_type == "Conv":
        macs_per_out = int(np.prod(shape.weight[1:]))
        n, _, hh, ww = shape.input
        oh = (hh + shape.pads[0] + shape.pads[2] - shape.weight[2]) // shape.strides[0] + 1
        ow = (ww + shape.pads[1] + shape.pads[3] - shape.weight[3]) // shape.strides[1] + 1
        flops = 2 * n * shape.weight[0] * oh * ow * macs_per_out
    else:
        flops = 2 * int(np.prod(shape.input)) * int(np.prod(shape.weight[1:]))
    return Rate(shape.label, flops, _run_graph(g, {"x": x}, backend, session, reps))


def matmul_rate(n: int, backend: str, session: SessionConfig, reps: int = 10) -> Rate:
    """A dense ``n x n`` by ``n x n`` product."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = numpy_helper.from_array(rng.standard_normal((n, n)).astype(np.float32), "b")
    g = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["y"])], "mm",
                          [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])], [b])
    return Rate(f"MatMul {n}^3", 2.0 * n ** 3, _run_graph(g, {"a": a}, backend, session, reps))


def add_bandwidth(mib: int, backend: str, session: SessionConfig, reps: int = 10) -> Rate:
    """Bytes per second of an elementwise ``y = a + b`` over ``mib`` MiB per operand (two reads,
    one write): what an unfused gate operation can reach."""
    n = mib * (1 << 20) // 4
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal(n).astype(np.float32) for _ in range(2))
    vi = [helper.make_tensor_value_info(k, TensorProto.FLOAT, [n]) for k in ("a", "b")]
    g = helper.make_graph([helper.make_node("Add", ["a", "b"], ["y"])], "add", vi,
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n])])
    return Rate(f"Add {mib} MiB operands", 3.0 * n * 4,
                _run_graph(g, {"a": a, "b": b}, backend, session, reps))


def copy_bandwidth(mib: int = 256, reps: int = 5) -> Rate:
    """One core's memory bandwidth: numpy copying ``mib`` MiB (read + write)."""
    src = np.ones(mib * (1 << 20) // 8)
    dst = np.empty_like(src)
    return Rate(f"memcpy {mib} MiB, 1 core", 2.0 * src.nbytes,
                _median_ms(lambda: np.copyto(dst, src), reps))
