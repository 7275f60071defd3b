"""The stream: lidar scans and poses in, forecasts of occupancy grids out.

One :class:`StreamingPredictor` is one stream (one car, one sensor). Streams made with
:meth:`StreamingPredictor.new_stream` share the loaded model and its re-anchor worker.

Per scan the stream validates the push (:mod:`ogm_infer.stream.validation`), builds the grid
with the model's own preprocessing (``scan_to_grid`` with the ``PreprocessConfig`` from the
export's metadata) when its mode needs grids, keeps the last scans, and runs its mode:

* ``"exact"`` (:mod:`ogm_infer.stream.exact_mode`, the paper's semantics): the init-phase from
  zero state over the last ``tau_i`` grids warped into the current frame, then ``tau_p - 1``
  prediction steps: ``tau_i + tau_p - 1`` steps per scan.
* ``"streaming"`` (:mod:`ogm_infer.stream.streaming_mode`, for models of the ``rolling``
  formulation): the recurrence carried in a rolling frame, one observed step per scan plus the
  prediction phase: ``tau_p`` steps per scan, re-anchors on a worker thread.

The model's formulation says which modes may run it; without a mode the stream runs its native
one, and a mode it was not trained for is refused with :class:`~ogm_infer.errors.ConfigMismatch`.

Until ``tau_i`` scans have been seen the stream is warming up: a :class:`PushResult` without a
forecast. ``push(..., forecast=False)`` only observes a scan (its grid enters the history; in
streaming mode the state steps through it) and skips the prediction phase: what a server does
with the scans a client sent faster than the model runs. Bad input raises a typed
:class:`~ogm_infer.errors.StreamError`; a gap longer than ``max_gap_s`` between scans restarts
the stream (``PushResult.reset``). Whatever a push raises, bad input or a failure while its mode
runs, the stream is as it was: the push computes the next :class:`StreamState` in full and
commits it by one assignment. ``PushResult.steps`` counts the network steps each push ran on the
caller's thread (``background_steps``: those a re-anchor ran on the worker, reported by the push
that switched to its frame).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from ..backends import AUTO, SessionConfig
from ..errors import InvalidGrid, NonMonotonicTimestamp
from ..exported_model import ExportedModel
from ..features import FarnebackParams
from ..geometry import GridSpec, Pose2D
from ..scan_to_grid import GridBuilder, GridFrame, PreprocessConfig, SensorSetup
from ..sensor import EvaluationOverride
from ..sensor_preprocess import AcceptedSetup
from .config import StreamConfig
from .exact_mode import ExactMode
from .mode import Mode, ModeContext
from .push_result import PushResult
from .reanchor import ReanchorWorker
from .state import StreamState
from .streaming_mode import StreamingMode
from .validation import accept_scan, check_jump, check_pose, check_timestamp

# The class of each of the formulation module's MODES.
MODE_CLASSES: dict[str, type[ExactMode] | type[StreamingMode]] = {
    cls.name: cls for cls in (ExactMode, StreamingMode)}


class StreamingPredictor:
    """One stream over an :class:`ExportedModel` (see the module docstring)."""

    def __init__(self, model: ExportedModel, config: StreamConfig = StreamConfig(),
                 preprocess: PreprocessConfig | None = None, spec: GridSpec | None = None,
                 farneback: FarnebackParams | None = None, sensor: SensorSetup | None = None,
                 override: EvaluationOverride | None = None,
                 worker: ReanchorWorker | None = None) -> None:
        """``sensor``: another setup than the model's, accepted only inside its sensor limits
        unless ``override`` (evaluation only) says why it runs anyway; :attr:`accepted_setup`
        and :meth:`setup_report` then record what lay outside. ``worker``: the re-anchor worker
        to share (:meth:`new_stream` passes its own); None makes one for this stream and those
        made from it."""
        model.check_config(spec, preprocess, farneback)
        formulation = model.metadata.formulation
        mode = config.mode or formulation.default_mode
        formulation.check_mode(mode)
        self.model = model
        self.config = config
        self.sensor = sensor
        self.override = override
        self.accepted_setup: AcceptedSetup = model.accept_setup(sensor, override)
        self.preprocess = self.accepted_setup.preprocess
        self.worker = worker if worker is not None else ReanchorWorker()
        self._builder = GridBuilder(model.spec, self.preprocess)
        self.mode: Mode = MODE_CLASSES[mode](ModeContext(model, self._builder, config, self.worker))
        self._lock = threading.Lock()
        self._state = StreamState()
        # How long the last re-anchor scan took in run_idle: whether the next one fits.
        self._idle_cost = 0.0

    @classmethod
    def from_export_dir(cls, path: str | None = None, mode: str | None = None, threads: int = 1,
                        backend: str = AUTO, config: StreamConfig | None = None,
                        session: SessionConfig | None = None, **checks: Any) -> "StreamingPredictor":
        """Load an export directory (None: the shipped default model) and open one stream.

        ``checks`` (``preprocess``, ``spec``, ``farneback``) are the caller's own configuration:
        it must match the model's metadata or :class:`~ogm_infer.errors.ConfigMismatch` is
        raised. ``sensor`` (a :class:`SensorSetup`: mounting height, field of view) builds the
        grids for another sensor setup, if the model's sensor limits accept it
        (:meth:`ExportedModel.preprocess_for`) or ``override`` (an
        :class:`~ogm_infer.sensor.EvaluationOverride`, evaluation only) says why it runs
        anyway."""
        session = session or SessionConfig(intra_op_threads=threads)
        config = config or StreamConfig(mode=mode)
        return cls(ExportedModel.load(path, backend=backend, session=session), config, **checks)

    def new_stream(self, config: StreamConfig | None = None,
                   sensor: SensorSetup | None = None,
                   override: EvaluationOverride | None = None) -> "StreamingPredictor":
        """Another stream over the same loaded model (its inference sessions and re-anchor
        worker), with this one's sensor setup and override unless ``sensor`` names another
        (checked against the model's sensor limits, under ``override`` only)."""
        if sensor is None:
            sensor, override = self.sensor, self.override
        return StreamingPredictor(self.model, config or self.config, sensor=sensor,
                                  override=override, worker=self.worker)

    # --- what the stream holds ----------------------------------------------------------------
    @property
    def spec(self) -> GridSpec:
        return self.model.spec

    def setup_report(self) -> dict[str, Any]:
        """The sensor setup the stream builds its grids for, what of it lies outside the
        model's sensor limits and the evaluation override it runs under (None: inside them),
        as an evaluation report records it."""
        accepted = self.accepted_setup
        return {"setup": self.preprocess.sensor_setup().to_dict(),
                "outside_limits": [str(v) for v in accepted.outside_limits],
                "override": None if accepted.override is None else accepted.override.reason}

    @property
    def mode_name(self) -> str:
        """The mode this stream runs (the model's native one when none was asked for)."""
        return self.mode.name

    @property
    def stream_state(self) -> StreamState:
        """The stream's committed state: an immutable value (for monitoring and tests; a push
        replaces it, a refused or failed push leaves it as it is)."""
        return self._state

    def carried_state(self) -> dict[str, np.ndarray] | None:
        """A copy of the recurrent state the stream carries to its next scan (streaming mode;
        None for exact mode, or before the first scan): for monitoring, e.g. that state norms
        stay bounded over a long drive."""
        carry = self._state.carry
        return None if carry is None else {k: v.copy() for k, v in carry.recurrent_state.items()}

    @property
    def frames_seen(self) -> int:
        return self._state.frames_seen

    @property
    def last_timestamp(self) -> float | None:
        history = self._state.history
        return history[-1].timestamp if history else None

    # --- pushing -------------------------------------------------------------------------------
    def push(self, points: np.ndarray, pose: Pose2D, timestamp: float,
             forecast: bool = True) -> PushResult:
        """One lidar scan (``(N, 4)`` float32 x, y, z, reflectance in the sensor frame), the
        sensor's pose in the world frame and the scan's time in seconds. ``forecast=False``
        observes the scan without running the prediction phase."""
        want = bool(forecast)
        with self._lock:
            before = self._state
            pose = check_pose(pose)
            ts = check_timestamp(timestamp)
            reset, reason = False, None
            if before.history:
                last = before.history[-1]
                gap = ts - last.timestamp
                if gap <= 0:
                    raise NonMonotonicTimestamp(f"timestamp {ts!r} is not after the last one "
                                                f"({last.timestamp!r})")
                if gap > self.config.max_gap_s:
                    reset = True
                    reason = (f"gap of {gap:.3f} s since the last scan exceeds max_gap_s="
                              f"{self.config.max_gap_s} s: stream restarted")
                else:
                    check_jump(self.config, last, pose, gap)
            scan = accept_scan(points, pose, ts, self.spec, self._builder, self.mode.needs_grids)
            # The scan before the last tau_i too: streaming mode's fill steps need the gap
            # since it even when tau_i is 1.
            kept = () if reset else before.history
            history = (kept + (scan,))[-max(2, self.model.metadata.tau_i):]
            seen = (0 if reset else before.frames_seen) + 1
            outcome = self.mode.push(history, None if reset else before.carry, want)
            self._state = StreamState(history, seen, outcome.carry)
            if reset and before.carry is not None:
                before.carry.cancel()
        return PushResult(outcome.forecast, seen, reset, reason, want, outcome.steps,
                          outcome.background_steps)

    @property
    def reanchoring(self) -> bool:
        """Whether a re-anchor is under way (started and not yet switched to)."""
        return getattr(self._state.carry, "reanchor", None) is not None

    @property
    def idle_work(self) -> int:
        """Re-anchor scans waiting for :meth:`run_idle` (``StreamConfig(reanchor_idle=True)``)."""
        work = getattr(self.mode, "idle_work", None)
        return 0 if work is None else work(self._state.carry)

    def run_idle(self, until: float | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> int:
        """Run waiting re-anchor scans now, between scans: one at a time while the last one's
        duration still fits before ``until`` (a ``clock()`` time; None: all of them). When the
        next push switches to the re-anchor's frame, all of them run whatever ``until`` says:
        that push would run them itself, after its scan arrived, so each one run here ends
        sooner than it would there. Returns the network steps run. Call it after a push, when
        the next scan is not yet due: the re-anchor then never shares the cores with a
        forecast."""
        run = getattr(self.mode, "run_idle", None)
        if run is None:
            return 0
        steps = 0
        with self._lock:
            due = self.mode.idle_work_due(self._state.carry) > 0
            while self.idle_work and (until is None or due
                                      or clock() + self._idle_cost < until):
                began = clock()
                carry, ran = run(self._state.carry, 1)
                self._state = replace(self._state, carry=carry)
                steps += ran
                self._idle_cost = clock() - began
        return steps

    def push_grid(self, frame: GridFrame, pose: Pose2D, timestamp: float,
                  forecast: bool = True) -> PushResult:
        """A ready-made grid (in its own sensor frame) instead of a scan."""
        if not isinstance(frame, GridFrame):
            raise InvalidGrid(f"push_grid takes a GridFrame, got {type(frame).__name__}")
        return self.push(frame, pose, timestamp, forecast)   # type: ignore[arg-type]

    def reset(self) -> None:
        with self._lock:
            if self._state.carry is not None:
                self._state.carry.cancel()
            self._state = StreamState()
