"""What a stream mode is: given what it needs (:class:`ModeContext`), it turns a validated push
into a forecast and the value it carries to the next scan (:class:`ModeOutcome`), without
touching the stream, which commits the outcome only once the mode has returned."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from ..exported_model import ExportedModel
from ..scan_to_grid import GridBuilder
from .config import StreamConfig
from .forecast import Forecast
from .reanchor import ReanchorWorker
from .validation import AcceptedScan


class Carry(Protocol):
    """What a mode carries from one scan to the next: an immutable value, replaced per push."""

    @property
    def recurrent_state(self) -> dict[str, np.ndarray]:
        """The recurrent state the next scan starts from (read-only)."""
        ...

    def cancel(self) -> None:
        """Stop background work of a carry the stream drops (a reset)."""
        ...


@dataclass(frozen=True)
class ModeContext:
    """What a mode runs with: the loaded model, the stream's grid builder (the model's
    preprocessing for the stream's sensor) and configuration, and the re-anchor worker of the
    model's streams."""

    model: ExportedModel
    builder: GridBuilder
    config: StreamConfig
    worker: ReanchorWorker


@dataclass(frozen=True)
class ModeOutcome:
    """One push as a mode ran it: the forecast (None while warming up or when not asked for),
    the carry for the next scan, the network steps run on the caller's thread and those of the
    re-anchor this push switched to (run on the worker)."""

    forecast: Forecast | None
    carry: Carry | None = None
    steps: int = 0
    background_steps: int = 0


class Mode(Protocol):
    """How a stream turns its history into steps."""

    name: ClassVar[str]
    needs_grids: ClassVar[bool]     # False: the mode rasterises the scans' points itself

    def push(self, history: tuple[AcceptedScan, ...], carry: Carry | None,
             want_forecast: bool) -> ModeOutcome:
        """Run the push of ``history[-1]`` (``history``: the stream's last scans, at least the
        last ``tau_i`` and the one before it when there are) from ``carry`` (None at a
        (re)start). Raises on failure, leaving ``carry`` usable as it was."""
        ...
