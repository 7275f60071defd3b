"""Backends that run one step graph of an export directory, found by name.

A backend takes feeds keyed by the graph's input names and returns outputs keyed by its output
names, so :class:`ogm_infer.exported_model.ExportedModel` runs any of them without knowing
which. onnxruntime is built in. Other backends register under the entry-point group
:data:`ENTRY_POINT_GROUP` (``name = "module:Class"``), so that backends with heavy or optional
dependencies live with those dependencies: the PyTorch backend (parity checks) is
``ogm_export.torch_backend``, and the runtime never imports the torch side, not even lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol

import numpy as np
import onnxruntime as ort

from .config_dict import DictConfig
from .errors import BackendUnavailable, ConfigError
from .export_format import ExportFormatError

ENTRY_POINT_GROUP = "ogm_infer.backends"
BUILTIN = "onnxruntime"

_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


@dataclass(frozen=True)
class SessionConfig(DictConfig):
    """Inference-session settings for embedding in another process.

    Thread counts are explicit (onnxruntime's default is one thread per core, which fights the
    host process); spinning is off so idle intra-op threads do not burn the cores between scans.
    """

    intra_op_threads: int = 1
    inter_op_threads: int = 1
    allow_spinning: bool = False
    graph_optimization: str = "all"   # "disable" | "basic" | "extended" | "all"
    warmup: bool = True

    def __post_init__(self) -> None:
        if self.intra_op_threads < 1 or self.inter_op_threads < 1:
            raise ConfigError("thread counts must be >= 1")
        if self.graph_optimization not in _OPT_LEVELS:
            raise ConfigError(f"unknown graph optimisation level {self.graph_optimization!r}")


class Backend(Protocol):
    props: dict[str, dict[str, str]]            # metadata_props per graph
    io: dict[str, tuple[list[str], list[str]]]  # (input names, output names) per graph

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class BackendFactory(Protocol):
    def __call__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> Backend: ...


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


def open_session(path: Path, so: ort.SessionOptions) -> ort.InferenceSession:
    """An onnxruntime session on one graph file; a missing or unreadable file names itself."""
    if not path.is_file():
        raise ExportFormatError(f"{path}: graph file missing")
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own untyped errors for bad files
        raise ExportFormatError(f"{path}: onnxruntime cannot load it: {e}") from None


def describe_graphs(export_dir: Path, graphs: list[str]) -> tuple[dict[str, dict[str, str]],
                                                                  dict[str, tuple[list[str], list[str]]]]:
    """``metadata_props`` and ``(inputs, outputs)`` of each graph, read without optimising it
    (for backends that run the graphs with another engine)."""
    so = session_options(SessionConfig(graph_optimization="disable", warmup=False))
    props, io = {}, {}
    for g in graphs:
        props[g], io[g] = _describe(open_session(export_dir / f"{g}.onnx", so))
    return props, io


def _describe(sess: ort.InferenceSession) -> tuple[dict[str, str], tuple[list[str], list[str]]]:
    props = dict(sess.get_modelmeta().custom_metadata_map)
    return props, ([i.name for i in sess.get_inputs()], [o.name for o in sess.get_outputs()])


class OnnxRuntimeBackend:
    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        so = session_options(cfg)
        self.sessions = {g: open_session(export_dir / f"{g}.onnx", so) for g in graphs}
        self.props, self.io = {}, {}
        for g, s in self.sessions.items():
            self.props[g], self.io[g] = _describe(s)
        self._outputs = {g: self.io[g][1] for g in graphs}

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.sessions[graph].run(self._outputs[graph], feeds)
        return dict(zip(self._outputs[graph], out))


def registered_backends() -> dict[str, str]:
    """Backend name -> ``module:attr`` of every backend this installation knows."""
    found = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    return {BUILTIN: f"{__name__}:OnnxRuntimeBackend", **found}


def make_backend(name: str, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> Backend:
    if name == BUILTIN:
        return OnnxRuntimeBackend(export_dir, graphs, cfg)
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    if name not in eps:
        raise ConfigError(f"unknown backend {name!r}; installed: {sorted(registered_backends())}")
    try:
        factory: BackendFactory = eps[name].load()
    except ImportError as e:
        raise BackendUnavailable(f"the {name} backend ({eps[name].value}) cannot be imported: {e}; "
                                 f"install its extra (see the README)") from None
    return factory(export_dir, graphs, cfg)
