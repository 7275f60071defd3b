"""An exported model as the runtime sees it: the step graphs behind one backend, zero states,
input checks, and where export directories are found.

The format of an export directory (files, ``ogm.*`` metadata keys, versions) is defined in
:mod:`ogm_infer.export_format`; the backends that run its graphs in :mod:`ogm_infer.backends`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .backends import AUTO, Backend, BackendChoice, SessionConfig, open_backend
from .cpu_features import CpuFeatures
from .errors import ConfigMismatch, InputError
from .export_format import (MANIFEST, ExportFormatError, ModelMetadata, read_export_manifest,
                            state_output)
from .features import FarnebackParams
from .geometry import GridSpec
from .scan_to_grid import PreprocessConfig
from .sensor import EvaluationOverride, SensorSetup
from .sensor_preprocess import AcceptedSetup, accept_setup

# Exports that ship inside the package, one directory per name (``default``, ``realtime``).
SHIPPED_MODELS_DIR = Path(__file__).resolve().parent / "shipped_models"
DEFAULT_MODEL = "default"
DEFAULT_MODEL_DIR = SHIPPED_MODELS_DIR / DEFAULT_MODEL


class InvalidModelInput(InputError):
    """A tensor fed to a step graph with the wrong name, shape or dtype."""


class UnknownModelError(ExportFormatError):
    """A model named that is neither an export directory nor a shipped model."""


def shipped_models() -> list[str]:
    """Names of the exports shipped in the package, the default first."""
    if not SHIPPED_MODELS_DIR.is_dir():
        return []
    names = [p.name for p in SHIPPED_MODELS_DIR.iterdir() if (p / MANIFEST).is_file()]
    return sorted(names, key=lambda n: (n != DEFAULT_MODEL, n))


def resolve_export_dir(model: str | Path | None = None) -> Path:
    """The export directory of ``model``: a path to one, or the name of a shipped model
    (:func:`shipped_models`); None is the shipped ``default``.

    A path that holds an export wins over a shipped name, so ``./default`` with a manifest is
    that directory, as a local folder wins over a hub name elsewhere. None never looks in the
    working directory."""
    d = DEFAULT_MODEL_DIR if model is None else Path(model)
    if (d / MANIFEST).is_file():
        return d
    shipped = SHIPPED_MODELS_DIR / str(model)
    if d.name == str(model) and (shipped / MANIFEST).is_file():
        return shipped
    if d.is_dir():
        raise ExportFormatError(f"{d}: export directory has no {MANIFEST} "
                                f"(run ogm-export CHECKPOINT --out {d})")
    raise UnknownModelError(f"{d}: no such export directory, and not a shipped model "
                            f"(shipped: {', '.join(shipped_models()) or 'none'})")


@dataclass
class StepOutput:
    """One model step for a batch: ``prob`` and ``compensation`` are ``(N, H, W)``. ``motion``:
    the constant-velocity extrapolation of each input (``ogm_infer.advection.ConstantVelocity``)
    when the step computed one for its compensation prior, so that the prediction phase after
    it reuses the flow instead of computing it again."""

    prob: np.ndarray
    compensation: np.ndarray | None
    state: dict[str, np.ndarray] = field(default_factory=dict)
    motion: tuple[Any, ...] | None = None


def with_prior(compensation: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """The classifier's compensation input: the learner's ``(N, 1, H, W)`` plus a prior
    ``(N, H, W)``, clipped to the learner's own range [-1, 1]."""
    out = np.add(compensation, prior[:, None])
    return np.clip(out, -1.0, 1.0, out=out)


class ExportedModel:
    """A loaded export directory behind one backend; runs one time step for a batch.

    State is a flat dict keyed ``"<graph>/<state name>"`` (e.g. ``"net/h_0"``,
    ``"classifier/c_0"``), each ``(N, C, h, w)`` float32.
    """

    def __init__(self, export_dir: Path, metadata: ModelMetadata, manifest: dict[str, Any],
                 backend: Backend, backend_choice: BackendChoice | None = None) -> None:
        self.export_dir = export_dir
        self.metadata = metadata
        self.manifest = manifest
        self.backend = backend
        # Read once: step() checks every state tensor against them, tau_p times a scan.
        self._state_shapes = {f"{g.name}/{n}": s for g in metadata.graphs
                              for n, s in zip(g.state_names, g.state_shapes)}
        self._graph_states = tuple(tuple((f"{g.name}/{n}", n, state_output(n)) for n in g.state_names)
                                   for g in metadata.graphs)
        # What the backend request resolved to and why (metrics, metadata, the start log); a
        # backend handed over as an object was chosen by its caller.
        self.backend_choice = backend_choice or BackendChoice(
            backend.name, backend.name, backend.precision, CpuFeatures.detect(),
            "passed in by the caller")

    @classmethod
    def load(cls, export_dir: str | Path | None = None, backend: str = AUTO,
             session: SessionConfig = SessionConfig()) -> "ExportedModel":
        """``backend``: a registered name, or ``"auto"`` (the default): OpenVINO bf16 where the
        CPU has bf16 in hardware and OpenVINO is installed, onnxruntime fp32 elsewhere
        (:func:`ogm_infer.backends.choose_backend`)."""
        d = resolve_export_dir(export_dir)
        manifest = read_export_manifest(d)
        listed = ModelMetadata.from_dict(manifest.get("metadata"), str(d / MANIFEST))
        be, choice = open_backend(backend, d, [g.name for g in listed.graphs], session)
        metadata = ModelMetadata.from_props(be.props, str(d))
        if listed != metadata:
            raise ExportFormatError(f"{d / MANIFEST}: metadata differs from the graphs' metadata_props")
        for g in metadata.graphs:
            ins, outs = be.io[g.name]
            if tuple(ins) != g.inputs or tuple(outs) != g.outputs:
                raise ExportFormatError(f"{d / g.file}: tensors {ins} -> {outs} differ from its "
                                        f"metadata {list(g.inputs)} -> {list(g.outputs)}")
        model = cls(d, metadata, manifest, be, choice)
        if session.warmup:
            model.warmup()
        return model

    # --- configuration from metadata ---------------------------------------------------------
    @property
    def spec(self) -> GridSpec:
        return self.metadata.grid_spec

    @property
    def preprocess(self) -> PreprocessConfig:
        return self.metadata.preprocess

    def check_config(self, spec: GridSpec | None = None, preprocess: PreprocessConfig | None = None,
                     farneback: FarnebackParams | None = None) -> None:
        """Refuse a caller's configuration that differs from the one the model was trained with."""
        if spec is not None and spec != self.spec:
            raise ConfigMismatch(f"grid spec {spec} differs from the model's {self.spec}")
        if preprocess is not None and preprocess != self.metadata.preprocess:
            ours = self.metadata.preprocess.to_dict()
            diff = {k: (v, ours.get(k)) for k, v in preprocess.to_dict().items() if ours.get(k) != v}
            raise ConfigMismatch(f"preprocessing differs from the model's (yours, model's): {diff}")
        if farneback is not None and farneback != self.metadata.farneback:
            raise ConfigMismatch(f"Farneback parameters {farneback} differ from the model's "
                                 f"{self.metadata.farneback}")

    def preprocess_for(self, sensor: SensorSetup | None,
                       override: EvaluationOverride | None = None) -> PreprocessConfig:
        """The model's preprocessing for a sensor setup: its own when ``sensor`` is None or its
        own setup; another setup's (:func:`ogm_infer.sensor_preprocess.preprocess_for_setup`)
        only when the model's ``sensor_limits`` accept it, else
        :class:`~ogm_infer.sensor.SetupOutsideLimits` naming each limit, the setup's value and
        what the model accepts. ``override`` (evaluation only) builds a refused setup anyway;
        :meth:`accept_setup` also returns what was outside."""
        return self.accept_setup(sensor, override).preprocess

    def accept_setup(self, sensor: SensorSetup | None,
                     override: EvaluationOverride | None = None) -> AcceptedSetup:
        """:meth:`preprocess_for` with what of ``sensor`` lay outside the model's limits and the
        override it was built under (:func:`~ogm_infer.sensor_preprocess.accept_setup`)."""
        return accept_setup(self.preprocess, self.metadata.sensor_limits, sensor, override)

    def state_shapes(self) -> dict[str, tuple[int, int, int]]:
        return dict(self._state_shapes)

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
             state: dict[str, np.ndarray], prior: np.ndarray | None = None) -> StepOutput:
        """One time step: ``grid`` ``(N, H, W)``, ``features`` ``(N, 2, H, W)`` or None;
        ``prior`` ``(N, H, W)`` (Diff models) is added to the learner's compensation, clipped to
        [-1, 1], before the classifier (the step reports that sum as its compensation)."""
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
        shapes = self._state_shapes
        if state.keys() != shapes.keys():
            raise InvalidModelInput(f"state keys {sorted(state)} differ from {sorted(shapes)}")
        for k, s in shapes.items():
            self._check(k, state[k], (n, *s))
        if prior is not None:
            if not m.is_diff:
                raise InvalidModelInput("an ED model has no compensation to add a prior to")
            self._check("prior", prior, (n, H, W))
        return self.run_step(grid, features, state, prior)

    def run_step(self, grid: np.ndarray, features: np.ndarray | None,
                 state: dict[str, np.ndarray], prior: np.ndarray | None = None) -> StepOutput:
        """:meth:`step` without its input checks, for a loop whose inputs are of the shapes and
        dtypes a checked step already had: that step's outputs and arrays made like its inputs
        (the prediction phase after its first step)."""
        m = self.metadata
        g4 = grid[:, None]
        feeds = {"grid": g4}
        if features is not None:
            feeds["features"] = features
        out, new_state = self._run_graph(0, feeds, state)
        if not m.is_diff:
            return StepOutput(out["prob"][:, 0], None, new_state)
        comp = out["compensation"]
        if prior is not None:
            comp = with_prior(comp, prior)
        out2, classifier_state = self._run_graph(1, {"grid": g4, "compensation": comp}, state)
        return StepOutput(out2["prob"][:, 0], comp[:, 0], {**new_state, **classifier_state})

    def _run_graph(self, index: int, feeds: dict[str, np.ndarray], state: dict[str, np.ndarray]
                  ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Step graph ``index`` on ``feeds`` and its part of ``state``, unchecked (:meth:`step`
        checks them): its outputs, and its new state keyed as ``state`` is."""
        names = self._graph_states[index]
        out = self.backend.run(self.metadata.graphs[index].name,
                               {**feeds, **{n: state[key] for key, n, _ in names}})
        return out, {key: out[new] for key, _, new in names}

    def warmup(self) -> None:
        """One step at batch 2 so first-call allocation and kernel selection happen at load."""
        H, W = self.spec.shape
        feats = None if self.metadata.features == "none" else np.zeros((2, 2, H, W), np.float32)
        self.step(np.zeros((2, H, W), np.float32), feats, self.zero_state(2))
