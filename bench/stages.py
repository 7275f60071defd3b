"""Where a streaming push's time goes outside the networks, stage by stage, on the thread that
pushes: ``ogm-bench preprocess --stages``.

For the length of one measurement (:class:`StageTimers`, a context manager that puts every
function back on exit), the runtime's functions of each stage are wrapped with thread-CPU
timers; each stage's figure is its functions' own time, without the stages they call. The
stream re-anchors in the idle time (``StreamConfig(reanchor_idle=True)``) and idles after each
push until nothing waits, so the pushes are what a caller pays at the sensor's rate and the
re-anchor scans are counted apart, per re-anchor scan.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from ogm_infer import StreamConfig, StreamingPredictor, advection, calibration, exported_model
from ogm_infer import scan_to_grid, step_loop
from ogm_infer.stream import predictor, streaming_mode, track

NETWORK = "networks"
# (stage, owner, attribute): the functions timed, each owner a module or a class.
STAGES: tuple[tuple[str, Any, str], ...] = (
    ("push: checks, history, commit", predictor.StreamingPredictor, "push"),
    ("scan: read points", scan_to_grid.GridBuilder, "points"),
    ("scan -> grid: placed geometry", scan_to_grid.GridBuilder, "geometry"),
    ("scan -> grid: rasterise", track.RollingStepper, "rasterise"),
    ("state and grid shifts", track, "shift_state"),
    ("state and grid shifts", track, "shift_cells"),
    ("step: loop", track, "step"),
    ("prior: Farneback flow", advection, "farneback_flow_hw2"),
    ("prior: flow wrapper", step_loop, "batch_constant_velocity"),
    ("prior: advections, deltas, changes", step_loop, "batch_delta"),
    ("prior: advections, deltas, changes", step_loop, "batch_change"),
    ("prior: advections, deltas, changes", step_loop, "batch_delta_change"),
    ("step: motion features", step_loop, "batch_motion_features"),
    ("step: prior added to the compensation", exported_model, "with_prior"),
    ("step: checks and feeds", exported_model.ExportedModel, "step"),
    ("step: checks and feeds", exported_model.ExportedModel, "run_step"),
    ("prediction phase: loop", streaming_mode, "predict"),
    ("output: warp into the ego frame", streaming_mode, "warp_to_frame"),
    ("output: calibration", calibration.Calibration, "apply"),
    ("output: evidence mask, forecast", streaming_mode.StreamingMode, "_forecast"),
    ("output: evidence mask, forecast", streaming_mode, "build_forecast"),
    ("re-anchor: bookkeeping", predictor.StreamingPredictor, "run_idle"),
)


class StageTimers:
    """Thread-CPU seconds per stage, each stage's own (what it calls that is timed too counts
    to that). Wraps the functions of :data:`STAGES` and the backend's ``run`` of ``stream``
    while entered."""

    def __init__(self, stream: StreamingPredictor) -> None:
        self.stream = stream
        self.own: dict[str, float] = defaultdict(float)
        self._stack: list[float] = []
        self._undo: list[Callable[[], None]] = []

    def _wrap(self, stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            began = time.thread_time()
            self._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.thread_time() - began
                self.own[stage] += spent - self._stack.pop()
                if self._stack:
                    self._stack[-1] += spent
        return timed

    def __enter__(self) -> "StageTimers":
        for stage, owner, name in STAGES:
            # The class's own attribute (a plain function, not a bound method).
            before = vars(owner)[name]
            setattr(owner, name, self._wrap(stage, before))
            self._undo.append(lambda owner=owner, name=name, before=before:
                              setattr(owner, name, before))
        backend = self.stream.model.backend
        own = vars(backend).get("run")
        backend.run = self._wrap(NETWORK, backend.run)
        self._undo.append(lambda: delattr(backend, "run") if own is None
                          else setattr(backend, "run", own))
        return self

    def __exit__(self, *exc: object) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()

    def snapshot(self) -> dict[str, float]:
        return dict(self.own)


def measure(model: str, scans: list, repeats: int) -> tuple[dict[str, list[float]], dict[str, float], int]:
    """Per forecast push, each stage's thread-CPU seconds on the pushing thread; the idle
    time's per stage in all, and the re-anchor scans it ran. One warm-up pass first."""
    stream = StreamingPredictor.from_export_dir(model, backend="onnxruntime",
                                                config=StreamConfig(reanchor_idle=True))
    pushes: dict[str, list[float]] = defaultdict(list)
    idle: dict[str, float] = defaultdict(float)
    reanchor_scans = 0
    with StageTimers(stream) as timers:
        for k in range(repeats + 1):
            stream.reset()
            for points, pose, t in scans:
                before = timers.snapshot()
                res = stream.push(points, pose, t)
                after = timers.snapshot()
                waiting = stream.idle_work
                stream.run_idle(None)
                done = timers.snapshot()
                if k == 0 or res.forecast is None:
                    continue
                for stage in after:
                    pushes[stage].append(after[stage] - before.get(stage, 0.0))
                for stage in done:
                    idle[stage] += done[stage] - after.get(stage, 0.0)
                reanchor_scans += waiting
    return pushes, idle, reanchor_scans


def report(model: str, scans: list, repeats: int) -> str:
    pushes, idle, reanchor_scans = measure(model, scans, repeats)
    n = max(len(v) for v in pushes.values())
    stages = [s for s in dict.fromkeys(s for s, _, _ in STAGES) if s in pushes or s in idle]
    lines = [f"  stages of a streaming push ({model}), thread-CPU ms, mean per forecast push over "
             f"{n}; re-anchor scans run in the idle time ({reanchor_scans}) apart, per scan:",
             f"  {'stage':44s} {'push':>8s} {'re-anchor scan':>15s}"]
    for stage in stages + [NETWORK]:
        push = 1e3 * float(np.sum(pushes.get(stage, [0.0]))) / n
        scan = 1e3 * idle.get(stage, 0.0) / max(1, reanchor_scans)
        lines.append(f"  {stage:44s} {push:8.2f} {scan:15.2f}")
    outside = [sum(pushes[s][i] for s in stages if s in pushes and i < len(pushes[s]))
               for i in range(n)]
    idle_outside = sum(v for s, v in idle.items() if s != NETWORK)
    lines.append(f"  {'outside the networks':44s} {1e3 * float(np.mean(outside)):8.2f} "
                 f"{1e3 * idle_outside / max(1, reanchor_scans):15.2f}"
                 f"   (push p50 {1e3 * float(np.median(outside)):.2f}, "
                 f"p95 {1e3 * float(np.percentile(outside, 95)):.2f})")
    return "\n".join(lines)
