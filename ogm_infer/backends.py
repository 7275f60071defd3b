"""Backends that run one step graph: onnxruntime (the product) and PyTorch (parity checks).

Both take feeds keyed by the graph's input names and return outputs keyed by its output names,
so :class:`ogm_infer.exported_model.ExportedModel` runs either without knowing which. The torch
backend runs the export directory's ``checkpoint.pt`` through the very wrapper modules that
were exported; torch is imported only when that backend is asked for, so ``import ogm_infer``
never imports it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import onnxruntime as ort

from .exported_model import ExportFormatError, SessionConfig

BACKENDS = ("onnxruntime", "torch")
CHECKPOINT = "checkpoint.pt"

_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


class BackendUnavailable(ImportError):
    """A backend whose libraries are not installed."""


class Backend(Protocol):
    props: dict[str, dict[str, str]]          # metadata_props per graph
    io: dict[str, tuple[list[str], list[str]]]  # (input names, output names) per graph

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


def session_options(cfg: SessionConfig) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = cfg.intra_op_threads
    so.inter_op_num_threads = cfg.inter_op_threads
    so.execution_mode = (ort.ExecutionMode.ORT_PARALLEL if cfg.inter_op_threads > 1
                         else ort.ExecutionMode.ORT_SEQUENTIAL)
    so.graph_optimization_level = _OPT_LEVELS[cfg.graph_optimization]
    flag = "1" if cfg.allow_spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", flag)
    so.add_session_config_entry("session.inter_op.allow_spinning", flag)
    return so


def _open(path: Path, so: ort.SessionOptions) -> ort.InferenceSession:
    if not path.is_file():
        raise ExportFormatError(f"{path}: graph file missing")
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own untyped errors for bad files
        raise ExportFormatError(f"{path}: onnxruntime cannot load it: {e}") from None


def _describe(sess: ort.InferenceSession) -> tuple[dict[str, str], tuple[list[str], list[str]]]:
    props = dict(sess.get_modelmeta().custom_metadata_map)
    return props, ([i.name for i in sess.get_inputs()], [o.name for o in sess.get_outputs()])


class OnnxRuntimeBackend:
    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        so = session_options(cfg)
        self.sessions = {g: _open(export_dir / f"{g}.onnx", so) for g in graphs}
        self.props, self.io = {}, {}
        for g, s in self.sessions.items():
            self.props[g], self.io[g] = _describe(s)
        self._outputs = {g: self.io[g][1] for g in graphs}

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.sessions[graph].run(self._outputs[graph], feeds)
        return dict(zip(self._outputs[graph], out))


class TorchBackend:
    """PyTorch eager on the checkpoint shipped in the export directory (``ogm-export`` copies it)."""

    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        try:  # lazy on purpose: the runtime never needs torch
            import torch  # noqa: PLC0415

            from ogm_export.wrappers import step_wrappers_from_checkpoint  # noqa: PLC0415
        except ImportError as e:
            raise BackendUnavailable(f"the torch backend needs PyTorch and ogm_export "
                                     f"(pip install 'ogm-infer[train]'): {e}") from None

        ckpt = export_dir / CHECKPOINT
        if not ckpt.is_file():
            raise ExportFormatError(f"{ckpt}: the torch backend needs the checkpoint copied by ogm-export")
        self._torch = torch
        torch.set_num_threads(cfg.intra_op_threads)
        self.wrappers = step_wrappers_from_checkpoint(ckpt)
        so = session_options(SessionConfig(graph_optimization="disable", warmup=False))
        self.props, self.io = {}, {}
        for g in graphs:
            self.props[g], self.io[g] = _describe(_open(export_dir / f"{g}.onnx", so))
        missing = set(graphs) - set(self.wrappers)
        if missing:
            raise ExportFormatError(f"{ckpt}: the checkpoint has no step module for {sorted(missing)}")

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        torch = self._torch
        inputs, outputs = self.io[graph]
        with torch.inference_mode():
            out = self.wrappers[graph](*(torch.from_numpy(np.ascontiguousarray(feeds[n]))
                                         for n in inputs))
        return {n: t.numpy() for n, t in zip(outputs, out)}


def make_backend(name: str, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> Backend:
    if name == "onnxruntime":
        return OnnxRuntimeBackend(export_dir, graphs, cfg)
    if name == "torch":
        return TorchBackend(export_dir, graphs, cfg)
    raise ValueError(f"unknown backend {name!r}; expected one of {BACKENDS}")
