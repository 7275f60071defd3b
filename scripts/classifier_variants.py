"""Exported forms of the same ConvLSTM classifier step, timed side by side in each backend: does a
restructured graph beat the exported one? Prints figures; not a test.

    python scripts/classifier_variants.py [EXPORT_DIR] [--threads 2] [--reps 12]

From the export's own ``classifier.onnx`` weights (default: the shipped Diff.2 model):

* ``exported``: as ``ogm-export`` writes it: Add, Concat(grid, h), one 3x3 gate Conv with 4C
  outputs, Split, Sigmoid x3 / Tanh, the cell update, the 1x1 output Conv, Sigmoid;
* ``per_gate``: one Conv per gate (C outputs each), so no Split and each Conv can absorb its
  activation;
* ``split_input``: no Concat either: per gate ``Conv(h) + Conv(grid)`` (16 + 1 input channels
  instead of 17, which blocked layouts pad to 32);
* ``split_input_one_conv``: ``Conv(h) + Conv(grid)`` with 4C outputs each, then Split.

Every variant is checked against the exported graph on the same inputs (max difference printed),
then all run interleaved, batch 1, fp32, median wall and CPU ms per run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from ogm_infer.backends import SessionConfig, make_backend
from ogm_infer.cpu_features import CpuFeatures
from ogm_infer.exported_model import resolve_export_dir

ACTS = ("Sigmoid", "Sigmoid", "Sigmoid", "Tanh")   # gates i, f, o, g in the exported Split order


class Builder:
    def __init__(self, src: onnx.ModelProto) -> None:
        w = {i.name: numpy_helper.to_array(i) for i in src.graph.initializer}
        convs = [n for n in src.graph.node if n.op_type == "Conv"]
        self.wc, self.bc = w[convs[0].input[1]], w[convs[0].input[2]]
        self.wo, self.bo = w[convs[1].input[1]], w[convs[1].input[2]]
        self.c = self.wc.shape[0] // 4
        self.src = src

    def _io(self, h: int) -> tuple[list, list]:
        c = self.c
        ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", k, h, h])
               for n, k in (("grid", 1), ("compensation", 1), ("h_0", c), ("c_0", c))]
        outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", k, h, h])
                for n, k in (("prob", 1), ("new_h_0", c), ("new_c_0", c))]
        return ins, outs

    @staticmethod
    def _conv(x: str, w: str, b: str | None, out: str, k: int) -> onnx.NodeProto:
        return helper.make_node("Conv", [x, w] + ([b] if b else []), [out], kernel_shape=[k, k],
                                pads=[k // 2] * 4)

    def _tail(self, nodes: list, inits: list, gates: list[str]) -> None:
        i, f, o, g = gates
        nodes += [helper.make_node("Mul", [f, "c_0"], ["fc"]), helper.make_node("Mul", [i, g], ["ig"]),
                  helper.make_node("Add", ["fc", "ig"], ["new_c_0"]),
                  helper.make_node("Tanh", ["new_c_0"], ["tc"]),
                  helper.make_node("Mul", [o, "tc"], ["new_h_0"]),
                  self._conv("new_h_0", "wo", "bo", "lo", 1), helper.make_node("Sigmoid", ["lo"], ["prob"])]
        inits += [numpy_helper.from_array(self.wo, "wo"), numpy_helper.from_array(self.bo, "bo")]

    def _model(self, nodes: list, inits: list, h: int) -> onnx.ModelProto:
        ins, outs = self._io(h)
        m = helper.make_model(helper.make_graph(nodes, "classifier", ins, outs, inits),
                              opset_imports=[helper.make_opsetid("", 18)])
        onnx.checker.check_model(m, full_check=True)
        return m

    def per_gate(self, h: int) -> onnx.ModelProto:
        nodes = [helper.make_node("Add", ["grid", "compensation"], ["x"]),
                 helper.make_node("Concat", ["x", "h_0"], ["cat"], axis=1)]
        inits = []
        for k in range(4):
            sl = slice(k * self.c, (k + 1) * self.c)
            inits += [numpy_helper.from_array(self.wc[sl], f"w{k}"), numpy_helper.from_array(self.bc[sl], f"b{k}")]
            nodes += [self._conv("cat", f"w{k}", f"b{k}", f"z{k}", 3),
                      helper.make_node(ACTS[k], [f"z{k}"], [f"a{k}"])]
        self._tail(nodes, inits, [f"a{k}" for k in range(4)])
        return self._model(nodes, inits, h)

    def split_input(self, h: int) -> onnx.ModelProto:
        nodes = [helper.make_node("Add", ["grid", "compensation"], ["x"])]
        inits = []
        for k in range(4):
            sl = slice(k * self.c, (k + 1) * self.c)
            inits += [numpy_helper.from_array(np.ascontiguousarray(self.wc[sl, :1]), f"wx{k}"),
                      numpy_helper.from_array(np.ascontiguousarray(self.wc[sl, 1:]), f"wh{k}"),
                      numpy_helper.from_array(self.bc[sl], f"b{k}")]
            nodes += [self._conv("x", f"wx{k}", None, f"zx{k}", 3),
                      self._conv("h_0", f"wh{k}", f"b{k}", f"zh{k}", 3),
                      helper.make_node("Add", [f"zh{k}", f"zx{k}"], [f"z{k}"]),
                      helper.make_node(ACTS[k], [f"z{k}"], [f"a{k}"])]
        self._tail(nodes, inits, [f"a{k}" for k in range(4)])
        return self._model(nodes, inits, h)

    def split_input_one_conv(self, h: int) -> onnx.ModelProto:
        nodes = [helper.make_node("Add", ["grid", "compensation"], ["x"]),
                 self._conv("x", "wx", None, "zx", 3), self._conv("h_0", "wh", "bc", "zh", 3),
                 helper.make_node("Add", ["zh", "zx"], ["z"]),
                 helper.make_node("Split", ["z"], [f"s{k}" for k in range(4)], axis=1, num_outputs=4)]
        inits = [numpy_helper.from_array(np.ascontiguousarray(self.wc[:, :1]), "wx"),
                 numpy_helper.from_array(np.ascontiguousarray(self.wc[:, 1:]), "wh"),
                 numpy_helper.from_array(self.bc, "bc")]
        nodes += [helper.make_node(ACTS[k], [f"s{k}"], [f"a{k}"]) for k in range(4)]
        self._tail(nodes, inits, [f"a{k}" for k in range(4)])
        return self._model(nodes, inits, h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("export_dir", nargs="?", type=Path)
    ap.add_argument("--backends", default="onnxruntime,openvino")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=12)
    a = ap.parse_args(argv)
    d = resolve_export_dir(a.export_dir)
    src = onnx.load(str(d / "classifier.onnx"))
    b = Builder(src)
    h = src.graph.input[0].type.tensor_type.shape.dim[2].dim_value
    rng = np.random.default_rng(0)
    feeds = {"grid": (rng.random((1, 1, h, h)) > 0.97).astype(np.float32),
             "compensation": (0.1 * rng.standard_normal((1, 1, h, h))).astype(np.float32),
             "h_0": (0.5 * rng.standard_normal((1, b.c, h, h))).astype(np.float32),
             "c_0": (0.5 * rng.standard_normal((1, b.c, h, h))).astype(np.float32)}
    session = SessionConfig(intra_op_threads=a.threads, precision="fp32", warmup=False)
    runners = {}
    with tempfile.TemporaryDirectory() as tmp:
        variants = {"exported": src, "per_gate": b.per_gate(h), "split_input": b.split_input(h),
                    "split_input_one_conv": b.split_input_one_conv(h)}
        for name, m in variants.items():
            onnx.save(m, str(Path(tmp) / f"{name}.onnx"))
        for backend in a.backends.split(","):
            be = make_backend(backend, Path(tmp), list(variants), session)
            ref = be.run("exported", feeds)
            for name in variants:
                out = be.run(name, feeds)
                diff = max(float(np.abs(out[k] - ref[k]).max()) for k in ref)
                print(f"{backend:12s} {name:22s} max |difference| from exported {diff:.2e}")
                runners[(backend, name)] = (lambda be=be, name=name: be.run(name, feeds))
        wall = {k: [] for k in runners}
        cpu = {k: [] for k in runners}
        for rep in range(a.reps + 2):
            for k, fn in runners.items():
                t, c = time.perf_counter(), time.process_time()
                fn()
                if rep >= 2:
                    wall[k].append(time.perf_counter() - t)
                    cpu[k].append(time.process_time() - c)
    print(f"\n{h}x{h}, C = {b.c}, batch 1, fp32, {a.threads} threads, {CpuFeatures.detect().describe()}, "
          f"load average {os.getloadavg()[0]:.2f}; median of {a.reps}, interleaved")
    for (backend, name) in runners:
        ew, ec = np.median(wall[(backend, "exported")]), np.median(cpu[(backend, "exported")])
        w, c = np.median(wall[(backend, name)]), np.median(cpu[(backend, name)])
        print(f"{backend:12s} {name:22s} {1e3 * w:6.1f} ms wall ({w / ew:.2f}x), "
              f"{1e3 * c:6.1f} ms CPU ({c / ec:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
