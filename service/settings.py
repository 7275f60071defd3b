"""Service configuration: one frozen dataclass, filled from defaults, then ``OGM_*`` environment
variables, then command-line flags (later wins)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping

from ogm_infer.errors import ConfigError
from ogm_infer.predictor import MODES as RUNTIME_MODES

ENV_PREFIX = "OGM_"
MODES = tuple(RUNTIME_MODES)   # the CLI's choices are the runtime's modes


class SettingsError(ConfigError):
    """A setting has a value the service cannot run with; the message names the setting."""


@dataclass(frozen=True)
class ModelSource:
    """A model the service offers: an export directory under a name clients use."""

    name: str
    path: str

    @classmethod
    def parse(cls, text: str) -> "ModelSource":
        """``NAME=DIR`` or ``DIR`` (the name is then the directory's base name)."""
        name, sep, path = text.partition("=")
        if not sep:
            path = name
            name = os.path.basename(os.path.normpath(path))
        if not name or not path:
            raise SettingsError(f"model must be NAME=DIR or DIR, got {text!r}")
        return cls(name=name, path=path)


@dataclass(frozen=True)
class ServiceSettings:
    host: str = "127.0.0.1"
    port: int = 8000
    # Empty: the shipped default export (ogm_infer.model_dir()). The first entry is the default
    # model of POST /v1/streams.
    models: tuple[ModelSource, ...] = ()
    default_mode: str | None = None   # None: each model's native mode (its formulation's)
    backend: str = "onnxruntime"
    # onnxruntime intra-op threads of each stream's predictor.
    threads: int = 1
    # Threads running inference; at most this many streams compute at once.
    workers: int = 2
    # Scans accepted but not yet observed, over all streams; more -> 503 + Retry-After.
    max_queue: int = 64
    # Scans waiting on one stream; more -> 429 + Retry-After (the client outruns the model).
    max_pending_per_stream: int = 8
    max_streams: int = 32
    stream_ttl_s: float = 300.0
    max_points: int = 250_000
    max_body_bytes: int = 16 * 1024 * 1024
    retry_after_s: int = 1
    # Bearer token for every route but /v2/health/*; None: no authentication.
    token: str | None = None
    frame_id: str = "velodyne"
    log_level: str = "info"

    def __post_init__(self) -> None:
        positive = ("port", "threads", "workers", "max_queue", "max_pending_per_stream",
                    "max_streams", "max_points", "max_body_bytes", "retry_after_s")
        for name in positive:
            if int(getattr(self, name)) < (0 if name == "port" else 1):
                raise SettingsError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.stream_ttl_s > 0:
            raise SettingsError(f"stream_ttl_s must be positive, got {self.stream_ttl_s}")
        if self.default_mode is not None and self.default_mode not in MODES:
            raise SettingsError(f"default_mode must be one of {MODES}, got {self.default_mode!r}")
        if self.token is not None and not self.token.strip():
            raise SettingsError("token is empty; leave it unset to disable authentication")
        names = [m.name for m in self.models]
        if len(set(names)) != len(names):
            raise SettingsError(f"model names must be unique, got {names}")

    # --- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["models"] = [asdict(m) for m in self.models]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ServiceSettings":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise SettingsError(f"unknown settings {sorted(unknown)}")
        kw = dict(d)
        if "models" in kw:
            kw["models"] = tuple(m if isinstance(m, ModelSource) else ModelSource(**m)
                                 for m in kw["models"])
        return replace(cls(), **_coerce(kw))

    def redacted(self) -> dict[str, Any]:
        """``to_dict`` without the token, for logs."""
        d = self.to_dict()
        if d["token"] is not None:
            d["token"] = "***"
        return d

    @classmethod
    def from_env(cls, environ: Mapping[str, str], base: "ServiceSettings | None" = None
                 ) -> "ServiceSettings":
        """``OGM_<FIELD>`` overrides, e.g. ``OGM_PORT=9000``, ``OGM_MAX_STREAMS=8``;
        ``OGM_MODEL_DIR`` holds one or more ``[NAME=]DIR`` separated by ``os.pathsep``."""
        base = base or cls()
        kw: dict[str, Any] = {}
        for f in fields(cls):
            key = ENV_PREFIX + f.name.upper()
            if f.name == "models":
                key = ENV_PREFIX + "MODEL_DIR"
            if key in environ and environ[key] != "":
                kw[f.name] = environ[key]
        if "models" in kw:
            kw["models"] = tuple(ModelSource.parse(p) for p in kw["models"].split(os.pathsep) if p)
        return replace(base, **_coerce(kw))


def _coerce(kw: dict[str, Any]) -> dict[str, Any]:
    """Strings from the environment or JSON into each field's type, naming a bad field."""
    types = {f.name: f.type for f in fields(ServiceSettings)}
    out: dict[str, Any] = {}
    for name, value in kw.items():
        t = str(types[name])
        try:
            if t == "int":
                out[name] = int(value)
            elif t == "float":
                out[name] = float(value)
            elif name == "models":
                out[name] = tuple(value)
            else:
                out[name] = None if value is None else str(value)
        except (TypeError, ValueError) as exc:
            raise SettingsError(f"setting {name}: cannot read {value!r} as {t}") from exc
    return out
