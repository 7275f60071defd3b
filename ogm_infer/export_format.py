"""The export format: what ``ogm-export`` writes and the runtime reads, defined once.

An export directory holds one ONNX graph per step module (``net.onnx`` for ED/ED-Di,
``diff_learner.onnx`` + ``classifier.onnx`` for Diff models) and a ``manifest.json``. Everything
the runtime needs is in every graph's ``metadata_props`` (strings; lists comma-joined;
configuration dictionaries as JSON), under keys ``ogm.*``:

=====================  =====================================================================
key                    meaning
=====================  =====================================================================
ogm.format_version     ``MAJOR.MINOR`` of this layout (:data:`FORMAT_VERSION`)
ogm.requires           keys a runtime must understand to run this export correctly (see below)
ogm.package_version    ``ogm_infer.__version__`` of the exporter
ogm.model_kind         ``ed | ed_di | diff1 | diff2``
ogm.features           motion features: ``none | farneback | diff``
ogm.feedback           prediction-phase input: ``prediction`` (eq. 8) or ``blank`` (eq. 7)
ogm.tau_i, ogm.tau_p   init-phase and prediction lengths (steps)
ogm.dt                 scan period of the training data (s)
ogm.grid_spec          ``GridSpec.to_dict()`` (JSON)
ogm.preprocess         ``PreprocessConfig.to_dict()`` (JSON), the scan-to-grid of training,
                       whose sensor fields are the model's own sensor setup; from format 1.5
                       they may hold ``camera_crop``, ``lidar`` and ``extrinsic``
                       (:mod:`ogm_infer.sensor`), written only where they differ from KITTI's
ogm.farneback          ``FarnebackParams.to_dict()`` (JSON)
ogm.model_config       the training-side ``ModelConfig.to_dict()`` (JSON), for provenance
ogm.unknown_encoding   how unknown cells are fed to the model (:data:`UNKNOWN_ENCODING`)
ogm.output_meaning     what ``prob`` / ``compensation`` mean (:data:`OUTPUT_MEANING`)
ogm.precision          ``fp32``, or ``int8`` (convolutions quantised, QDQ, calibrated)
ogm.calibration        ``Calibration.to_dict()`` (JSON) mapping ``prob`` to calibrated
                       probabilities per forecast step, or empty: none
ogm.sensor_limits      ``SensorLimits.to_dict()`` (JSON): the sensor setups (mounting height,
                       field of view) the model accepts besides its own ``preprocess`` one, or
                       empty: only its own (format 1.2); from format 1.5 also ranges of beams,
                       vertical and horizontal field of view, tilt and the camera crops accepted
                       (each written only where stated), and ``simulated_only``, the limits
                       validated beyond recorded drives only in simulation (written only where
                       there are such)
ogm.formulation        ``Formulation.to_dict()`` (JSON, :mod:`ogm_infer.formulation`): how the
                       state was carried in training (``segment`` | ``rolling`` + its lattice
                       and re-anchor rule), so which modes may run the model; empty:
                       segment (format 1.3)
ogm.fed_back_features  a Diff Ext2 model's motion features on prediction-phase fed-back steps:
                       ``input`` (the paper: the difference of the fed-back inputs) or
                       ``advected`` (constant velocity's change, :mod:`ogm_infer.advection`);
                       empty: ``input`` (format 1.4)
ogm.compensation_prior a Diff model's prior added to its learned compensation before the
                       classifier: ``none`` or ``constant_velocity`` (:mod:`ogm_infer.advection`);
                       empty: ``none`` (format 1.4)
ogm.graphs             the graphs of the model, comma-joined, in execution order
ogm.graph              this graph's name
ogm.inputs/outputs     this graph's tensor names in order, comma-joined
ogm.state_names        this graph's state inputs (``h_0,c_0,...``); outputs are ``new_<name>``
ogm.state_shapes       per-sample shapes ``CxHxW`` of those states, comma-joined
=====================  =====================================================================

Every tensor has a leading dynamic batch axis ``N``.

Versions and keys a runtime does not know (the compatibility rule):

* A runtime reads every export of its own major version. A newer major version is refused with
  a message naming the version this runtime reads and the one the export needs.
* A minor version only adds keys. Keys added after 1.0 that change what the runtime must do
  (``precision``, ``calibration`` in 1.1, ``formulation`` in 1.3, ``fed_back_features`` and
  ``compensation_prior`` in 1.4, and whatever later versions add) are listed in ``ogm.requires`` by the exporter: a runtime that does not know one of them refuses
  the export and names the key, so a new export fails clearly on an old runtime.
* Any other ``ogm.*`` key the runtime does not know is informational: it is ignored (and listed
  in :attr:`ModelMetadata.ignored_keys` for the caller who wants to know).
* Exports written before a key existed read its default (format 1.0: fp32, no calibration;
  before 1.2: no sensor limits; before 1.3: the segment formulation; before 1.4: the paper's
  fed-back features and no compensation prior; before 1.5: KITTI's HDL-64E with the camera crop
  and the identity extrinsic, and sensor limits that leave the lidar at the model's own).

``sensor_limits`` (1.2) is informational, not listed in ``ogm.requires``: it only widens what a
runtime that knows it may accept (a caller's own sensor setup), and a runtime that ignores it
refuses any setup but the model's own, which is the safe reading. The sensor fields and limits
of 1.5 extend the values of existing keys rather than adding keys; both are written only where
they say more than 1.4 could, so a model of KITTI's setup loads on a 1.4 runtime, and any other
fails there to load with an error naming the unknown field (``lidar``, ``beams``), never runs
with KITTI's preprocessing. The limits' ``simulated_only`` (added within 1.5, written only where
non-empty) is the same: a runtime that predates it refuses such an export naming the key.
``formulation`` (1.3) is listed: a runtime that cannot run the rolling formulation must not run
such a model as a segment one. Its rolling settings' ``max_age`` and ``streaming_offset`` (added
within 1.5) are written only where set, so a runtime that predates one refuses, naming the key,
only an export that needs it.

This module imports only the configuration it describes (grid spec, preprocessing, Farneback
parameters, calibration) and the error and config-dict helpers; the exported model and the
backends import it, never the other way round.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .advection import rule_conflict
from .calibration import Calibration
from .config_dict import DictConfig, from_dict
from .errors import ConfigError, FormatError
from .features import KINDS as FEATURE_KINDS
from .features import FarnebackParams
from .formulation import Formulation
from .geometry import GridSpec
from .scan_to_grid import PreprocessConfig
from .sensor import SensorLimits
from .timing import FEEDBACKS

FORMAT_MAJOR = 1
FORMAT_MINOR = 5
FORMAT_VERSION = f"{FORMAT_MAJOR}.{FORMAT_MINOR}"
MANIFEST = "manifest.json"
# The training checkpoint, copied into an export for provenance and the torch backend (optional).
CHECKPOINT = "checkpoint.pt"
PREFIX = "ogm."
MODEL_KINDS = ("ed", "ed_di", "diff1", "diff2")
PRECISIONS = ("fp32", "int8")
UNKNOWN_ENCODING = ("grid input x = float32(occupied & visible): occupied and visible -> 1, "
                    "free and unknown -> 0; the visibility mask is not a model input")
OUTPUT_MEANING = ("prob (N,1,H,W): probability that each cell is occupied one step (dt) after the "
                  "input grid, in the frame of the input grid; compensation (N,1,H,W), Diff "
                  "models only: tanh output in [-1, 1] added to the grid before the classifier")

# Model-level keys (the same in every graph) and per-graph keys this runtime knows.
MODEL_KEYS = ("format_version", "requires", "package_version", "model_kind", "features",
              "feedback", "tau_i", "tau_p", "dt", "grid_spec", "preprocess", "farneback",
              "model_config", "unknown_encoding", "output_meaning", "precision", "calibration",
              "sensor_limits", "formulation", "fed_back_features", "compensation_prior", "graphs")
GRAPH_KEYS = ("graph", "inputs", "outputs", "state_names", "state_shapes")
# Keys a 1.0 export may lack, with the value they had then.
LATER_KEYS = {"requires": "", "precision": "fp32", "calibration": "", "sensor_limits": "",
              "formulation": "", "fed_back_features": "", "compensation_prior": ""}
# Keys added after 1.0 that change what a runtime must do: an exporter lists them in `requires`.
MUST_UNDERSTAND = ("precision", "calibration", "formulation", "fed_back_features",
                   "compensation_prior")


class ExportFormatError(FormatError):
    """An export directory that is missing, malformed, inconsistent or of a format this runtime
    does not read (names the file)."""


@dataclass(frozen=True)
class GraphSpec(DictConfig):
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
        return {"file": self.file, **super().to_dict()}   # "file" for readers of the manifest

    @classmethod
    def from_dict(cls, d: Any) -> "GraphSpec":
        d = dict(d)
        file = d.pop("file", None)
        spec = from_dict(cls, d)
        if file is not None and file != spec.file:
            raise ConfigError(f"GraphSpec {spec.name!r}: file {file!r} should be {spec.file!r}")
        return spec


@dataclass(frozen=True)
class ModelMetadata(DictConfig):
    """Everything a runtime needs to run an exported model (see the module docstring)."""

    model_kind: str
    features: str
    feedback: str
    tau_i: int
    tau_p: int
    dt: float
    grid_spec: GridSpec
    preprocess: PreprocessConfig
    farneback: FarnebackParams
    model_config: dict[str, Any]
    graphs: tuple[GraphSpec, ...]
    package_version: str
    precision: str = "fp32"
    calibration: Calibration | None = None
    sensor_limits: SensorLimits | None = None
    formulation: Formulation = Formulation()
    fed_back_features: str = "input"
    compensation_prior: str = "none"
    format_version: str = FORMAT_VERSION
    requires: tuple[str, ...] = MUST_UNDERSTAND
    unknown_encoding: str = UNKNOWN_ENCODING
    output_meaning: str = OUTPUT_MEANING
    # Informational keys of a newer minor version that this runtime ignored (not serialised).
    ignored_keys: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.model_kind not in MODEL_KINDS:
            raise ExportFormatError(f"model kind {self.model_kind!r} is not one of {MODEL_KINDS}")
        if self.features not in FEATURE_KINDS:
            raise ExportFormatError(f"motion features {self.features!r} are not one of "
                                    f"{FEATURE_KINDS}")
        if self.precision not in PRECISIONS:
            raise ExportFormatError(f"precision {self.precision!r} is not one of {PRECISIONS}; "
                                    f"a newer ogm-infer may read it")
        if self.feedback not in FEEDBACKS:
            raise ExportFormatError(f"feedback {self.feedback!r} is not one of {FEEDBACKS}")
        conflict = rule_conflict(self.is_diff, self.features, self.fed_back_features,
                                 self.compensation_prior)
        if conflict:
            raise ExportFormatError(conflict)
        if self.tau_i < 1 or self.tau_p < 1 or not self.dt > 0:
            raise ExportFormatError(f"bad timing tau_i={self.tau_i} tau_p={self.tau_p} dt={self.dt}")
        if self.calibration is not None and self.calibration.steps != self.tau_p:
            raise ExportFormatError(f"the calibration has {self.calibration.steps} steps, the model "
                                    f"predicts {self.tau_p}")
        rolling = self.formulation.rolling
        if rolling is not None and rolling.streaming_offset is not None \
                and len(rolling.streaming_offset) != self.tau_p:
            raise ExportFormatError(f"the streaming offset has {len(rolling.streaming_offset)} "
                                    f"steps, the model predicts {self.tau_p}")
        expected = ("diff_learner", "classifier") if self.is_diff else ("net",)
        if tuple(g.name for g in self.graphs) != expected:
            raise ExportFormatError(f"a {self.model_kind} model has graphs {expected}, "
                                    f"got {tuple(g.name for g in self.graphs)}")
        if self.formulation.rolling is not None:
            # Every state tensor must shift by whole cells of its own resolution.
            stride = self.formulation.rolling.stride_cells
            for g in self.graphs:
                for name, (_, h, w) in zip(g.state_names, g.state_shapes):
                    if (stride * h) % self.grid_spec.rows or (stride * w) % self.grid_spec.cols:
                        raise ExportFormatError(
                            f"rolling stride of {stride} cells is not a whole number of cells of "
                            f"{g.name}/{name} ({h}x{w} on a {self.grid_spec.rows}x"
                            f"{self.grid_spec.cols} grid)")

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
            "requires": ",".join(self.requires),
            "package_version": self.package_version,
            "model_kind": self.model_kind,
            "features": self.features,
            "feedback": self.feedback,
            "tau_i": str(self.tau_i),
            "tau_p": str(self.tau_p),
            "dt": repr(float(self.dt)),
            "grid_spec": json.dumps(self.grid_spec.to_dict(), sort_keys=True),
            "preprocess": json.dumps(self.preprocess.to_dict(), sort_keys=True),
            "farneback": json.dumps(self.farneback.to_dict(), sort_keys=True),
            "model_config": json.dumps(self.model_config, sort_keys=True),
            "unknown_encoding": self.unknown_encoding,
            "output_meaning": self.output_meaning,
            "precision": self.precision,
            "calibration": ("" if self.calibration is None
                            else json.dumps(self.calibration.to_dict(), sort_keys=True)),
            "sensor_limits": ("" if self.sensor_limits is None
                              else json.dumps(self.sensor_limits.to_dict(), sort_keys=True)),
            "formulation": json.dumps(self.formulation.to_dict(), sort_keys=True),
            "fed_back_features": self.fed_back_features,
            "compensation_prior": self.compensation_prior,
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
        stripped: dict[str, dict[str, str]] = {}
        for name, props in per_graph.items():
            p = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
            if "format_version" in p:
                check_format_version(p["format_version"], f"{source}/{name}.onnx")
            p = {**LATER_KEYS, **p}
            missing = [k for k in MODEL_KEYS + GRAPH_KEYS if k not in p]
            if missing:
                raise ExportFormatError(f"{source}/{name}.onnx: metadata lacks {PREFIX}{missing}")
            if p["graph"] != name:
                raise ExportFormatError(f"{source}/{name}.onnx: metadata says graph {p['graph']!r}")
            stripped[name] = p
        first_name, first = next(iter(stripped.items()))
        for name, p in stripped.items():
            for k in MODEL_KEYS:
                if p[k] != first[k]:
                    raise ExportFormatError(f"{source}: {name}.onnx and {first_name}.onnx disagree "
                                            f"on {PREFIX}{k}")
        requires = _split(first["requires"])
        ignored = _check_keys(set(first) - set(MODEL_KEYS) - set(GRAPH_KEYS), requires, source)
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
                       preprocess=PreprocessConfig.from_dict(json.loads(first["preprocess"])),
                       farneback=FarnebackParams.from_dict(json.loads(first["farneback"])),
                       model_config=json.loads(first["model_config"]), graphs=tuple(graphs),
                       package_version=first["package_version"],
                       precision=first["precision"],
                       calibration=(Calibration.from_dict(json.loads(first["calibration"]))
                                    if first["calibration"] else None),
                       sensor_limits=(SensorLimits.from_dict(json.loads(first["sensor_limits"]))
                                      if first["sensor_limits"] else None),
                       formulation=(Formulation.from_dict(json.loads(first["formulation"]))
                                    if first["formulation"] else Formulation()),
                       fed_back_features=first["fed_back_features"] or "input",
                       compensation_prior=first["compensation_prior"] or "none",
                       format_version=first["format_version"], requires=requires,
                       unknown_encoding=first["unknown_encoding"],
                       output_meaning=first["output_meaning"], ignored_keys=ignored)
        except ExportFormatError:
            raise
        except (KeyError, ValueError, TypeError) as e:
            raise ExportFormatError(f"{source}: bad metadata value: {e}") from None

    # --- manifest ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        del d["ignored_keys"]
        return d

    @classmethod
    def from_dict(cls, d: Any, source: str = "manifest") -> "ModelMetadata":
        """From the manifest's ``metadata`` record, by the same version and key rule as
        :meth:`from_props`."""
        if not isinstance(d, dict):
            raise ExportFormatError(f"{source}: metadata is not a mapping")
        check_format_version(str(d.get("format_version", "")), source)
        d = {"requires": [], **d}
        requires = tuple(d["requires"])
        known = {f for f in cls.__dataclass_fields__ if f != "ignored_keys"}
        ignored = _check_keys(set(d) - known, requires, source)
        try:
            md = from_dict(cls, {k: v for k, v in d.items() if k in known})
        except ConfigError as e:
            raise ExportFormatError(f"{source}: bad metadata: {e}") from None
        return replace(md, ignored_keys=ignored) if ignored else md


def check_format_version(version: str, source: str) -> tuple[int, int]:
    """``(major, minor)`` of ``version``, or :class:`ExportFormatError` when this runtime cannot
    read that major version (the message says which one it reads)."""
    try:
        parts = tuple(int(v) for v in version.split("."))
        major, minor = (parts + (0,))[:2]
        if len(parts) > 2:
            raise ValueError
    except ValueError:
        raise ExportFormatError(f"{source}: export format version {version!r} is not "
                                f"MAJOR[.MINOR]") from None
    if major != FORMAT_MAJOR:
        newer = "a newer" if major > FORMAT_MAJOR else "an older"
        raise ExportFormatError(f"{source}: export format {version} needs {newer} ogm-infer; this "
                                f"runtime reads format {FORMAT_MAJOR}.x (up to {FORMAT_VERSION})")
    return major, minor


def _check_keys(unknown: set[str], requires: tuple[str, ...], source: str) -> tuple[str, ...]:
    """The compatibility rule for keys this runtime does not know: refuse the required ones,
    return the informational ones (ignored)."""
    known = set(MODEL_KEYS) | set(GRAPH_KEYS)
    not_understood = sorted(set(requires) - known)
    if not_understood:
        raise ExportFormatError(f"{source}: this export requires {[PREFIX + k for k in not_understood]}, "
                                f"which this runtime (format {FORMAT_VERSION}) does not understand; "
                                f"upgrade ogm-infer")
    return tuple(sorted(unknown))


def _split(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def state_output(name: str) -> str:
    """The output that carries state input ``name`` to the next step."""
    return f"new_{name}"


def graph_state_names(props: dict[str, str]) -> tuple[str, ...]:
    """The state inputs one graph's ``metadata_props`` name (none for a graph without ``ogm.*``
    metadata)."""
    return _split(props.get(PREFIX + "state_names", ""))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_export_manifest(export_dir: Path) -> dict[str, Any]:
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
