"""How a model was trained to carry its recurrent state, and which runtime modes that allows.

Written once for training, export and the runtime (the export format's ``ogm.formulation`` key):

* ``segment`` (the paper's protocol): trained from zero state on ``tau_i + tau_p`` frame windows
  warped into the ego frame of their ``tau_i``-th scan. It runs ``exact`` only: its state was
  never carried from one scan to the next in training.
* ``rolling``: trained over whole drives with the state carried, in a frame with
  fixed axes (the heading at the last anchor) whose origin moves only in whole lattice steps of
  ``stride_cells`` cells; the state shifts by whole cells with zero fill, and the frame is
  re-anchored when the heading has drifted past ``reanchor_deg`` (the new frame's init-phase
  starts at the trigger scan and answers from ``reanchor_lag`` scans later). Its native mode is
  ``streaming``; ``exact`` (the paper's protocol, zero state every scan) also runs it, since
  every trained stream starts from zero state in its first scan's frame.

A model is refused (:class:`~ogm_infer.errors.ConfigMismatch`) in a mode its formulation does
not list; with no mode asked for, a stream runs the formulation's native mode.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from .config_dict import DictConfig
from .errors import ConfigError, ConfigMismatch

SEGMENT = "segment"
ROLLING = "rolling"
FORMULATIONS = (SEGMENT, ROLLING)
EXACT = "exact"
STREAMING = "streaming"
# The runtime's modes (ogm_infer.stream), and those each formulation may run, native mode first.
MODES = (EXACT, STREAMING)
MODES_OF = {SEGMENT: (EXACT,), ROLLING: (STREAMING, EXACT)}


OPTIONAL_ROLLING = ("max_age", "streaming_offset")   # written only when set


@dataclass(frozen=True)
class RollingConfig(DictConfig):
    """The rolling frame's lattice and re-anchoring: training and the runtime must use the same."""

    stride_cells: int = 4        # lattice step in grid cells: a multiple of the encoder's stride
    reanchor_deg: float = 15.0   # heading drift from the anchor that triggers a re-anchor
    reanchor_lag: int = 2        # scans from the trigger until the new frame answers (>= 1)
    # Also re-anchor when the answering anchor has observed this many scans (None: never). The
    # carried state is then never older than max_age + reanchor_lag scans: a long stop or a
    # straight road no longer carries one state past the stream lengths it was trained on.
    max_age: int | None = None
    # Per forecast step, a logit offset streaming adds to the output it returns (None: none),
    # fitted after training on validation drives (ogm-calibrate streaming). Streaming's
    # answering state has observed more scans than exact mode's tau_i, and the longer a state
    # has observed the more conservatively it answers; the offset moves its decision at 0.5 to
    # the share of occupied cells exact mode's decision finds on the same scans. Never fed back.
    streaming_offset: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.stride_cells < 1:
            raise ConfigError(f"stride_cells must be positive, got {self.stride_cells}")
        if not 0.0 < self.reanchor_deg < 180.0:
            raise ConfigError(f"reanchor_deg must be in (0, 180), got {self.reanchor_deg}")
        if self.reanchor_lag < 1:
            raise ConfigError(f"reanchor_lag must be at least 1, got {self.reanchor_lag}")
        if self.max_age is not None and self.max_age <= self.reanchor_lag:
            raise ConfigError(f"max_age must exceed reanchor_lag ({self.reanchor_lag}), got "
                              f"{self.max_age}")
        if self.streaming_offset is not None:
            offset = tuple(float(v) for v in self.streaming_offset)
            if not offset or not all(math.isfinite(v) for v in offset):
                raise ConfigError(f"streaming_offset must be finite logits, one per forecast "
                                  f"step, got {self.streaming_offset}")
            object.__setattr__(self, "streaming_offset", offset)

    def to_dict(self) -> dict[str, Any]:
        # max_age and streaming_offset only when set: records written before they existed stay
        # equal to today's, and a runtime that does not know one refuses (unknown key) only a
        # model that needs it.
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self)
                if (v := getattr(self, f.name)) is not None or f.name not in OPTIONAL_ROLLING}


@dataclass(frozen=True)
class Formulation(DictConfig):
    """``kind`` (:data:`FORMULATIONS`) and, for ``rolling``, its lattice and re-anchor rule."""

    kind: str = SEGMENT
    rolling: RollingConfig | None = None

    def __post_init__(self) -> None:
        if self.kind not in FORMULATIONS:
            raise ConfigError(f"formulation must be one of {FORMULATIONS}, got {self.kind!r}")
        if (self.kind == ROLLING) != (self.rolling is not None):
            raise ConfigError(f"a {self.kind!r} formulation "
                              f"{'needs' if self.kind == ROLLING else 'takes no'} rolling settings")

    @classmethod
    def make_rolling(cls, **settings) -> "Formulation":
        return cls(kind=ROLLING, rolling=RollingConfig(**settings))

    @property
    def modes(self) -> tuple[str, ...]:
        return MODES_OF[self.kind]

    @property
    def default_mode(self) -> str:
        return self.modes[0]

    def check_mode(self, mode: str) -> None:
        """Refuse a mode this formulation was not trained for, naming both."""
        if mode not in self.modes:
            needs = [k for k, modes in MODES_OF.items() if mode in modes]
            raise ConfigMismatch(
                f"mode {mode!r} needs a model trained in the {' or '.join(map(repr, needs))} "
                f"formulation; this model was trained in the {self.kind!r} formulation, which "
                f"runs modes {list(self.modes)}")
