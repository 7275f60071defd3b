"""What one push returns."""

from __future__ import annotations

from dataclasses import dataclass

from .forecast import Forecast


@dataclass
class PushResult:
    forecast: Forecast | None         # None while warming up, or when not asked for
    frames_seen: int                  # scans accepted since the stream (re)started
    reset: bool = False               # this scan restarted the stream
    reason: str | None = None         # why it restarted
    forecast_requested: bool = True   # False: an observe-only push
    steps: int = 0                    # network steps this push ran on the caller's thread
    background_steps: int = 0         # steps of the re-anchor this push switched to (worker)

    @property
    def warming_up(self) -> bool:
        return self.forecast_requested and self.forecast is None
