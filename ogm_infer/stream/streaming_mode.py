"""Streaming mode (``"streaming"``, for models of the ``rolling`` formulation,
:mod:`ogm_infer.formulation`): the recurrence runs in a rolling frame with fixed axes whose
origin moves in whole lattice steps (:mod:`ogm_infer.rolling`).

Each scan is rasterised straight into its frame, the state shifts by whole cells with zero
fill, one observed step per scan plus the prediction phase: ``tau_p`` steps per scan. When the
heading has drifted past the model's threshold, a new frame's init-phase runs over the last
``tau_i`` scans re-rasterised in it (:mod:`ogm_infer.stream.reanchor`), on a worker thread (the
second core) while the old frame keeps answering; the new frame answers from ``reanchor_lag``
scans later. A scan that arrives ``g`` periods after the last (a dropped scan, ``g >= 2``, still
within ``max_gap_s``) is preceded by ``g - 1`` fed-back steps: the missing scans are predicted,
as in the prediction phase, and the late scan is observed after them. Forecasts are warped into
the ego frame at ``t0`` once per returned grid, or returned in the rolling frame
(``output_frame="rolling"``, the odometry-frame convention of ROS local costmaps;
:attr:`~ogm_infer.stream.forecast.Forecast.frame_pose` says where).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..calibration import shift_logits
from ..errors import ConfigMismatch
from ..formulation import STREAMING
from ..geometry import GridSpec, Pose2D
from ..rolling import FrameSchedule
from ..step_loop import PredictionPhase, predict
from ..warp import BILINEAR, NEAREST, warp_to_frame
from .forecast import Forecast, build_forecast
from .mode import ModeContext, ModeOutcome
from .reanchor import Reanchor
from .track import RollingStepper, Track
from .validation import AcceptedScan


@dataclass(frozen=True)
class RollingCarry:
    """What streaming mode carries from scan to scan: the re-anchor schedule, the answering
    frame's track and the running re-anchor, if any. A value, replaced whole per push (the
    stream's last ``tau_i`` scans are the history a re-anchor re-rasterises)."""

    schedule: FrameSchedule
    track: Track
    reanchor: Reanchor | None

    @property
    def recurrent_state(self) -> dict[str, np.ndarray]:
        return self.track.state

    def cancel(self) -> None:
        if self.reanchor is not None:
            self.reanchor.drop()


class StreamingMode:
    """One observed step per scan in a rolling, heading-anchored frame, plus the prediction
    phase (see the module docstring)."""

    name: ClassVar[str] = STREAMING
    needs_grids: ClassVar[bool] = False

    def __init__(self, context: ModeContext) -> None:
        model = context.model
        rolling = model.metadata.formulation.rolling
        if rolling is None:   # Formulation.check_mode refused this already; kept for type checks
            raise ConfigMismatch("streaming mode needs a model of the rolling formulation")
        self.model = model
        self.output_frame = context.config.output_frame
        self.stepper = RollingStepper(model, context.builder, rolling)
        self.idle = context.config.reanchor_idle
        self.worker = (context.worker if context.config.reanchor_async and not self.idle
                       else None)

    def periods(self, gap: float | None) -> int:
        """Scan periods since the last scan (1 when on time); the stream resets past max_gap_s."""
        if gap is None:
            return 1
        return max(1, int(math.floor(gap / self.model.metadata.dt + 0.5)))

    def push(self, history: tuple[AcceptedScan, ...], carry: RollingCarry | None,
             want_forecast: bool) -> ModeOutcome:
        submitted: list[Future] = []   # the scans this push gave the worker
        try:
            return self._push(history, carry, want_forecast, submitted)
        except BaseException:
            # They belong to a carry that is never committed.
            for f in submitted:
                f.cancel()
            raise

    def _push(self, history: tuple[AcceptedScan, ...], carry: RollingCarry | None,
              want_forecast: bool, submitted: list[Future]) -> ModeOutcome:
        m, stepper, rolling = self.model.metadata, self.stepper, self.stepper.rolling
        scan = history[-1]
        gap = None if carry is None else scan.timestamp - history[-2].timestamp
        fill = self.periods(gap) - 1
        before = FrameSchedule(self.model.spec, rolling) if carry is None else carry.schedule
        schedule, sf = before.push(scan.pose)
        reanchor = None if carry is None else carry.reanchor
        steps = background = 0
        if carry is None:
            track = stepper.fresh(schedule.active.anchor, scan)
        elif sf.switch:
            track, ran, background = reanchor.finish(stepper)
            steps += ran
            reanchor = None
        else:
            track = carry.track
        track, ran = stepper.advance(track, scan, fill)
        steps += ran
        worker = None if self.worker is None else self.worker.executor()
        if sf.trigger:
            # The new frame's init-phase over the last tau_i scans (this one included), from
            # zero state, each re-rasterised in the new frame.
            recent = history[-m.tau_i:]
            reanchor = Reanchor.start(stepper.fresh(schedule.pending.anchor, recent[0]))
            for k, s in enumerate(recent):
                fill_k = 0 if k == 0 else self.periods(s.timestamp - recent[k - 1].timestamp) - 1
                reanchor = reanchor.add(stepper, s, fill_k, worker)
                submitted += [] if worker is None else [reanchor.head]
        elif sf.pending is not None:
            reanchor = reanchor.add(stepper, scan, fill, worker)
            submitted += [] if worker is None else [reanchor.head]
        if reanchor is not None and reanchor.queued and not self.idle:
            # No worker: the re-anchor runs in slices over the scans up to its switch (included).
            left = rolling.reanchor_lag + 1 - (schedule.count - 1 - schedule.pending.started)
            reanchor, ran = reanchor.run_some(stepper, -(-reanchor.queued // max(1, left)))
            steps += ran
        next_carry = RollingCarry(schedule, track, reanchor)
        if not (want_forecast and track.observed >= m.tau_i):
            return ModeOutcome(None, next_carry, steps, background)
        pred = predict(self.model, track.out, track.prev, track.before)
        steps += m.tau_p - 1
        return ModeOutcome(self._forecast(history, track, pred), next_carry, steps, background)

    def run_idle(self, carry: RollingCarry | None, scans: int) -> tuple[RollingCarry | None, int]:
        """``carry`` after running up to ``scans`` of its re-anchor's queued scans here (between
        pushes), and the steps they took; the same steps, in the same order, that the switch or
        the slices would have run."""
        if carry is None or carry.reanchor is None or not carry.reanchor.queued:
            return carry, 0
        reanchor, ran = carry.reanchor.run_some(self.stepper, scans)
        return RollingCarry(carry.schedule, carry.track, reanchor), ran

    @staticmethod
    def idle_work(carry: RollingCarry | None) -> int:
        """The re-anchor scans waiting for :meth:`run_idle`."""
        return 0 if carry is None or carry.reanchor is None else carry.reanchor.queued

    @staticmethod
    def idle_work_due(carry: RollingCarry | None) -> int:
        """The waiting re-anchor scans the next push would run itself: all of them when it
        switches to the re-anchor's frame, else none."""
        if carry is None or carry.reanchor is None or not carry.schedule.switches_next:
            return 0
        return carry.reanchor.queued

    def _forecast(self, history: tuple[AcceptedScan, ...], track: Track,
                  pred: PredictionPhase) -> Forecast:
        m, spec = self.model.metadata, self.model.spec
        scan = history[-1]
        raw = pred.probs[0]
        # The steps' compensations, stacked when first read (held alone, not the phase's state).
        comp = None if pred.compensations is None else functools.partial(_stacked,
                                                                         pred.compensations)
        seen = track.visible[0].copy()     # the cells any of the last tau_i grids saw
        for v in track.visible[1:]:
            np.logical_or(seen, v, out=seen)
        rolling_pose = track.anchor.frame_pose(track.cell)
        out_pose = rolling_pose
        if self.output_frame == "ego":
            # Into the ego frame at t0: once per returned grid, never inside the feedback loop.
            raw = warp_to_frame(raw, spec, rolling_pose, scan.pose, BILINEAR, 0.0)
            if comp is not None:
                # Deferred to its first read, as its stacking: a planner or a ROS answer
                # never reads it, and its warp is 10 grids of resampling per scan.
                comp = functools.partial(_warped, comp, spec, rolling_pose, scan.pose)
            seen = warp_to_frame(seen, spec, rolling_pose, scan.pose, NEAREST)
            out_pose = scan.pose
        no_evidence = np.logical_not(seen, out=seen)
        offset = m.formulation.rolling.streaming_offset
        if offset is not None:   # after the feedback: the network saw its own output
            raw = shift_logits(raw, offset)
        return build_forecast(m, spec, history[-m.tau_i:], raw, comp, no_evidence,
                              self.output_frame, out_pose)


def _stacked(compensations: tuple[np.ndarray, ...]) -> np.ndarray:
    """``(tau_p, H, W)``: the steps' ``(1, H, W)`` compensations of a stream's forecast."""
    return np.stack([c[0] for c in compensations])


def _warped(compensation: Callable[[], np.ndarray], spec: GridSpec, src: Pose2D,
            dst: Pose2D) -> np.ndarray:
    return warp_to_frame(compensation(), spec, src, dst, BILINEAR, 0.0)
