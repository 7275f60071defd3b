"""A stream's configuration: its mode, the limits a push is checked against, where forecasts are
given, and how a re-anchor runs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..config_dict import DictConfig
from ..errors import ConfigError
from ..formulation import MODES

OUTPUT_FRAMES = ("ego", "rolling")

# Incremental mode carried a segment model's state, bilinearly warped, from scan to scan: the
# networks never saw such a state in training and it lost 12-16 points of %TP/%TN against exact.
# A configuration written for it is told so, not merely that a name or key is unknown.
_REMOVED = f"incremental mode was removed; the modes are {', '.join(MODES)}"
_REMOVED_KEYS = ("reanchor_every",)   # served incremental mode only


@dataclass(frozen=True)
class StreamConfig(DictConfig):
    """Per-stream behaviour. Limits are deliberately loose: they catch broken localisation
    (a pose teleporting tens of metres), not hard braking."""

    mode: str | None = None           # None: the model's native mode (its formulation's)
    max_gap_s: float = 0.5            # a longer gap between scans restarts the stream
    max_speed_mps: float = 70.0       # translation allowed per scan: max_speed * gap + slack
    max_yaw_rate: float = 3.0         # rad/s; rotation allowed: max_yaw_rate * gap + slack
    jump_slack_m: float = 0.5
    jump_slack_rad: float = 0.1
    output_frame: str = "ego"         # streaming: "ego" (frame t0) or "rolling" (the rolling frame)
    reanchor_async: bool = True       # streaming: re-anchors on a worker thread, else in slices
    # Streaming: a re-anchor's scans wait for StreamingPredictor.run_idle, which the caller runs
    # between scans (after a forecast, until the next scan is due), instead of taking the
    # worker or slices of the pushes; what is left at the switch runs then. Takes precedence
    # over reanchor_async: no worker shares the cores with the next forecast.
    reanchor_idle: bool = False

    def __post_init__(self) -> None:
        if self.mode == "incremental":
            raise ConfigError(_REMOVED)
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.output_frame not in OUTPUT_FRAMES:
            raise ConfigError(f"output_frame must be one of {OUTPUT_FRAMES}, "
                              f"got {self.output_frame!r}")
        for name in ("max_gap_s", "max_speed_mps", "max_yaw_rate"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.jump_slack_m < 0 or self.jump_slack_rad < 0:
            raise ConfigError("slacks must be non-negative")

    @classmethod
    def from_dict(cls, d: Any) -> "StreamConfig":
        if isinstance(d, Mapping):
            removed = sorted(k for k in _REMOVED_KEYS if k in d)
            if removed:
                raise ConfigError(f"StreamConfig: {removed} served incremental mode only: {_REMOVED}")
        return super().from_dict(d)
