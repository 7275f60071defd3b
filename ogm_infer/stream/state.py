"""Everything a stream holds between pushes, as one immutable value: a push computes the next one
in full and the stream commits it by one assignment, so a push that raises leaves it as it was."""

from __future__ import annotations

from dataclasses import dataclass

from .mode import Carry
from .validation import AcceptedScan


@dataclass(frozen=True)
class StreamState:
    """The last scans (at least the last ``tau_i``, and the one before them: the gap a
    dropped scan leaves), the scans accepted since the stream (re)started, and the mode's carry
    (None for exact mode, or before the first scan)."""

    history: tuple[AcceptedScan, ...] = ()
    frames_seen: int = 0
    carry: Carry | None = None
