"""Where a streaming forecast's rolling frame stood against the sensor, and %TP by it.

Streaming mode runs its recurrence in a rolling frame (:mod:`ogm_infer.rolling`) whose axes are
the anchor's, re-anchored when the heading has drifted past ``reanchor_deg`` or the anchor has
seen ``max_age`` scans. :class:`FrameOffsets` steps the same re-anchor schedule over the scans'
poses (a pure function of them), so for a model of the rolling formulation every forecast, in
either mode, gets the heading offset streaming mode's answering frame has at its t0 and the scans
since that frame's anchor; the forecasts' prediction-frame counts are pooled into %TP per band of
heading offset (``ogm-predict``'s ``rolling_frame`` report). On slowly turning drives the bands of
1 degree and more hold forecasts that lose points of %TP against exact mode (docs/EXPERIMENTS.md,
"Streaming on real roads"): streaming's band %TP minus exact's on the same drive is the figure
to watch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ogm_infer.formulation import RollingConfig
from ogm_infer.geometry import GridSpec, Pose2D
from ogm_infer.rolling import FrameSchedule
from .metrics import REGIONS, FIELDS, SegmentCounts

# Bands of heading offset (degrees); the last is open above. A rolling frame re-anchors past
# reanchor_deg (15 for the shipped models), so offsets above it do not occur.
OFFSET_BANDS_DEG = (0.0, 1.0, 2.5, 5.0, 10.0)
_TP, _FN = FIELDS.index("tp"), FIELDS.index("fn")


@dataclass(frozen=True)
class FrameOffset:
    """Streaming mode's answering rolling frame against the sensor at one scan."""

    heading_deg: float        # |sensor yaw - frame yaw|
    anchor_age: int           # scans received since the scan whose pose is the anchor


class FrameOffsets:
    """The rolling frame of a stream of a model's formulation, scan by scan, from poses alone."""

    def __init__(self, spec: GridSpec, rolling: RollingConfig) -> None:
        self.spec, self.rolling = spec, rolling
        self.restart()

    def restart(self) -> None:
        """The stream restarted (a gap past ``max_gap_s``): a new anchor at the next scan."""
        self.schedule = FrameSchedule(self.spec, self.rolling)

    def push(self, pose: Pose2D) -> FrameOffset:
        """The answering frame against the sensor once the scan at ``pose`` is received."""
        self.schedule, _ = self.schedule.push(pose)
        active = self.schedule.active
        return FrameOffset(active.anchor.drift(pose), self.schedule.count - 1 - active.started)


def band_of(heading_deg: float) -> int:
    return int(np.searchsorted(OFFSET_BANDS_DEG, heading_deg, side="right")) - 1


def summarize_rolling_frame(scored: Sequence[SegmentCounts],
                            offsets: Sequence[FrameOffset]) -> dict[str, Any]:
    """The offsets' distribution and %TP (all visible cells, prediction frames, pooled over the
    forecasts of a band) per band of heading offset; ``scored[k]`` is the forecast of
    ``offsets[k]``."""
    if len(scored) != len(offsets):
        raise ValueError(f"{len(scored)} scored forecasts but {len(offsets)} frame offsets")
    a = REGIONS.index("all")
    tp = np.zeros(len(OFFSET_BANDS_DEG))
    fn = np.zeros(len(OFFSET_BANDS_DEG))
    n = np.zeros(len(OFFSET_BANDS_DEG), dtype=np.int64)
    for c, o in zip(scored, offsets):
        counts = c.counts[c.horizon_frames("prediction"), a].sum(axis=0)
        b = band_of(o.heading_deg)
        tp[b] += counts[_TP]
        fn[b] += counts[_FN]
        n[b] += 1
    bands = []
    for b, low in enumerate(OFFSET_BANDS_DEG):
        high = OFFSET_BANDS_DEG[b + 1] if b + 1 < len(OFFSET_BANDS_DEG) else None
        occupied = tp[b] + fn[b]
        bands.append({"heading_deg_min": low, "heading_deg_max": high, "forecasts": int(n[b]),
                      "tp": float(100.0 * tp[b] / occupied) if occupied > 0 else None})
    heading = np.array([o.heading_deg for o in offsets], dtype=np.float64)
    age = np.array([o.anchor_age for o in offsets], dtype=np.float64)

    def stats(v: np.ndarray) -> dict[str, float | None]:
        if not v.size:
            return {"median": None, "p90": None, "max": None}
        return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                "max": float(v.max())}

    return {"what": "streaming mode's answering rolling frame at each scored forecast's t0 (in "
                    "either mode: the re-anchor schedule stepped over the poses): its heading "
                    "offset from the sensor, the scans since its anchor's pose, and %TP of the "
                    "prediction frames pooled per band of heading offset",
            "forecasts": len(offsets), "heading_offset_deg": stats(heading),
            "anchor_age_scans": stats(age),
            "share_at_1_deg_or_more": float(np.mean(heading >= 1.0)) if heading.size else None,
            "tp_by_heading_offset": bands}
