"""The OpenVINO backend: the export's own ONNX files through OpenVINO's CPU plugin.

Registered under the ``ogm_infer.backends`` entry-point group as ``openvino`` (pyproject.toml,
extra ``openvino``). No second export: OpenVINO reads the ONNX graphs, and the ``ogm.*``
metadata is read from them as for every backend.

* Precision: ``fp32`` sets OpenVINO's inference precision to f32 (its own default on CPUs with
  AMX or AVX-512 BF16 is bf16, which would silently change the numbers); ``bf16`` is accepted
  only where OpenVINO reports bf16 as an optimisation capability of this CPU (elsewhere it
  emulates bf16: 2-3x the CPU time of f32 per graph on an AVX-512 CPU without BF16); ``auto``
  takes bf16 where it is native, f32 elsewhere.
* Shapes: each graph is compiled for a static batch size on first use (batch 1 at load; a new
  batch size costs one compile, about a second at paper size). With the dynamic batch axis as
  exported, OpenVINO took 20-30 % more CPU per paper-size graph than with static shapes.
* Graph forms: each graph is compiled in the forms of :mod:`ogm_infer.openvino_graph_forms`,
  one convolution per ConvLSTM gate and channels-last state tensors, the same arithmetic.
  :meth:`OpenVinoBackend.run` takes and returns the state as every backend does, ``(N, C, h, w)``;
  what it returns is a transposed view of OpenVINO's channels-last output, which goes back in
  the next step without a copy.
* Threads: ``intra_op_threads`` is ``INFERENCE_NUM_THREADS``, one stream, no core pinning (the
  runtime shares the cores with its host process). A compiled model is shared by all threads;
  infer requests are not thread-safe, so each calling thread gets its own.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from .backends import SessionConfig, describe_graphs
from .cpu_features import CpuFeatures
from .errors import BackendUnavailable
from .export_format import graph_state_names, state_output

try:
    import openvino as ov

    from .openvino_graph_forms import channels_last_state, split_gate_convolutions
except ImportError:  # the extra is not installed: the backend says so when it is asked for
    ov = None

DEVICE = "CPU"
_OV_PRECISION = {"fp32": "f32", "bf16": "bf16"}
# Gates narrower than this keep their one convolution: in bf16 four 16-channel convolutions
# took twice the time of the one 64-channel convolution they replace (paper-size classifier,
# 4 x 1.0 ms against 2.0 ms, AMD EPYC Zen 5 with avx512_bf16, 2026-12-25), more than the
# reorder they save.
_MIN_GATE_CHANNELS = {"fp32": 1, "bf16": 32}


class OpenVinoBackend:
    name = "openvino"

    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        if ov is None:
            raise BackendUnavailable("the openvino backend needs the openvino package: "
                                     "pip install 'ogm-infer[openvino]'")
        self.props, self.io = describe_graphs(export_dir, graphs)
        self.core = ov.Core()
        self.precision = self._precision(cfg.precision)
        self.config = {
            "INFERENCE_PRECISION_HINT": _OV_PRECISION[self.precision],
            "INFERENCE_NUM_THREADS": cfg.intra_op_threads,
            "NUM_STREAMS": 1,
            "PERFORMANCE_HINT": "LATENCY",
            "ENABLE_CPU_PINNING": False,
            "PERF_COUNT": cfg.profile,
        }
        self.models, self.channels_last = {}, {}
        for g in graphs:
            model = self.core.read_model(str(export_dir / f"{g}.onnx"))
            _, planar_splits = split_gate_convolutions(model, _MIN_GATE_CHANNELS[self.precision])
            self.models[g] = model
            # Channels-last state pays only where the gate arithmetic runs channels-last, that
            # is where no Split is left to reorder the gates to planar.
            self.channels_last[g] = () if planar_splits else graph_state_names(self.props[g])
        self._new_states = {g: {state_output(n) for n in names}
                            for g, names in self.channels_last.items()}
        self._compiled: dict[tuple[str, int], "ov.CompiledModel"] = {}
        self._compile_lock = threading.Lock()
        self._local = threading.local()
        for g in graphs:
            self.compiled(g, 1)

    def _precision(self, requested: str | None) -> str:
        caps = self.core.get_property(DEVICE, "OPTIMIZATION_CAPABILITIES")
        native = "BF16" in caps
        if requested == "bf16" and not native:
            raise BackendUnavailable(
                f"the openvino backend cannot run bf16 on this CPU: OpenVINO reports "
                f"{list(caps)}, no BF16 ({CpuFeatures.detect().describe()}); bf16 needs AMX or "
                f"AVX-512 BF16. Use precision fp32")
        if requested == "auto":
            return "bf16" if native else "fp32"
        return requested or "fp32"

    def compiled(self, graph: str, batch: int) -> "ov.CompiledModel":
        """``graph`` compiled for batch size ``batch`` (cached)."""
        key = (graph, batch)
        with self._compile_lock:
            if key not in self._compiled:
                model = self.models[graph].clone()
                model.reshape({i.get_any_name(): [batch, *i.get_partial_shape()[1:]]
                               for i in model.inputs})
                if self.channels_last[graph]:
                    model = channels_last_state(model, self.channels_last[graph])
                self._compiled[key] = self.core.compile_model(model, DEVICE, self.config)
            return self._compiled[key]

    def request(self, graph: str, batch: int) -> "ov.InferRequest":
        """This thread's infer request for ``graph`` at ``batch``."""
        reqs = getattr(self._local, "requests", None)
        if reqs is None:
            reqs = self._local.requests = {}
        key = (graph, batch)
        if key not in reqs:
            reqs[key] = self.compiled(graph, batch).create_infer_request()
        return reqs[key]

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch = next(iter(feeds.values())).shape[0]
        req = self.request(graph, batch)
        # share_outputs=False: the request reuses its output buffers on the next call.
        res = req.infer(self.device_feeds(graph, feeds), share_inputs=True, share_outputs=False)
        new_states = self._new_states[graph]
        return {n: res[n].transpose(0, 3, 1, 2) if n in new_states else res[n]
                for n in self.io[graph][1]}

    def device_feeds(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``feeds`` as the compiled ``graph`` takes them: its state tensors channels-last. A
        state that came out of this backend is a view of channels-last memory: no copy."""
        states = self.channels_last[graph]
        return {n: np.ascontiguousarray(a.transpose(0, 2, 3, 1)) if n in states else a
                for n, a in feeds.items()}
