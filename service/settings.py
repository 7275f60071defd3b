"""Service configuration: one frozen dataclass, filled from defaults, then ``OGM_*`` environment
variables, then command-line flags (later wins)."""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

from .auth import AuthConfigError, DEFAULT_PRINCIPAL, Principal, check_token, parse_token_file
from .runtime import MODES, ConfigError

ENV_PREFIX = "OGM_"
ORIGIN_RE = re.compile(r"https?://[A-Za-z0-9.-]+(:[0-9]{1,5})?")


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
    # Empty: every shipped model (ogm_infer.exported_model.shipped_models()), "default" first.
    # The first entry is the default model of POST /v1/streams.
    models: tuple[ModelSource, ...] = ()
    default_mode: str | None = None   # None: each model's native mode (its formulation's)
    # "auto": OpenVINO bf16 where the CPU has bf16 in hardware, onnxruntime fp32 elsewhere.
    backend: str = "auto"
    # Run-time precision: None = auto with backend "auto", fp32 with a named backend.
    precision: str | None = None
    # onnxruntime intra-op threads of each stream's predictor.
    threads: int = 1
    # Threads running inference; at most this many streams compute at once.
    workers: int = 2
    # Scans accepted but not yet observed, over all streams; more -> 503 + Retry-After.
    max_queue: int = 64
    # Scans waiting on one stream; more -> 429 + Retry-After (the client outruns the model).
    max_pending_per_stream: int = 8
    max_streams: int = 32
    # Open streams of one principal at most, so that one client cannot take every slot.
    max_streams_per_principal: int = 8
    stream_ttl_s: float = 300.0
    max_points: int = 250_000
    # Body of a push; every other route takes at most max_request_body_bytes.
    max_body_bytes: int = 16 * 1024 * 1024
    max_request_body_bytes: int = 64 * 1024
    # Whole body, from the end of the headers: a trickled or short body is answered 408.
    body_timeout_s: float = 10.0
    # A scan that waited longer than this for inference is observed but not forecast (status
    # "stale"); a push may ask for less or more with max_wait_s.
    max_wait_s: float = 1.0
    # Timestamps beyond +-this many seconds are refused (422): no sensor clock reads 1e300.
    max_abs_timestamp_s: float = 1e10
    # This many scans in a row, each more than the model's max_gap_s behind the stream's last
    # timestamp and each after the one before, restart the stream on the new clock (a single
    # late scan stays a 409).
    rewind_after: int = 3
    # Open connections at most (ogm_service.connections): past it a new connection closes the
    # one that has waited longest for a request head; when none waits, it is admitted into a
    # small reserve that answers health only (anything else: 503 + Retry-After).
    max_connections: int = 256
    # A new connection's whole first request head, and each later head from its first byte,
    # within this many seconds (408 and closed; closed when nothing came).
    header_timeout_s: float = 10.0
    # Idle seconds before a keep-alive connection is closed.
    keep_alive_timeout_s: int = 5
    # Web origins ("https://dash.example") whose pages may call this API (CORS); none by
    # default: any request with another Origin, or Sec-Fetch-Site: cross-site, is refused.
    allowed_origins: tuple[str, ...] = ()
    # Authentication: empty means none (every request acts as "anonymous").
    principals: tuple[Principal, ...] = ()
    frame_id: str = "velodyne"
    log_level: str = "info"
    # Process-wide malloc settings applied at start (ogm_infer.allocator): keep each request's
    # large temporaries in the heap, and cap glibc's malloc arenas (0: glibc's default, or
    # MALLOC_ARENA_MAX from the environment). With the default arenas RSS kept rising in a
    # 30-minute soak; with two it stayed flat (docs/SERVICE.md, "Soak and memory").
    keep_freed_memory: bool = True
    malloc_arenas: int = 2

    def __post_init__(self) -> None:
        positive = ("port", "threads", "workers", "max_queue", "max_pending_per_stream",
                    "max_streams", "max_streams_per_principal", "max_points", "max_body_bytes",
                    "max_request_body_bytes", "rewind_after", "max_connections",
                    "keep_alive_timeout_s")
        for name in positive:
            if int(getattr(self, name)) < (0 if name == "port" else 1):
                raise SettingsError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("stream_ttl_s", "body_timeout_s", "header_timeout_s", "max_wait_s",
                     "max_abs_timestamp_s"):
            if not getattr(self, name) > 0:
                raise SettingsError(f"{name} must be positive, got {getattr(self, name)}")
        if self.malloc_arenas < 0:
            raise SettingsError(f"malloc_arenas must be 0 (glibc's default) or more, got "
                                f"{self.malloc_arenas}")
        if self.default_mode is not None and self.default_mode not in MODES:
            raise SettingsError(f"default_mode must be one of {MODES}, got {self.default_mode!r}")
        names = [m.name for m in self.models]
        if len(set(names)) != len(names):
            raise SettingsError(f"model names must be unique, got {names}")
        if len({p.name for p in self.principals}) != len(self.principals):
            raise SettingsError("principal names must be unique")
        for origin in self.allowed_origins:
            if not ORIGIN_RE.fullmatch(origin):
                raise SettingsError(f"allowed origin {origin!r} must be scheme://host[:port], "
                                    "as a browser sends it in Origin (no path)")

    # --- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["models"] = [asdict(m) for m in self.models]
        d["principals"] = [asdict(p) for p in self.principals]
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
        if "principals" in kw:
            kw["principals"] = tuple(p if isinstance(p, Principal) else Principal(**p)
                                     for p in kw["principals"])
        return replace(cls(), **_coerce(kw))

    def redacted(self) -> dict[str, Any]:
        """``to_dict`` with the principals' names only, for logs."""
        d = self.to_dict()
        d["principals"] = [p.name for p in self.principals]
        return d

    @classmethod
    def from_env(cls, environ: Mapping[str, str], base: "ServiceSettings | None" = None
                 ) -> "ServiceSettings":
        """``OGM_<FIELD>`` overrides, e.g. ``OGM_PORT=9000``, ``OGM_MAX_STREAMS=8``;
        ``OGM_MODEL_DIR`` holds one or more ``[NAME=]DIR`` separated by ``os.pathsep``;
        ``OGM_TOKEN`` is one principal's token, ``OGM_TOKEN_FILE`` a file of ``name:token``
        lines (:mod:`ogm_service.auth`)."""
        base = base or cls()
        kw: dict[str, Any] = {}
        for f in fields(cls):
            key = ENV_PREFIX + f.name.upper()
            if f.name == "models":
                key = ENV_PREFIX + "MODEL_DIR"
            if f.name != "principals" and key in environ and environ[key] != "":
                kw[f.name] = environ[key]
        if "models" in kw:
            kw["models"] = tuple(ModelSource.parse(p) for p in kw["models"].split(os.pathsep) if p)
        token, token_file = environ.get(ENV_PREFIX + "TOKEN"), environ.get(ENV_PREFIX + "TOKEN_FILE")
        if token_file:
            kw["principals"] = read_token_file(Path(token_file))
        elif token is not None:
            try:
                kw["principals"] = (Principal(DEFAULT_PRINCIPAL, check_token(token, "OGM_TOKEN")),)
            except AuthConfigError as e:
                raise SettingsError(str(e)) from None
        return replace(base, **_coerce(kw))


def read_token_file(path: Path) -> tuple[Principal, ...]:
    try:
        text = path.read_text()
    except OSError as e:
        raise SettingsError(f"token file {path}: {e.strerror}") from None
    try:
        return parse_token_file(text, f"token file {path}")
    except AuthConfigError as e:
        raise SettingsError(str(e)) from None


def _coerce(kw: dict[str, Any]) -> dict[str, Any]:
    """Strings from the environment or JSON into each field's type, naming a bad field."""
    types = {f.name: f.type for f in fields(ServiceSettings)}
    out: dict[str, Any] = {}
    for name, value in kw.items():
        t = str(types[name])
        try:
            if t == "bool":
                out[name] = _bool(value)
            elif t == "int":
                out[name] = int(value)
            elif t == "float":
                out[name] = float(value)
            elif name in ("models", "principals"):
                out[name] = tuple(value)
            elif t == "tuple[str, ...]":   # from the environment: comma-separated
                items = value.split(",") if isinstance(value, str) else value
                out[name] = tuple(str(v).strip() for v in items if str(v).strip())
            else:
                out[name] = None if value is None else str(value)
        except (TypeError, ValueError) as exc:
            raise SettingsError(f"setting {name}: cannot read {value!r} as {t}") from exc
    return out


_BOOLS = {"1": True, "true": True, "yes": True, "on": True,
          "0": False, "false": False, "no": False, "off": False}


def _bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in _BOOLS:
        return _BOOLS[value.strip().lower()]
    raise ValueError(f"not a boolean: {value!r}")
