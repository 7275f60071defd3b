"""The models the service offers, and how the service calls the runtime.

Each model is loaded once (one runtime ``StreamingPredictor`` whose onnxruntime sessions every
stream of that model shares through ``new_stream``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .runtime import (MODES, SHIPPED_MODELS_DIR, SensorSetup, SessionConfig, StreamConfig,
                      StreamError, StreamingPredictor, resolve_export_dir, shipped_models)
from .scheduler import Step
from .schemas import ModelMetadataBody, TensorMeta
from .settings import ModelSource, ServiceSettings


class UnknownModel(KeyError):
    def __init__(self, name: str, known: list[str]) -> None:
        super().__init__(name)
        self.name, self.known = name, known

    def __str__(self) -> str:
        return f"no model {self.name!r}; this service offers {self.known}"


@dataclass
class ModelEntry:
    name: str
    path: Path
    prototype: StreamingPredictor

    @property
    def version(self) -> str:
        """Short digest of the export's files (their sha256 in the manifest)."""
        files = self.prototype.model.manifest.get("files", {})
        blob = "".join(f"{k}={files[k]};" for k in sorted(files))
        return hashlib.sha256(blob.encode()).hexdigest()[:12]

    def new_predictor(self, mode: str | None, output_frame: str = "ego",
                      sensor: dict[str, Any] | None = None) -> StreamingPredictor:
        """A stream in ``mode`` (None: the model's own) for the sensor fields ``sensor`` gives
        (None: the model's own setup); ConfigMismatch for a mode the model was not trained for
        or a setup outside its sensor limits, ConfigError for a malformed setup."""
        return self.prototype.new_stream(StreamConfig(mode=mode, output_frame=output_frame),
                                         sensor=self.sensor_setup(sensor))

    def sensor_setup(self, sensor: dict[str, Any] | None) -> SensorSetup | None:
        """The model's own setup with the fields ``sensor`` gives replaced (None: its own)."""
        return (None if not sensor else
                SensorSetup.from_request(self.prototype.preprocess.sensor_setup(), sensor))

    def kserve_metadata(self) -> ModelMetadataBody:
        m = self.prototype.model.metadata
        backend = self.prototype.model.backend
        H, W = m.grid_spec.shape
        outputs = [TensorMeta("probs", "FP32", [m.tau_p, H, W]),
                   TensorMeta("no_evidence", "BOOL", [H, W]),
                   TensorMeta("timestamps", "FP64", [m.tau_p])]
        if m.is_diff:
            outputs.append(TensorMeta("compensation", "FP32", [m.tau_p, H, W]))
        return ModelMetadataBody(
            name=self.name, versions=[self.version], platform=f"{backend.name}_onnx",
            inputs=[TensorMeta("points", "FP32", [-1, 4]), TensorMeta("pose", "FP64", [3]),
                    TensorMeta("timestamp", "FP64", [1])],
            outputs=outputs,
            parameters={"model_kind": m.model_kind, "features": m.features,
                        "feedback": m.feedback, "tau_i": m.tau_i, "tau_p": m.tau_p,
                        "dt": m.dt, "grid_spec": m.grid_spec.to_dict(),
                        "preprocess": m.preprocess.to_dict(),
                        "modes": [mode for mode in m.formulation.modes if mode in MODES],
                        "formulation": m.formulation.to_dict(),
                        "calibration": None if m.calibration is None else m.calibration.to_dict(),
                        "package_version": m.package_version,
                        # int8 is the export's (precision), bf16 a run-time choice (backend).
                        "precision": m.precision, "backend": backend.name,
                        "backend_precision": backend.precision,
                        # What the backend request resolved to and why (the CPU features read).
                        "backend_choice": self.prototype.model.backend_choice.to_dict()})


class ModelCatalog:
    def __init__(self, settings: ServiceSettings) -> None:
        # Shipped models by their directories, not their names: a folder called "default" in
        # the working directory must not stand in for the shipped one.
        self._sources = settings.models or tuple(
            ModelSource(n, str(SHIPPED_MODELS_DIR / n)) for n in shipped_models())
        self._threads = settings.threads
        self._backend = settings.backend
        self._precision = settings.precision
        self._entries: dict[str, ModelEntry] = {}

    @property
    def default_name(self) -> str:
        return self._sources[0].name

    @property
    def loaded(self) -> bool:
        return bool(self._entries)

    def load(self) -> None:
        """Load every model (blocking); again is a no-op. Raises the runtime's
        ExportFormatError naming a bad directory."""
        if self._entries:
            return
        entries = {}
        for src in self._sources:
            path = resolve_export_dir(src.path)
            session = SessionConfig(intra_op_threads=self._threads, precision=self._precision)
            proto = StreamingPredictor.from_export_dir(str(path), backend=self._backend,
                                                          session=session)
            entries[src.name] = ModelEntry(src.name, path, proto)
        self._entries = entries

    def backend_choices(self) -> dict[str, dict[str, Any]]:
        """Per loaded model, what its backend request resolved to and why."""
        return {n: e.prototype.model.backend_choice.to_dict() for n, e in self._entries.items()}

    def backend_summary(self) -> str:
        """The start log's line: the choice, once per distinct one."""
        lines = {e.prototype.model.backend_choice.summary() for e in self._entries.values()}
        return "; ".join(sorted(lines))

    def names(self) -> list[str]:
        return [s.name for s in self._sources]

    def get(self, name: str) -> ModelEntry:
        try:
            return self._entries[name]
        except KeyError:
            raise UnknownModel(name, self.names()) from None

    @staticmethod
    def execute(predictor: StreamingPredictor, steps: list[Step]) -> list[Any]:
        """Push a stream's batch in order (see :mod:`ogm_service.scheduler`): per scan its
        PushResult, or the StreamError the runtime raised (which left the stream unchanged).
        A restart drops the history first: the scan was admitted as the start of a new clock
        (``ogm_service.registry.admit_timestamp``), which the old history cannot be mixed with."""
        out: list[Any] = []
        for st in steps:
            if st.restart:
                predictor.reset()
            try:
                res = predictor.push(st.scan.points, st.scan.pose, st.scan.timestamp,
                                     forecast=st.forecast)
            except StreamError as e:
                out.append(e)
                continue
            if st.restart:
                res.reset, res.reason = True, st.restart
            out.append(res)
        return out

