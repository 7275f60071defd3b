"""``ogm-calibrate streaming``: fit a rolling export's streaming offset on validation drives.

    ogm-calibrate streaming EXPORT --sim-root VAL_DRIVES [--sim-root ...] [--frames 120]
        --out streaming_offset.json
    ogm-export CKPT --out EXPORT --streaming-offset streaming_offset.json

Streaming's answering state has observed more scans than exact mode's ``tau_i`` (the init-phase
of its frame, the lag to the switch, the frame's age), and the longer a state has observed, the
more conservatively the model answers: its decision at 0.5 finds fewer of the occupied cells
than exact mode's on the same scans (docs/EXPERIMENTS.md, "the state's length"). This pushes
every scan of the drives into both modes (``ogm-eval modes``' loop, each drive rasterised for
its recorded setup) and, per forecast step k, finds the logit offset at which streaming's
decision finds the share of the occupied visible cells that exact mode's finds (its %TP), over
every scored forecast pooled. ``--out`` gets the offsets with what they were fitted on;
``ogm-export --streaming-offset`` writes them into the export (``RollingConfig.streaming_offset``)
and the runtime adds them to streaming's output after the step loop, so the network's feedback
never sees them.

It needs the drives' truth, so fit it on validation drives, never the test drives or the real
sample. An export that already has offsets gets the sum (a shift of a shift). Per step, the
fit keeps a histogram of streaming's logits over the occupied visible cells (0.01 logit bins,
as :class:`~ogm_infer.calibration.CalibrationFit`), not the cells themselves.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ogm_datasets.kitti import KittiDrive, find_drives
from ogm_evaluation import modes
from ogm_evaluation.metrics import MetricsConfig, segment_arrays
from ogm_infer import StreamingPredictor
from ogm_infer.calibration import BINS, LOGIT_RANGE, logit
from ogm_infer.errors import ConfigError, FormatError, InputError
from ogm_infer.formulation import ROLLING, STREAMING
from ogm_infer.sensor import EvaluationOverride

EDGES = np.linspace(-LOGIT_RANGE, LOGIT_RANGE, BINS + 1)


class StreamingOffsetError(ConfigError):
    """An offset that cannot be fitted as asked (the message says why)."""


class StreamingOffsetFit:
    """Per forecast step: a histogram of streaming's logits on the occupied visible cells, and
    how many of those exact mode's decision at 0.5 finds."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.hist = np.zeros((steps, BINS), dtype=np.int64)
        self.exact_found = np.zeros(steps, dtype=np.int64)
        self.forecasts = 0

    def add(self, streaming: np.ndarray, exact: np.ndarray, occupied: np.ndarray) -> None:
        """``(steps, H, W)`` outputs of both modes and the truth (occupied and visible)."""
        if not streaming.shape == exact.shape == occupied.shape or len(occupied) != self.steps:
            raise StreamingOffsetError(f"streaming {streaming.shape}, exact {exact.shape} and "
                                       f"truth {occupied.shape} must be one ({self.steps}, H, W)")
        for k in range(self.steps):
            z = np.clip(logit(streaming[k][occupied[k]]), -LOGIT_RANGE, LOGIT_RANGE)
            self.hist[k] += np.histogram(z, bins=EDGES)[0]
            self.exact_found[k] += np.count_nonzero(exact[k][occupied[k]] >= 0.5)
        self.forecasts += 1

    def exact_tp(self) -> np.ndarray:
        return self.exact_found / np.maximum(self.hist.sum(axis=1), 1)

    def streaming_tp(self, offset: Sequence[float] = ()) -> np.ndarray:
        """Streaming's share found, per step, with ``offset`` added (bin resolution)."""
        b = np.zeros(self.steps) if not len(offset) else np.asarray(offset)
        above = EDGES[:-1][None, :] + b[:, None] >= 0.0
        return (self.hist * above).sum(axis=1) / np.maximum(self.hist.sum(axis=1), 1)

    def fit(self) -> tuple[float, ...]:
        """Per step, the offset b with share(z + b >= 0) = exact's share, interpolated in its bin."""
        positives = self.hist.sum(axis=1)
        if self.forecasts == 0 or positives.min() == 0:
            raise StreamingOffsetError("no occupied visible cells to fit on: the drives gave no "
                                       "scored forecast")
        offset = []
        for k in range(self.steps):
            want = self.exact_found[k]
            from_top = np.cumsum(self.hist[k][::-1])        # cells at or above each bin's lower edge
            i = int(np.searchsorted(from_top, want))        # first bin, from the top, reaching it
            i = min(i, BINS - 1)
            before = from_top[i - 1] if i > 0 else 0
            inside = self.hist[k][::-1][i]
            part = (want - before) / inside if inside else 0.0
            upper = EDGES[BINS - i]                          # the bin's upper edge
            edge = upper - part * (EDGES[1] - EDGES[0])
            offset.append(float(-edge))
        return tuple(offset)


def fit_streaming_offset(export: Path, drives: Sequence[Path], frames: int, threads: int = 1,
                         override: EvaluationOverride | None = None,
                         progress: bool = True) -> dict:
    """The fit over ``drives``: its ``offset`` (added to the export's own, if any) with what it
    was fitted on and streaming's share found before and after."""
    base = StreamingPredictor.from_export_dir(export, threads=threads)
    md = base.model.metadata
    if md.formulation.kind != ROLLING:
        raise StreamingOffsetError(f"{export}: a streaming offset needs a model trained in the "
                                   f"rolling formulation; this one is {md.formulation.kind!r}")
    if not drives:
        raise StreamingOffsetError("no drives to fit on")
    fit = StreamingOffsetFit(md.tau_p)

    def visit(segment: dict, forecasts: dict[str, np.ndarray]) -> None:
        ogm, visible, _, t0 = segment_arrays(segment)
        steps = slice(t0 + 1, t0 + 1 + md.tau_p)
        fit.add(forecasts[STREAMING], forecasts["exact"], ogm[steps] & visible[steps])

    for path in tqdm(drives, desc="ogm-calibrate streaming", unit="drive", disable=not progress):
        drive = KittiDrive(path)
        modes.run_drive(drive, modes.streams_for(base, drive, override), frames, MetricsConfig(),
                        visit=visit)
    delta = fit.fit()
    own = md.formulation.rolling.streaming_offset or (0.0,) * md.tau_p
    return {"export": str(export), "drives": [str(p) for p in drives], "frames": frames,
            "forecasts": fit.forecasts, "exact_tp": fit.exact_tp().round(4).tolist(),
            "streaming_tp_before": fit.streaming_tp().round(4).tolist(),
            "streaming_tp_after": fit.streaming_tp(delta).round(4).tolist(),
            "offset_was": list(own), "offset": [round(a + b, 4) for a, b in zip(own, delta)]}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ogm-calibrate streaming",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("export", type=Path, help="a rolling-formulation export directory")
    ap.add_argument("--sim-root", type=Path, action="append", required=True,
                    help="validation drives (ogm-prepare synth --keep-drives); repeatable")
    ap.add_argument("--frames", type=int, default=120, help="scans per drive")
    ap.add_argument("--out", type=Path, required=True,
                    help="JSON to write: the offsets (for ogm-export --streaming-offset) and the fit")
    ap.add_argument("--outside-limits", metavar="REASON",
                    help="fit on drives whose setup lies outside the model's sensor limits")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    try:
        drives = [p for root in a.sim_root for p in find_drives(root)]
        override = EvaluationOverride(a.outside_limits) if a.outside_limits else None
        report = fit_streaming_offset(a.export, drives, a.frames, a.threads, override,
                                      progress=not a.no_progress)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1) + "\n")
    except (ConfigError, FormatError, InputError, OSError) as e:
        print(f"ogm-calibrate streaming: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
