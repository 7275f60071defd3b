"""An exported model as the runtime sees it: metadata, step graphs, zero states, input checks.

An export directory (written by ``ogm-export``) holds one ONNX graph per step module
(``net.onnx`` for ED/ED-Di, ``diff_learner.onnx`` + ``classifier.onnx`` for Diff models) and a
``manifest.json``. Everything the runtime needs is in every graph's ``metadata_props`` (strings;
lists comma-joined; configuration dictionaries as JSON), under keys ``ogm.*``:

=====================  =====================================================================
key                    meaning
=====================  =====================================================================
ogm.format_version     version of this layout (:data:`FORMAT_VERSION`)
ogm.package_version    ``ogm_infer.__version__`` of the exporter
ogm.model_kind         ``ed | ed_di | diff1 | diff2``
ogm.features           motion features: ``none | farneback | diff``
ogm.feedback           prediction-phase input: ``prediction`` (eq. 8) or ``blank`` (eq. 7)
ogm.tau_i, ogm.tau_p   init-phase and prediction lengths (steps)
ogm.dt                 scan period of the training data (s)
ogm.grid_spec          ``GridSpec.to_dict()`` (JSON)
ogm.preprocess         ``PreprocessConfig.to_dict()`` (JSON), the scan-to-grid of training
ogm.farneback          ``FarnebackParams.to_dict()`` (JSON)
ogm.model_config       the training-side ``ModelConfig.to_dict()`` (JSON), for provenance
ogm.unknown_encoding   how unknown cells are fed to the model (:data:`UNKNOWN_ENCODING`)
ogm.output_meaning     what ``prob`` / ``compensation`` mean (:data:`OUTPUT_MEANING`)
ogm.precision          ``fp32``, or ``int8`` (convolutions quantised, QDQ, calibrated)
ogm.calibration        ``Calibration.to_dict()`` (JSON) mapping ``prob`` to calibrated
                       probabilities per forecast step, or empty: none (optional key)
ogm.graphs             the graphs of the model, comma-joined, in execution order
ogm.graph              this graph's name
ogm.inputs/outputs     this graph's tensor names in order, comma-joined
ogm.state_names        this graph's state inputs (``h_0,c_0,...``); outputs are ``new_<name>``
ogm.state_shapes       per-sample shapes ``CxHxW`` of those states, comma-joined
=====================  =====================================================================

Every tensor has a leading dynamic batch axis ``N``. The runtime refuses a directory whose graphs
disagree with each other, with the manifest, or with the configuration a caller asks for.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import Calibration
from .features import KINDS, FarnebackParams
from .geometry import GridSpec

FORMAT_VERSION = "1"
MANIFEST = "manifest.json"
MODEL_KINDS = ("ed", "ed_di", "diff1", "diff2")
PRECISIONS = ("fp32", "int8")
FEEDBACKS = ("prediction", "blank")
UNKNOWN_ENCODING = ("grid input x = float32(occupied & visible): occupied and visible -> 1, "
                    "free and unknown -> 0; the visibility mask is not a model input")
OUTPUT_MEANING = ("prob (N,1,H,W): probability that each cell is occupied one step (dt) after the "
                  "input grid, in the frame of the input grid; compensation (N,1,H,W), Diff "
                  "models only: tanh output in [-1, 1] added to the grid before the classifier")
PREFIX = "ogm."


class ExportFormatError(ValueError):
    """An export directory that is missing, malformed or inconsistent (names the file)."""


class ConfigMismatch(ValueError):
    """A runtime configuration that contradicts the model's metadata (train/serve skew)."""


class InvalidModelInput(ValueError):
    """A tensor fed to a step graph with the wrong name, shape or dtype."""


@dataclass(frozen=True)
class GraphSpec:
    """One step graph: its file, tensor names and the per-sample shapes of its state."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    state_names: tuple[str, ...]
    state_shapes: tuple[tuple[int, int, int], ...]

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"

    @property
    def data_inputs(self) -> tuple[str, ...]:
        return tuple(n for n in self.inputs if n not in self.state_names)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "file": self.file, "inputs": list(self.inputs),
                "outputs": list(self.outputs), "state_names": list(self.state_names),
                "state_shapes": [list(s) for s in self.state_shapes]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "GraphSpec":
        return cls(name=str(d["name"]), inputs=tuple(d["inputs"]), outputs=tuple(d["outputs"]),
                   state_names=tuple(d["state_names"]),
                   state_shapes=tuple(tuple(int(v) for v in s) for s in d["state_shapes"]))


@dataclass(frozen=True)
class ModelMetadata:
    """Everything a runtime needs to run an exported model (see the module docstring)."""

    model_kind: str
    features: str
    feedback: str
    tau_i: int
    tau_p: int
    dt: float
    grid_spec: GridSpec
    preprocess: dict[str, Any]
    farneback: FarnebackParams
    model_config: dict[str, Any]
    graphs: tuple[GraphSpec, ...]
    package_version: str
    precision: str = "fp32"
    calibration: Calibration | None = None
    format_version: str = FORMAT_VERSION
    unknown_encoding: str = UNKNOWN_ENCODING
    output_meaning: str = OUTPUT_MEANING

    def __post_init__(self) -> None:
        if self.model_kind not in MODEL_KINDS:
            raise ExportFormatError(f"model kind {self.model_kind!r} is not one of {MODEL_KINDS}")
        if self.features not in KINDS:
            raise ExportFormatError(f"motion features {self.features!r} are not one of {KINDS}")
        if self.precision not in PRECISIONS:
            raise ExportFormatError(f"precision {self.precision!r} is not one of {PRECISIONS}")
        if self.feedback not in FEEDBACKS:
            raise ExportFormatError(f"feedback {self.feedback!r} is not one of {FEEDBACKS}")
        if self.tau_i < 1 or self.tau_p < 1 or not self.dt > 0:
            raise ExportFormatError(f"bad timing tau_i={self.tau_i} tau_p={self.tau_p} dt={self.dt}")
        if self.calibration is not None and self.calibration.steps != self.tau_p:
            raise ExportFormatError(f"the calibration has {self.calibration.steps} steps, the model "
                                    f"predicts {self.tau_p}")
        expected = ("diff_learner", "classifier") if self.is_diff else ("net",)
        if tuple(g.name for g in self.graphs) != expected:
            raise ExportFormatError(f"a {self.model_kind} model has graphs {expected}, "
                                    f"got {tuple(g.name for g in self.graphs)}")

    @property
    def is_diff(self) -> bool:
        return self.model_kind in ("diff1", "diff2")

    def graph(self, name: str) -> GraphSpec:
        for g in self.graphs:
            if g.name == name:
                return g
        raise KeyError(f"model has no graph {name!r}")

    # --- metadata_props ----------------------------------------------------------------------
    def to_props(self, graph: str) -> dict[str, str]:
        """``metadata_props`` of one graph: the model-level fields and that graph's own."""
        g = self.graph(graph)
        props = {
            "format_version": self.format_version,
            "package_version": self.package_version,
            "model_kind": self.model_kind,
            "features": self.features,
            "feedback": self.feedback,
            "tau_i": str(self.tau_i),
            "tau_p": str(self.tau_p),
            "dt": repr(float(self.dt)),
            "grid_spec": json.dumps(self.grid_spec.to_dict(), sort_keys=True),
            "preprocess": json.dumps(self.preprocess, sort_keys=True),
            "farneback": json.dumps(self.farneback.to_dict(), sort_keys=True),
            "model_config": json.dumps(self.model_config, sort_keys=True),
            "unknown_encoding": self.unknown_encoding,
            "output_meaning": self.output_meaning,
            "precision": self.precision,
            "calibration": ("" if self.calibration is None
                            else json.dumps(self.calibration.to_dict(), sort_keys=True)),
            "graphs": ",".join(x.name for x in self.graphs),
            "graph": g.name,
            "inputs": ",".join(g.inputs),
            "outputs": ",".join(g.outputs),
            "state_names": ",".join(g.state_names),
            "state_shapes": ",".join("x".join(str(v) for v in s) for s in g.state_shapes),
        }
        return {PREFIX + k: v for k, v in props.items()}

    @classmethod
    def from_props(cls, per_graph: dict[str, dict[str, str]], source: str) -> "ModelMetadata":
        """Rebuild from the ``metadata_props`` of every graph; ``source`` names the directory."""
        if not per_graph:
            raise ExportFormatError(f"{source}: no graphs")
        model_keys = ("format_version", "package_version", "model_kind", "features", "feedback",
                      "tau_i", "tau_p", "dt", "grid_spec", "preprocess", "farneback",
                      "model_config", "unknown_encoding", "output_meaning", "graphs")
        stripped: dict[str, dict[str, str]] = {}
        for name, props in per_graph.items():
            p = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
            missing = [k for k in model_keys + ("graph", "inputs", "outputs", "state_names",
                                                "state_shapes") if k not in p]
            if missing:
                raise ExportFormatError(f"{source}/{name}.onnx: metadata lacks {PREFIX}{missing}")
            if p["graph"] != name:
                raise ExportFormatError(f"{source}/{name}.onnx: metadata says graph {p['graph']!r}")
            # Exports written before these keys existed were fp32 and uncalibrated.
            p.setdefault("precision", "fp32")
            p.setdefault("calibration", "")
            stripped[name] = p
        first_name, first = next(iter(stripped.items()))
        for name, p in stripped.items():
            for k in model_keys + ("precision", "calibration"):
                if p[k] != first[k]:
                    raise ExportFormatError(f"{source}: {name}.onnx and {first_name}.onnx disagree "
                                            f"on {PREFIX}{k}")
        if first["format_version"] != FORMAT_VERSION:
            raise ExportFormatError(f"{source}: export format {first['format_version']!r}, this "
                                    f"runtime reads {FORMAT_VERSION!r}")
        order = _split(first["graphs"])
        if sorted(order) != sorted(stripped):
            raise ExportFormatError(f"{source}: metadata lists graphs {order}, found {sorted(stripped)}")
        graphs = []
        for name in order:
            p = stripped[name]
            try:
                shapes = tuple(tuple(int(v) for v in s.split("x")) for s in _split(p["state_shapes"]))
            except ValueError as e:
                raise ExportFormatError(f"{source}/{name}.onnx: bad ogm.state_shapes: {e}") from None
            names = _split(p["state_names"])
            if len(shapes) != len(names) or any(len(s) != 3 for s in shapes):
                raise ExportFormatError(f"{source}/{name}.onnx: {len(names)} state names but "
                                        f"state shapes {p['state_shapes']!r}")
            graphs.append(GraphSpec(name=name, inputs=_split(p["inputs"]),
                                    outputs=_split(p["outputs"]), state_names=names,
                                    state_shapes=shapes))
        try:
            return cls(model_kind=first["model_kind"], features=first["features"],
                       feedback=first["feedback"], tau_i=int(first["tau_i"]),
                       tau_p=int(first["tau_p"]), dt=float(first["dt"]),
                       grid_spec=GridSpec.from_dict(json.loads(first["grid_spec"])),
                       preprocess=json.loads(first["preprocess"]),
                       farneback=FarnebackParams.from_dict(json.loads(first["farneback"])),
                       model_config=json.loads(first["model_config"]), graphs=tuple(graphs),
                       package_version=first["package_version"],
                       precision=first["precision"],
                       calibration=(Calibration.from_dict(json.loads(first["calibration"]))
                                    if first["calibration"] else None),
                       format_version=first["format_version"],
                       unknown_encoding=first["unknown_encoding"],
                       output_meaning=first["output_meaning"])
        except (KeyError, ValueError, TypeError) as e:
            if isinstance(e, ExportFormatError):
                raise
            raise ExportFormatError(f"{source}: bad metadata value: {e}") from None

    # --- manifest ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["grid_spec"] = self.grid_spec.to_dict()
        d["farneback"] = self.farneback.to_dict()
        d["graphs"] = [g.to_dict() for g in self.graphs]
        d["calibration"] = None if self.calibration is None else self.calibration.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelMetadata":
        return cls(model_kind=d["model_kind"], features=d["features"], feedback=d["feedback"],
                   tau_i=int(d["tau_i"]), tau_p=int(d["tau_p"]), dt=float(d["dt"]),
                   grid_spec=GridSpec.from_dict(d["grid_spec"]), preprocess=dict(d["preprocess"]),
                   farneback=FarnebackParams.from_dict(d["farneback"]),
                   model_config=dict(d["model_config"]),
                   graphs=tuple(GraphSpec.from_dict(g) for g in d["graphs"]),
                   package_version=d["package_version"], precision=d.get("precision", "fp32"),
                   calibration=(None if d.get("calibration") is None
                                else Calibration.from_dict(d["calibration"])),
                   format_version=d["format_version"],
                   unknown_encoding=d["unknown_encoding"], output_meaning=d["output_meaning"])


def _split(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(export_dir: Path) -> dict[str, Any]:
    """The sidecar manifest, with every listed file's checksum verified."""
    path = export_dir / MANIFEST
    if not path.is_file():
        raise ExportFormatError(f"{path}: missing (not an ogm-export directory?)")
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ExportFormatError(f"{path}: not a valid manifest: {e}") from None
    for name, digest in files.items():
        f = export_dir / name
        if not f.is_file():
            raise ExportFormatError(f"{f}: listed in {MANIFEST} but missing")
        if sha256_file(f) != digest:
            raise ExportFormatError(f"{f}: sha256 differs from {MANIFEST} (corrupt or replaced)")
    return manifest


@dataclass(frozen=True)
class SessionConfig:
    """onnxruntime settings for embedding in another process.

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
            raise ValueError("thread counts must be >= 1")
        if self.graph_optimization not in ("disable", "basic", "extended", "all"):
            raise ValueError(f"unknown graph optimisation level {self.graph_optimization!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SessionConfig":
        return cls(**d)


@dataclass
class StepOutput:
    """One model step for a batch: ``prob`` and ``compensation`` are ``(N, H, W)``."""

    prob: np.ndarray
    compensation: np.ndarray | None
    state: dict[str, np.ndarray] = field(default_factory=dict)


class ExportedModel:
    """A loaded export directory behind one backend; runs one time step for a batch.

    State is a flat dict keyed ``"<graph>/<state name>"`` (e.g. ``"net/h_0"``,
    ``"classifier/c_0"``), each ``(N, C, h, w)`` float32.
    """

    def __init__(self, export_dir: Path, metadata: ModelMetadata, manifest: dict[str, Any],
                 backend: Any) -> None:
        self.export_dir = export_dir
        self.metadata = metadata
        self.manifest = manifest
        self.backend = backend

    @classmethod
    def load(cls, export_dir: str | Path | None = None, backend: str = "onnxruntime",
             session: SessionConfig = SessionConfig()) -> "ExportedModel":
        from .backends import make_backend
        from .model_dir import resolve_export_dir

        d = resolve_export_dir(export_dir)
        manifest = read_manifest(d)
        try:
            listed = ModelMetadata.from_dict(manifest["metadata"])
        except (KeyError, TypeError, ValueError) as e:
            raise ExportFormatError(f"{d / MANIFEST}: bad metadata: {e}") from None
        be = make_backend(backend, d, [g.name for g in listed.graphs], session)
        metadata = ModelMetadata.from_props(be.props, str(d))
        if listed != metadata:
            raise ExportFormatError(f"{d / MANIFEST}: metadata differs from the graphs' metadata_props")
        for g in metadata.graphs:
            ins, outs = be.io[g.name]
            if tuple(ins) != g.inputs or tuple(outs) != g.outputs:
                raise ExportFormatError(f"{d / g.file}: tensors {ins} -> {outs} differ from its "
                                        f"metadata {list(g.inputs)} -> {list(g.outputs)}")
        model = cls(d, metadata, manifest, be)
        if session.warmup:
            model.warmup()
        return model

    # --- configuration from metadata ---------------------------------------------------------
    @property
    def spec(self) -> GridSpec:
        return self.metadata.grid_spec

    @property
    def preprocess(self):
        from .scan_to_grid import PreprocessConfig
        return PreprocessConfig.from_dict(self.metadata.preprocess)

    def check_config(self, spec: GridSpec | None = None, preprocess=None,
                     farneback: FarnebackParams | None = None) -> None:
        """Refuse a caller's configuration that differs from the one the model was trained with."""
        if spec is not None and spec != self.spec:
            raise ConfigMismatch(f"grid spec {spec} differs from the model's {self.spec}")
        if preprocess is not None and preprocess.to_dict() != self.metadata.preprocess:
            diff = {k: (v, self.metadata.preprocess.get(k)) for k, v in preprocess.to_dict().items()
                    if self.metadata.preprocess.get(k) != v}
            raise ConfigMismatch(f"preprocessing differs from the model's (yours, model's): {diff}")
        if farneback is not None and farneback != self.metadata.farneback:
            raise ConfigMismatch(f"Farneback parameters {farneback} differ from the model's "
                                 f"{self.metadata.farneback}")

    def state_shapes(self) -> dict[str, tuple[int, int, int]]:
        return {f"{g.name}/{n}": s for g in self.metadata.graphs
                for n, s in zip(g.state_names, g.state_shapes)}

    def zero_state(self, batch: int) -> dict[str, np.ndarray]:
        return {k: np.zeros((batch, *s), np.float32) for k, s in self.state_shapes().items()}

    # --- running -----------------------------------------------------------------------------
    def _check(self, name: str, a: np.ndarray, shape: tuple[int, ...]) -> None:
        if not isinstance(a, np.ndarray) or a.dtype != np.float32:
            raise InvalidModelInput(f"{name}: expected a float32 array, got "
                                    f"{getattr(a, 'dtype', type(a).__name__)}")
        if a.shape != shape:
            raise InvalidModelInput(f"{name}: expected shape {shape}, got {a.shape}")

    def step(self, grid: np.ndarray, features: np.ndarray | None,
             state: dict[str, np.ndarray]) -> StepOutput:
        """One time step: ``grid`` ``(N, H, W)``, ``features`` ``(N, 2, H, W)`` or None."""
        m = self.metadata
        H, W = self.spec.shape
        if grid.ndim != 3:
            raise InvalidModelInput(f"grid: expected (N, H, W), got shape {grid.shape}")
        n = grid.shape[0]
        self._check("grid", grid, (n, H, W))
        if (features is None) != (m.features == "none"):
            raise InvalidModelInput(f"a model with features={m.features!r} "
                                    f"{'takes no' if m.features == 'none' else 'needs'} features")
        if features is not None:
            self._check("features", features, (n, 2, H, W))
        shapes = self.state_shapes()
        if set(state) != set(shapes):
            raise InvalidModelInput(f"state keys {sorted(state)} differ from {sorted(shapes)}")
        for k, s in shapes.items():
            self._check(k, state[k], (n, *s))
        g4 = grid[:, None]
        new_state: dict[str, np.ndarray] = {}
        first = m.graphs[0]
        feeds = {"grid": g4}
        if features is not None:
            feeds["features"] = features
        feeds.update({n_: state[f"{first.name}/{n_}"] for n_ in first.state_names})
        out = self.backend.run(first.name, feeds)
        new_state.update({f"{first.name}/{n_}": out[f"new_{n_}"] for n_ in first.state_names})
        if not m.is_diff:
            return StepOutput(out["prob"][:, 0], None, new_state)
        comp = out["compensation"]
        cls_g = m.graphs[1]
        feeds = {"grid": g4, "compensation": comp}
        feeds.update({n_: state[f"{cls_g.name}/{n_}"] for n_ in cls_g.state_names})
        out2 = self.backend.run(cls_g.name, feeds)
        new_state.update({f"{cls_g.name}/{n_}": out2[f"new_{n_}"] for n_ in cls_g.state_names})
        return StepOutput(out2["prob"][:, 0], comp[:, 0], new_state)

    def warmup(self) -> None:
        """One step at batch 2 so first-call allocation and kernel selection happen at load."""
        H, W = self.spec.shape
        feats = None if self.metadata.features == "none" else np.zeros((2, 2, H, W), np.float32)
        self.step(np.zeros((2, H, W), np.float32), feats, self.zero_state(2))
