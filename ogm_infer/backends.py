"""Backends that run one step graph of an export directory, found by name.

A backend takes feeds keyed by the graph's input names and returns outputs keyed by its output
names, so :class:`ogm_infer.exported_model.ExportedModel` runs any of them without knowing
which. onnxruntime is built in. Other backends register under the entry-point group
:data:`ENTRY_POINT_GROUP` (``name = "module:Class"``), so that backends with heavy or optional
dependencies live with those dependencies: the PyTorch backend (parity checks) is
``ogm_export.torch_backend``, and the runtime never imports the torch side, not even lazily;
OpenVINO (``ogm_infer.openvino_backend``, extra ``openvino``) reads the same ONNX files.

Precision is a run-time choice of the backend (:data:`PRECISIONS`); an int8 export is a different
artifact (``ogm.precision`` in its metadata), and its unquantised parts run at the run-time
precision. A backend refuses a precision it cannot run on this CPU with
:class:`BackendUnavailable`; what it runs is its ``precision`` attribute, which answers and
benchmarks report. ``"auto"`` (:func:`choose_backend`) picks backend and precision from the CPU's
features.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol

import numpy as np
import onnxruntime as ort

from .config_dict import DictConfig
from .cpu_features import CpuFeatures
from .errors import BackendUnavailable, ConfigError
from .export_format import ExportFormatError

ENTRY_POINT_GROUP = "ogm_infer.backends"
BUILTIN = "onnxruntime"
AUTO = "auto"
# Run-time precisions; "auto" lets the backend run the fastest one this CPU has in hardware.
PRECISIONS = ("fp32", "bf16", AUTO)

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
    # None: fp32 on a named backend, "auto" when the backend is "auto" (see choose_backend).
    precision: str | None = None
    # Per-operator timings: onnxruntime's enable_profiling, OpenVINO's PERF_COUNT.
    profile: bool = False

    def __post_init__(self) -> None:
        if self.intra_op_threads < 1 or self.inter_op_threads < 1:
            raise ConfigError("thread counts must be >= 1")
        if self.graph_optimization not in _OPT_LEVELS:
            raise ConfigError(f"unknown graph optimisation level {self.graph_optimization!r}")
        if self.precision is not None and self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")


class Backend(Protocol):
    name: str                                   # the registered name ("onnxruntime", ...)
    precision: str                              # what it runs: "fp32" | "bf16"
    props: dict[str, dict[str, str]]            # metadata_props per graph
    io: dict[str, tuple[list[str], list[str]]]  # (input names, output names) per graph

    def run(self, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class BackendFactory(Protocol):
    def __call__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> Backend: ...


def fp32_only(backend: str, cfg: SessionConfig) -> str:
    """The precision of a backend that runs fp32 only: "fp32", or BackendUnavailable for bf16."""
    if cfg.precision == "bf16":
        raise BackendUnavailable(f"the {backend} backend runs fp32 only; bf16 needs the openvino "
                                 f"backend on a CPU with AMX or AVX-512 BF16")
    return "fp32"


def choose_backend(precision: str | None, cpu: CpuFeatures,
                   installed: set[str]) -> tuple[str, str]:
    """``(backend, precision)`` for ``backend="auto"``.

    bf16 only where the CPU has it in hardware (``amx_bf16`` / ``avx512_bf16``) and OpenVINO is
    installed: there OpenVINO bf16 is the fastest (19.2 ms per paper-size step against 28.9 ms
    for onnxruntime fp32, 2 threads, AMX, 2026-12-15; docs/PERFORMANCE.md). Everywhere else, and whenever fp32 is asked
    for, onnxruntime fp32: on AMX it beat OpenVINO f32 (35.3 ms), and it beat it too on this
    project's AVX-512 machines without VNNI or BF16 and on an AVX2-only AMD EPYC (88 against
    125 ms of CPU per paper-size step, ``ogm-bench runtime``).
    """
    precision = AUTO if precision is None else precision
    if precision in ("bf16", AUTO) and cpu.native_bf16 and "openvino" in installed:
        return "openvino", "bf16"
    if precision == "bf16":
        why = ("the openvino backend is not installed (pip install 'ogm-infer[openvino]')"
               if cpu.native_bf16 else f"this CPU has no bf16 arithmetic ({cpu.describe()})")
        raise BackendUnavailable(f"backend auto cannot run bf16: {why}")
    return BUILTIN, "fp32"


@dataclass(frozen=True)
class BackendChoice(DictConfig):
    """What a backend request resolved to and why: for metrics, metadata and the start log."""

    requested: str          # the name asked for ("auto" or a backend's)
    backend: str
    precision: str
    cpu: CpuFeatures        # the features the choice read
    reason: str

    def summary(self) -> str:
        """One log line."""
        return (f"backend {self.requested} -> {self.backend} {self.precision}: {self.reason} "
                f"(CPU {self.cpu.describe()})")


def resolve_backend(name: str, precision: str | None, cpu: CpuFeatures,
                    installed: set[str]) -> BackendChoice:
    """The backend and precision a request for ``name`` runs, and why (see
    :func:`choose_backend`). A named backend is taken as named; its precision is what the
    backend runs, so it is left to it (None) here."""
    if name != AUTO:
        return BackendChoice(name, name, precision or "fp32", cpu, "named explicitly")
    backend, chosen = choose_backend(precision, cpu, installed)
    bf16 = [f for f in ("amx_bf16", "avx512_bf16") if cpu.has(f)]
    if chosen == "bf16":
        why = f"bf16 in hardware ({', '.join(bf16)}) and openvino installed"
    elif precision == "fp32":
        why = "fp32 asked for"
    elif bf16:
        why = f"bf16 in hardware ({', '.join(bf16)}) but openvino not installed"
    else:
        why = "no bf16 in hardware (neither amx_bf16 nor avx512_bf16)"
    return BackendChoice(AUTO, backend, chosen, cpu, why)


def session_options(cfg: SessionConfig) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = cfg.intra_op_threads
    so.inter_op_num_threads = cfg.inter_op_threads
    so.execution_mode = (ort.ExecutionMode.ORT_PARALLEL if cfg.inter_op_threads > 1
                         else ort.ExecutionMode.ORT_SEQUENTIAL)
    so.graph_optimization_level = _OPT_LEVELS[cfg.graph_optimization]
    so.enable_profiling = cfg.profile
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
    name = BUILTIN

    def __init__(self, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> None:
        # onnxruntime's CPU provider has no bf16 kernels on x86.
        self.precision = fp32_only(self.name, cfg)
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


def _openvino_installed() -> bool:
    """Whether the openvino backend is registered and its library importable, without importing
    either (``auto`` must not load libraries it then does not use)."""
    registered = any(ep.name == "openvino" for ep in entry_points(group=ENTRY_POINT_GROUP))
    return registered and importlib.util.find_spec("openvino") is not None


def installed_backends() -> set[str]:
    """The backends ``auto`` may choose from on this installation."""
    return {BUILTIN} | ({"openvino"} if _openvino_installed() else set())


def make_backend(name: str, export_dir: Path, graphs: list[str], cfg: SessionConfig,
                 cpu: CpuFeatures | None = None) -> Backend:
    """The backend ``name`` (or ``"auto"``, chosen from ``cpu``, default this machine's) over
    ``graphs`` of ``export_dir``."""
    return open_backend(name, export_dir, graphs, cfg, cpu)[0]


def open_backend(name: str, export_dir: Path, graphs: list[str], cfg: SessionConfig,
                 cpu: CpuFeatures | None = None) -> tuple[Backend, BackendChoice]:
    """:func:`make_backend`, with the choice it made and why (the precision the backend runs)."""
    cpu = cpu or CpuFeatures.detect()
    choice = resolve_backend(name, cfg.precision, cpu, installed_backends())
    if name == AUTO:
        cfg = replace(cfg, precision=choice.precision)
    backend = _load_backend(choice.backend, export_dir, graphs, cfg)
    return backend, replace(choice, precision=backend.precision)


def _load_backend(name: str, export_dir: Path, graphs: list[str], cfg: SessionConfig) -> Backend:
    if name == BUILTIN:
        return OnnxRuntimeBackend(export_dir, graphs, cfg)
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    if name not in eps:
        raise ConfigError(f"unknown backend {name!r}; installed: {sorted(registered_backends())}, "
                          f"or {AUTO!r} to choose from the CPU's features")
    try:
        factory: BackendFactory = eps[name].load()
    except ImportError as e:
        raise BackendUnavailable(f"the {name} backend ({eps[name].value}) cannot be imported: {e}; "
                                 f"install its extra (see the README)") from None
    return factory(export_dir, graphs, cfg)
