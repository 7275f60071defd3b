"""Streaming prediction: lidar scans and poses in, forecasts of occupancy grids out.

One :class:`StreamingPredictor` is one stream (one car, one sensor). Streams made with
:meth:`StreamingPredictor.new_stream` share the loaded model; :func:`push_batch` runs the step
graphs of many streams in one call per step, their states stacked along the batch axis ``N``.

Per scan the stream builds the grid with the model's own preprocessing (``scan_to_grid`` with the
``PreprocessConfig`` from the export's metadata), keeps the last ``tau_i`` grids, warps them into
the current frame with :func:`ogm_infer.warp.frames_to_common_frame` (the function
``ogm-prepare`` uses), and runs the step graphs as its mode says. A mode is a strategy object
(:data:`MODES`):

* :class:`ExactMode` (``"exact"``, default, the paper's semantics): the init-phase from zero
  state over the warped grids, then ``tau_p - 1`` prediction steps: ``tau_i + tau_p - 1`` steps
  per scan.
* :class:`IncrementalMode` (``"incremental"``): carries the recurrent state from scan to scan,
  bilinearly warped with the egomotion at the state's own resolution, runs one observed step for
  the new scan, and the prediction phase on a copy of the state: ``tau_p`` steps per scan. The
  networks never saw warped state in training; ``reanchor_every`` re-runs the exact init-phase
  every so many scans.
* :class:`StreamingMode` (``"streaming"``, for models of the ``rolling`` formulation,
  :mod:`ogm_infer.formulation`): the recurrence runs in a rolling frame with fixed axes whose
  origin moves in whole lattice steps (:mod:`ogm_infer.rolling`). Each scan is rasterised straight
  into its frame, the state shifts by whole cells with zero fill, one observed step per scan plus
  the prediction phase: ``tau_p`` steps per scan. When the heading has drifted past the model's
  threshold, a new frame's init-phase runs over the last ``tau_i`` scans re-rasterised in it, on
  a worker thread (the second core) while the old frame keeps answering; the new frame answers
  from ``reanchor_lag`` scans later. A scan that arrives ``g`` periods after the last (a dropped
  scan, ``g >= 2``, still within ``max_gap_s``) is preceded by ``g - 1`` fed-back steps: the
  missing scans are predicted, as in the prediction phase, and the late scan is observed after
  them. Forecasts are warped into the ego frame at ``t0`` once per returned grid, or returned in
  the rolling frame (``output_frame="rolling"``, the odometry-frame convention of ROS local
  costmaps; :attr:`Forecast.frame_pose` says where).

The model's formulation says which modes may run it; without a mode the stream runs its native
one, and a mode it was not trained for is refused with :class:`~ogm_infer.errors.ConfigMismatch`.

Until ``tau_i`` scans have been seen the stream is warming up: a :class:`PushResult` without a
forecast. ``push(..., forecast=False)`` only observes a scan (its grid enters the history; in
incremental mode the state steps through it) and skips the prediction phase: what a server does
with the scans a client sent faster than the model runs. Bad input raises a typed
:class:`~ogm_infer.errors.StreamError` and leaves the stream as it was; a gap longer than
``max_gap_s`` between scans restarts the stream (``PushResult.reset``). ``PushResult.steps``
counts the network steps each push ran on the caller's thread (``background_steps``: those a
re-anchor ran on the worker, reported by the push that switched to its frame).
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from .backends import SessionConfig
from .config_dict import DictConfig
from .errors import ConfigError, ConfigMismatch, InputError, InvalidScan, StreamError
from .exported_model import ExportedModel, StepOutput
from .features import FarnebackParams
from .formulation import RollingConfig
from .geometry import GridSpec, Pose2D, to_ros_occupancy, wrap_angle
from .rolling import Anchor, Cell, FrameSchedule, cell_shift, shift_cells, shift_state
from .scan_to_grid import GridBuilder, GridFrame, PreprocessConfig, SensorSetup, validate_scan
from .step_loop import PredictionPhase, observe, predict, rollout_exact, step
from .warp import BILINEAR, NEAREST, frames_to_common_frame, warp_to_frame

OUTPUT_FRAMES = ("ego", "rolling")


class InvalidGrid(StreamError, InputError):
    """A ready-made grid whose type or shape does not fit the model's grid spec."""


class InvalidPose(StreamError, InputError):
    """A pose that is not a finite ``Pose2D`` (or ``(x, y, yaw)``)."""


class InvalidTimestamp(StreamError, InputError):
    """A timestamp that is not a finite number of seconds."""


class NonMonotonicTimestamp(StreamError, InputError):
    """A timestamp not after the stream's last one."""


class PoseJump(StreamError, InputError):
    """A pose too far from the last one for the time between them."""


class BatchError(StreamError, InputError):
    """A batch that mixes models, names one stream twice, or holds something not a request."""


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
    reanchor_every: int = 0           # incremental: every N-th scan runs the exact init-phase (0 = never)
    output_frame: str = "ego"         # streaming: "ego" (frame t0) or "rolling" (the rolling frame)
    reanchor_async: bool = True       # streaming: re-anchors on a worker thread, else in slices

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"mode must be one of {tuple(MODES)}, got {self.mode!r}")
        if self.output_frame not in OUTPUT_FRAMES:
            raise ConfigError(f"output_frame must be one of {OUTPUT_FRAMES}, "
                              f"got {self.output_frame!r}")
        for name in ("max_gap_s", "max_speed_mps", "max_yaw_rate"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.jump_slack_m < 0 or self.jump_slack_rad < 0 or self.reanchor_every < 0:
            raise ConfigError("slacks and reanchor_every must be non-negative")


@dataclass
class Forecast:
    """``tau_p`` predicted grids in the ego frame at time ``t0`` (the latest scan).

    ``probs[k]`` is the occupancy probability at ``timestamps[k] = t0_timestamp + (k + 1) dt``
    with ``dt`` the measured scan period: calibrated on validation drives when the model carries
    a calibration (``calibrated``), else the model's output. ``raw_probs`` is always the model's
    output, trained class-balanced as in the paper: thresholded at 0.5 it is the paper's decision
    (its %TP/%TN), but it over-states occupancy as a probability. ``no_evidence`` marks cells
    never visible in any of the observed grids (outside the field of view, occluded throughout,
    beyond range): their probabilities are the model's prior, not a measurement (ROS -1).

    The grids are in the ego frame at ``t0`` (``frame == "ego"``, ``frame_pose == t0_pose``), or,
    for a streaming stream asked for it, in its rolling frame (``frame == "rolling"``): a frame
    with fixed axes whose pose in the world is ``frame_pose`` (the GridSpec laid out in it as in
    a sensor frame), the way a ROS local costmap lives in the odometry frame.
    """

    probs: np.ndarray                 # (tau_p, H, W) float32
    raw_probs: np.ndarray             # (tau_p, H, W) float32, the model's output
    calibrated: bool
    no_evidence: np.ndarray           # (H, W) bool
    t0_pose: Pose2D
    t0_timestamp: float
    timestamps: np.ndarray            # (tau_p,) float64
    spec: GridSpec
    # (tau_p, H, W) for Diff models. A zero-argument callable that returns it is accepted too:
    # it is called on the first read and its result kept (streaming mode defers the warp of the
    # compensation into the ego frame this way).
    compensation: np.ndarray | Callable[[], np.ndarray] | None
    frame: str = "ego"
    frame_pose: Pose2D | None = None  # the grids' frame in the world; None: t0_pose

    def __post_init__(self) -> None:
        if self.frame_pose is None:
            self.frame_pose = self.t0_pose

    def ros_occupancy(self) -> np.ndarray:
        """``(tau_p, W, H)`` int8 in ``nav_msgs/OccupancyGrid`` layout, -1 without evidence."""
        return to_ros_occupancy(self.probs, self.no_evidence, self.spec)


def _read_compensation(fc: Forecast) -> np.ndarray | None:
    value = fc.__dict__["_compensation"]
    if callable(value):
        value = fc.__dict__["_compensation"] = value()
    return value


def _write_compensation(fc: Forecast, value: np.ndarray | Callable[[], np.ndarray] | None) -> None:
    fc.__dict__["_compensation"] = value


# After @dataclass, so that its __init__, repr and eq go through the property.
Forecast.compensation = property(_read_compensation, _write_compensation)  # type: ignore[assignment]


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


class PushRequest(NamedTuple):
    """One scan (or ready-made :class:`GridFrame`) for one stream, as :func:`push_batch` takes it."""

    stream: "StreamingPredictor"
    data: np.ndarray | GridFrame
    pose: Pose2D | Sequence[float]
    timestamp: float
    forecast: bool = True


@dataclass(frozen=True)
class _Frame:
    """One accepted scan: its grid in its own sensor frame (exact and incremental modes, or a
    pushed :class:`GridFrame`) and/or its points (streaming mode rasterises them itself)."""

    grid: GridFrame | None
    pose: Pose2D
    timestamp: float
    points: np.ndarray | None = None


@dataclass(frozen=True)
class _Carry:
    """What incremental mode carries from scan to scan: the state after the last observed step."""

    state: dict[str, np.ndarray]
    since_anchor: int


@dataclass
class _Plan:
    """A validated push, not yet committed: the stream's next history and carried state."""

    stream: "StreamingPredictor"
    frames: tuple[_Frame, ...]
    frames_seen: int
    reset: bool
    reason: str | None
    want_forecast: bool
    carry: Any                              # the mode's carried state, None at a (re)start
    x: np.ndarray | None = None             # (tau_i or fewer, H, W) inputs in the current frame
    visible: np.ndarray | None = None       # (same, H, W) visibility in the current frame
    result: PushResult | None = None
    steps: int = 0                          # network steps run for this push (caller's thread)
    background_steps: int = 0

    def ready(self, tau_i: int) -> bool:
        return len(self.frames) >= tau_i

    def warp_history(self, spec: GridSpec) -> None:
        f = self.frames
        occ, vis = frames_to_common_frame([x.grid for x in f], [x.pose for x in f], f[-1].pose, spec)
        self.x = (occ & vis).astype(np.float32)
        self.visible = vis

    def finish(self, forecast: Forecast | None) -> None:
        self.result = PushResult(forecast, self.frames_seen, self.reset, self.reason,
                                 self.want_forecast, self.steps, self.background_steps)


class Mode(Protocol):
    """How a stream turns its history into steps: runs a batch of plans of one model, filling
    each plan's ``result`` (and ``carry``)."""

    name: ClassVar[str]
    needs_grids: ClassVar[bool]     # False: the mode rasterises the scans' points itself

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None: ...


class ExactMode:
    """The paper's protocol per scan: init-phase from zero state, then the prediction phase."""

    name: ClassVar[str] = "exact"
    needs_grids: ClassVar[bool] = True

    def __init__(self, config: StreamConfig, predictor: "StreamingPredictor") -> None:
        self.config = config

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None:
        m = model.metadata
        todo = [p for p in plans if p.want_forecast and p.ready(m.tau_i)]
        for p in plans:
            if p not in todo:   # warming up, or observe-only: nothing to run
                p.finish(None)
        if not todo:
            return
        for p in todo:
            p.warp_history(model.spec)
            p.steps = m.tau_i + m.tau_p - 1
        pred, _, _ = rollout_exact(model, np.stack([p.x[-m.tau_i:] for p in todo]))
        for j, p in enumerate(todo):
            p.finish(_forecast(p, pred, j))


class IncrementalMode:
    """Carried, egomotion-warped state: one observed step per scan plus the prediction phase."""

    name: ClassVar[str] = "incremental"
    needs_grids: ClassVar[bool] = True

    def __init__(self, config: StreamConfig, predictor: "StreamingPredictor") -> None:
        self.config = config

    def _anchors(self, p: _Plan, tau_i: int) -> bool:
        every = self.config.reanchor_every
        due = p.carry is None or bool(every and p.carry.since_anchor + 1 >= every)
        return p.ready(tau_i) and due

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None:
        m = model.metadata
        for p in plans:
            p.warp_history(model.spec)
        anchored = [p for p in plans if self._anchors(p, m.tau_i)]
        stepped = [p for p in plans if p not in anchored]
        if anchored:
            pred, last, _ = rollout_exact(model, np.stack([p.x[-m.tau_i:] for p in anchored]))
            for j, p in enumerate(anchored):
                p.carry = _Carry(_take_state(last.state, j), 0)
                p.steps = m.tau_i + m.tau_p - 1
                p.finish(_forecast(p, pred, j) if p.want_forecast else None)
        if stepped:
            self._step(model, stepped, m.tau_i)

    def _step(self, model: ExportedModel, plans: list[_Plan], tau_i: int) -> None:
        states, prevs = [], []
        for p in plans:
            if p.carry is None:   # first scan of the stream
                states.append(model.zero_state(1))
                prevs.append(None)
            else:
                states.append(warp_state(p.carry.state, model.spec, p.frames[-2].pose,
                                         p.frames[-1].pose))
                prevs.append(p.x[-2])
        xs = np.stack([p.x[-1] for p in plans])
        last, _ = observe(model, xs[:, None], _stack(states), prevs)
        ready = [j for j, p in enumerate(plans) if p.ready(tau_i) and p.want_forecast]
        pred = (predict(model, _take(last, ready), xs[ready], [prevs[j] for j in ready])
                if ready else None)
        for j, p in enumerate(plans):
            since = (0 if p.carry is None else p.carry.since_anchor) + 1
            p.carry = _Carry(_take_state(last.state, j), since)
            p.steps = 1 + (model.metadata.tau_p - 1 if j in ready else 0)
            p.finish(_forecast(p, pred, ready.index(j)) if j in ready else None)


# --- streaming mode --------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Track:
    """One rolling frame's running recurrence (the answering one, or a re-anchor's), after its
    last step; every array in the frame of lattice cell ``cell`` of anchor ``anchor``."""

    anchor: Anchor
    cell: Cell
    state: dict[str, np.ndarray]             # (1, C, h, w) each
    prev: np.ndarray | None                  # (1, H, W) the last step's input (motion features)
    prob: np.ndarray | None                  # (1, H, W) the last step's output (fed back)
    visible: tuple[np.ndarray, ...]          # the last tau_i observed visibility masks
    observed: int                            # observed steps since its zero state
    out: StepOutput | None = None            # the last observed step's output, for a forecast
    before: np.ndarray | None = None         # (1, H, W) the input of the step before the last


class _Reanchor:
    """A new frame's init-phase and catch-up, run off the caller's thread when there is a worker
    (else in slices by the pushes until the switch). Items run in order; each advances
    :attr:`track`. The stream submits an item only for a validated scan."""

    def __init__(self, mode: "StreamingMode", model: ExportedModel, track: _Track) -> None:
        self._mode, self._model = mode, model
        self.track = track
        self.steps = 0              # every step it ran
        self.worker_steps = 0       # those the worker ran
        self._queue: list[Callable[[], None]] = []
        self._futures: list[Future] = []
        self._lock = threading.Lock()

    def add(self, frame: _Frame, fill: int) -> None:
        def item(on_worker: bool = False) -> None:
            track, steps = self._mode.advance(self._model, self.track, frame, fill)
            self.track, self.steps = track, self.steps + steps
            self.worker_steps += steps if on_worker else 0
        worker = self._mode.worker
        if worker is not None:
            self._futures.append(worker.submit(item, True))
        else:
            with self._lock:
                self._queue.append(item)

    def run_some(self, n: int) -> int:
        """Run up to ``n`` queued items on this thread; returns the steps they took."""
        before = self.steps
        with self._lock:
            todo, self._queue = self._queue[:n], self._queue[n:]
        for item in todo:
            item()
        return self.steps - before

    @property
    def queued(self) -> int:
        return len(self._queue)

    def finish(self) -> tuple[_Track, int]:
        """Wait for the worker (or run what is left here); returns the track and the steps run
        here (0 when a worker ran them)."""
        for f in self._futures:
            f.result()
        ran = self.run_some(len(self._queue))
        return self.track, ran

    def cancel(self) -> None:
        for f in self._futures:
            f.cancel()


@dataclass(frozen=True)
class _RollingCarry:
    """What streaming mode carries from scan to scan (replaced, never modified, per push; the
    stream's last ``tau_i`` frames are the history a re-anchor re-rasterises)."""

    schedule: FrameSchedule
    track: _Track
    reanchor: _Reanchor | None


class StreamingMode:
    """One observed step per scan in a rolling, heading-anchored frame, plus the prediction
    phase (see the module docstring and :mod:`ogm_infer.rolling`)."""

    name: ClassVar[str] = "streaming"
    needs_grids: ClassVar[bool] = False

    def __init__(self, config: StreamConfig, predictor: "StreamingPredictor") -> None:
        self.config = config
        formulation = predictor.model.metadata.formulation
        if formulation.rolling is None:   # check_mode refused this already; kept for type checks
            raise ConfigMismatch("streaming mode needs a model of the rolling formulation")
        self.rolling: RollingConfig = formulation.rolling
        self.spec = predictor.model.spec
        self.builder = predictor._builder
        self.worker = predictor._reanchor_worker() if config.reanchor_async else None

    # --- one scan in one frame -------------------------------------------------------------------
    def rasterise(self, anchor: Anchor, cell: Cell, frame: _Frame) -> GridFrame:
        """The scan's grid in lattice cell ``cell`` of ``anchor``: its points rasterised there,
        or a pushed grid resampled there (nearest: the one resample of this mode, for callers
        that push grids instead of scans)."""
        if frame.points is not None:
            return self.builder.build(frame.points,
                                      anchor.placement(frame.pose, cell, self.rolling.stride_cells))
        dst = anchor.frame_pose(cell)
        g = frame.grid
        vis = warp_to_frame(g.visible, self.spec, frame.pose, dst, NEAREST)
        return GridFrame(warp_to_frame(g.occupied & g.visible, self.spec, frame.pose, dst, NEAREST),
                         vis)

    def advance(self, model: ExportedModel, track: _Track, frame: _Frame, fill: int
                ) -> tuple[_Track, int]:
        """``fill`` fed-back steps in the track's frame (scans that did not arrive), then move to
        the scan's lattice cell and observe it. Returns the new track and the steps run."""
        state, prev, prob, steps = track.state, track.prev, track.prob, 0
        for _ in range(fill if prob is not None else 0):
            out = step(model, prob, prev, state, fill=True)
            state, prev, prob, steps = out.state, prob, out.prob, steps + 1
        cell = track.anchor.cell_of(frame.pose)
        rows, cols = cell_shift(track.cell, cell, self.rolling.stride_cells)
        visible = track.visible
        if (rows, cols) != (0, 0):
            state = shift_state(state, self.spec.shape, rows, cols)
            prev = None if prev is None else shift_cells(prev, rows, cols)
            visible = tuple(shift_cells(v, rows, cols) for v in visible)
        grid = self.rasterise(track.anchor, cell, frame)
        x = grid.input_grid()[None]
        out = step(model, x, prev, state)
        tau_i = model.metadata.tau_i
        return _Track(track.anchor, cell, out.state, x, out.prob, (visible + (grid.visible,))[-tau_i:],
                      track.observed + 1, out, prev), steps + 1

    def fresh(self, model: ExportedModel, anchor: Anchor, frame: _Frame) -> _Track:
        cell = anchor.cell_of(frame.pose)
        return _Track(anchor, cell, model.zero_state(1), None, None, (), 0)

    def periods(self, model: ExportedModel, gap: float | None) -> int:
        """Scan periods since the last scan (1 when on time); the stream resets past max_gap_s."""
        if gap is None:
            return 1
        return max(1, int(math.floor(gap / model.metadata.dt + 0.5)))

    # --- a batch of pushes -----------------------------------------------------------------------
    def run(self, model: ExportedModel, plans: list[_Plan]) -> None:
        for p in plans:
            self._run_one(model, p)

    def _run_one(self, model: ExportedModel, p: _Plan) -> None:
        m = model.metadata
        frame = p.frames[-1]
        carry: _RollingCarry | None = p.carry
        gap = None if carry is None else frame.timestamp - p.frames[-2].timestamp
        fill = self.periods(model, gap) - 1
        schedule = FrameSchedule(self.spec, self.rolling) if carry is None else carry.schedule.copy()
        sf = schedule.push(frame.pose)
        reanchor = None if carry is None else carry.reanchor
        if carry is None:
            track = self.fresh(model, schedule.anchors[sf.answer], frame)
        elif sf.switch:
            track, ran = reanchor.finish()
            p.steps += ran
            p.background_steps = reanchor.worker_steps
            reanchor = None
        else:
            track = carry.track
        track, ran = self.advance(model, track, frame, fill)
        p.steps += ran
        if sf.trigger:
            # The new frame's init-phase over the last tau_i scans (this one included), from
            # zero state, each re-rasterised in the new frame.
            history = p.frames[-m.tau_i:]
            reanchor = _Reanchor(self, model,
                                 self.fresh(model, schedule.anchors[sf.pending], history[0]))
            for k, f in enumerate(history):
                reanchor.add(f, 0 if k == 0 else
                             self.periods(model, f.timestamp - history[k - 1].timestamp) - 1)
        elif sf.pending is not None:
            reanchor.add(frame, fill)
        if reanchor is not None and reanchor.queued:
            # No worker: the re-anchor runs in slices over the scans up to its switch (included).
            left = self.rolling.reanchor_lag + 1 - (schedule.count - 1 - schedule.started[sf.pending])
            p.steps += reanchor.run_some(-(-reanchor.queued // max(1, left)))
        p.carry = _RollingCarry(schedule, track, reanchor)
        if not (p.want_forecast and track.observed >= m.tau_i):
            p.finish(None)
            return
        pred = predict(model, track.out, track.prev, track.before)
        p.steps += m.tau_p - 1
        p.finish(self._forecast(p, track, pred))

    def _forecast(self, p: _Plan, track: _Track, pred: PredictionPhase) -> Forecast:
        m = p.stream.model.metadata
        frame = p.frames[-1]
        recent = p.frames[-m.tau_i:]
        dt = float(np.median(np.diff([x.timestamp for x in recent]))) if len(recent) > 1 else m.dt
        raw, comp = pred.probs[0], None if pred.compensation is None else pred.compensation[0]
        no_evidence = ~np.logical_or.reduce(track.visible)
        rolling_pose = track.anchor.frame_pose(track.cell)
        out_pose = rolling_pose
        if self.config.output_frame == "ego":
            # Into the ego frame at t0: once per returned grid, never inside the feedback loop.
            raw = warp_to_frame(raw, self.spec, rolling_pose, frame.pose, BILINEAR, 0.0)
            if comp is not None:
                # Deferred to its first read: a planner or a ROS answer never reads it, and
                # its warp is 10 grids of resampling per scan.
                comp = functools.partial(warp_to_frame, comp, self.spec, rolling_pose,
                                         frame.pose, BILINEAR, 0.0)
            no_evidence = ~warp_to_frame(~no_evidence, self.spec, rolling_pose, frame.pose, NEAREST)
            out_pose = frame.pose
        probs = raw if m.calibration is None else m.calibration.apply(raw)
        return Forecast(probs=probs, raw_probs=raw, calibrated=m.calibration is not None,
                        no_evidence=no_evidence, t0_pose=frame.pose, t0_timestamp=frame.timestamp,
                        timestamps=frame.timestamp + dt * np.arange(1, m.tau_p + 1),
                        spec=self.spec, compensation=comp, frame=self.config.output_frame,
                        frame_pose=out_pose)


MODES: dict[str, type[ExactMode] | type[IncrementalMode] | type[StreamingMode]] = {
    ExactMode.name: ExactMode, IncrementalMode.name: IncrementalMode,
    StreamingMode.name: StreamingMode}


class _Workers:
    """The re-anchor worker thread of one loaded model, shared by its streams, started on first
    use: one thread, so that a re-anchor takes the second core and no more."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None

    def get(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="ogm-reanchor")
            return self._pool


class StreamingPredictor:
    """One stream over an :class:`ExportedModel` (see the module docstring)."""

    def __init__(self, model: ExportedModel, config: StreamConfig = StreamConfig(),
                 preprocess: PreprocessConfig | None = None, spec: GridSpec | None = None,
                 farneback: FarnebackParams | None = None,
                 sensor: SensorSetup | None = None, _workers: "_Workers | None" = None) -> None:
        model.check_config(spec, preprocess, farneback)
        formulation = model.metadata.formulation
        mode = config.mode or formulation.default_mode
        formulation.check_mode(mode)
        self.model = model
        self.config = config
        self.sensor = sensor
        self.preprocess = model.preprocess_for(sensor)
        self._builder = GridBuilder(model.spec, self.preprocess)
        self._workers = _workers if _workers is not None else _Workers()
        self.mode: Mode = MODES[mode](config, self)
        self._lock = threading.Lock()
        self._frames: tuple[_Frame, ...] = ()
        self._frames_seen = 0
        self._carry: Any = None

    @classmethod
    def from_export_dir(cls, path: str | None = None, mode: str | None = None, threads: int = 1,
                        backend: str = "onnxruntime", config: StreamConfig | None = None,
                        session: SessionConfig | None = None, **checks: Any) -> "StreamingPredictor":
        """Load an export directory (None: the shipped default model) and open one stream.

        ``checks`` (``preprocess``, ``spec``, ``farneback``) are the caller's own configuration:
        it must match the model's metadata or :class:`~ogm_infer.errors.ConfigMismatch` is
        raised. ``sensor`` (a :class:`SensorSetup`: mounting height, field of view) builds the
        grids for another sensor setup, if the model's sensor limits accept it
        (:meth:`ExportedModel.preprocess_for`)."""
        session = session or SessionConfig(intra_op_threads=threads)
        config = config or StreamConfig(mode=mode)
        return cls(ExportedModel.load(path, backend=backend, session=session), config, **checks)

    def new_stream(self, config: StreamConfig | None = None) -> "StreamingPredictor":
        """Another stream over the same loaded model (its inference sessions and re-anchor
        worker)."""
        return StreamingPredictor(self.model, config or self.config, sensor=self.sensor,
                                  _workers=self._workers)

    def _reanchor_worker(self) -> ThreadPoolExecutor:
        return self._workers.get()

    # --- properties ----------------------------------------------------------------------------
    @property
    def spec(self) -> GridSpec:
        return self.model.spec

    @property
    def mode_name(self) -> str:
        """The mode this stream runs (the model's native one when none was asked for)."""
        return self.mode.name

    def carried_state(self) -> dict[str, np.ndarray] | None:
        """A copy of the recurrent state the stream carries to its next scan (incremental and
        streaming modes; None for exact mode, or before the first scan): for monitoring, e.g.
        that state norms stay bounded over a long drive."""
        with self._lock:
            c = self._carry
            if isinstance(c, _RollingCarry):
                return {k: v.copy() for k, v in c.track.state.items()}
            if isinstance(c, _Carry):
                return {k: v.copy() for k, v in c.state.items()}
            return None

    @property
    def frames_seen(self) -> int:
        return self._frames_seen

    @property
    def last_timestamp(self) -> float | None:
        return self._frames[-1].timestamp if self._frames else None

    # --- pushing -------------------------------------------------------------------------------
    def push(self, points: np.ndarray, pose: Pose2D, timestamp: float,
             forecast: bool = True) -> PushResult:
        """One lidar scan (``(N, 4)`` float32 x, y, z, reflectance in the sensor frame), the
        sensor's pose in the world frame and the scan's time in seconds. ``forecast=False``
        observes the scan without running the prediction phase."""
        with self._lock:
            plan = self._plan(points, pose, timestamp, forecast)
            self.mode.run(self.model, [plan])
            self._commit(plan)
        return plan.result

    def push_grid(self, frame: GridFrame, pose: Pose2D, timestamp: float,
                  forecast: bool = True) -> PushResult:
        """A ready-made grid (in its own sensor frame) instead of a scan."""
        if not isinstance(frame, GridFrame):
            raise InvalidGrid(f"push_grid takes a GridFrame, got {type(frame).__name__}")
        return self.push(frame, pose, timestamp, forecast)   # type: ignore[arg-type]

    def reset(self) -> None:
        with self._lock:
            if isinstance(self._carry, _RollingCarry) and self._carry.reanchor is not None:
                self._carry.reanchor.cancel()
            self._frames, self._frames_seen, self._carry = (), 0, None

    # --- internals -----------------------------------------------------------------------------
    def _plan(self, data: np.ndarray | GridFrame, pose: Any, timestamp: Any,
              want_forecast: bool) -> _Plan:
        """Validate one push and build its frame; raises a StreamError, changes nothing."""
        pose = _check_pose(pose)
        ts = _check_timestamp(timestamp)
        reset, reason = False, None
        frames = self._frames
        if frames:
            last = frames[-1]
            gap = ts - last.timestamp
            if gap <= 0:
                raise NonMonotonicTimestamp(f"timestamp {ts!r} is not after the last one "
                                            f"({last.timestamp!r})")
            if gap > self.config.max_gap_s:
                reset = True
                reason = (f"gap of {gap:.3f} s since the last scan exceeds max_gap_s="
                          f"{self.config.max_gap_s} s: stream restarted")
            else:
                self._check_jump(last, pose, gap)
        new = self._frame(data, pose, ts)
        if reset:
            frames = ()
        # Incremental mode needs the previous grid even when tau_i is 1.
        frames = (frames + (new,))[-max(2, self.model.metadata.tau_i):]
        seen = (0 if reset else self._frames_seen) + 1
        return _Plan(self, frames, seen, reset, reason, bool(want_forecast),
                     carry=None if reset else self._carry)

    def _check_jump(self, last: _Frame, pose: Pose2D, gap: float) -> None:
        c = self.config
        dist = math.hypot(pose.x - last.pose.x, pose.y - last.pose.y)
        dyaw = abs(float(wrap_angle(pose.yaw - last.pose.yaw)))
        if dist > c.max_speed_mps * gap + c.jump_slack_m:
            raise PoseJump(f"pose moved {dist:.2f} m in {gap:.3f} s (limit "
                           f"{c.max_speed_mps} m/s + {c.jump_slack_m} m)")
        if dyaw > c.max_yaw_rate * gap + c.jump_slack_rad:
            raise PoseJump(f"pose turned {math.degrees(dyaw):.1f} deg in {gap:.3f} s (limit "
                           f"{c.max_yaw_rate} rad/s + {c.jump_slack_rad} rad)")

    def _frame(self, data: np.ndarray | GridFrame, pose: Pose2D, ts: float) -> _Frame:
        if isinstance(data, GridFrame):
            if data.occupied.shape != self.spec.shape:
                raise InvalidGrid(f"grid shape {data.occupied.shape} does not match the model's "
                                  f"grid spec {self.spec.shape}")
            return _Frame(GridFrame(data.occupied.copy(), data.visible.copy()), pose, ts)
        points = validate_scan(data)
        if len(points) == 0:
            raise InvalidScan("a scan must hold at least one point, got an empty array")
        if self.mode.needs_grids:
            return _Frame(self._builder(points), pose, ts)
        # Kept (a copy: the caller may reuse its buffer) to be rasterised in rolling frames.
        return _Frame(None, pose, ts, points.copy())

    def _commit(self, plan: _Plan) -> None:
        self._frames = plan.frames
        self._frames_seen = plan.frames_seen
        self._carry = plan.carry

    # --- batches of streams --------------------------------------------------------------------
    @staticmethod
    def push_batch(requests: Sequence[PushRequest]) -> list[PushResult | StreamError]:
        """Push one scan (or :class:`GridFrame`) each into several streams of one model, running
        each step of all of them as one batched call. The result for a bad request is its
        :class:`~ogm_infer.errors.StreamError` (that stream is left unchanged, the others go on)."""
        if not requests:
            return []
        bad = [type(r).__name__ for r in requests if not isinstance(r, PushRequest)]
        if bad:
            raise BatchError(f"push_batch takes PushRequest items, got {sorted(set(bad))}")
        streams = [r.stream for r in requests]
        model = streams[0].model
        if any(s.model is not model for s in streams):
            raise BatchError("push_batch needs streams over one loaded model (use new_stream)")
        if len({id(s) for s in streams}) != len(streams):
            raise BatchError("push_batch got the same stream twice; push its scans in order instead")
        order = sorted(range(len(streams)), key=lambda i: id(streams[i]))
        for i in order:  # a fixed lock order: concurrent batches cannot deadlock
            streams[i]._lock.acquire()
        try:
            return StreamingPredictor._run_batch(model, requests)
        finally:
            for i in order:
                streams[i]._lock.release()

    @staticmethod
    def _run_batch(model: ExportedModel, requests: Sequence[PushRequest]
                   ) -> list[PushResult | StreamError]:
        results: list[PushResult | StreamError | None] = [None] * len(requests)
        plans: dict[int, _Plan] = {}
        for i, r in enumerate(requests):
            try:
                plans[i] = r.stream._plan(r.data, r.pose, r.timestamp, r.forecast)
            except StreamError as e:
                results[i] = e
        # One run per mode and configuration: a mode object carries its stream's settings.
        by_mode: dict[tuple[type, StreamConfig], list[_Plan]] = {}
        for p in plans.values():
            by_mode.setdefault((type(p.stream.mode), p.stream.config), []).append(p)
        for group in by_mode.values():
            group[0].stream.mode.run(model, group)
        for i, p in plans.items():
            p.stream._commit(p)
            results[i] = p.result
        return results  # type: ignore[return-value]


def _check_pose(pose: Any) -> Pose2D:
    if isinstance(pose, Pose2D):
        return pose
    try:
        return Pose2D.from_array(np.asarray(pose, dtype=np.float64))
    except (ValueError, TypeError) as e:
        raise InvalidPose(f"pose must be a finite Pose2D or (x, y, yaw): {e}") from None


def _check_timestamp(ts: Any) -> float:
    try:
        t = float(ts)
    except (TypeError, ValueError):
        raise InvalidTimestamp(f"timestamp must be a number of seconds, got {ts!r}") from None
    if not math.isfinite(t):
        raise InvalidTimestamp(f"timestamp must be finite, got {t}")
    return t


def state_spec(spec: GridSpec, shape: tuple[int, int]) -> GridSpec:
    """The grid spec of a state tensor of ``shape``: the same area, coarser cells."""
    h, w = shape
    if spec.rows * w != spec.cols * h:
        raise ValueError(f"state {h}x{w} is not a uniform scaling of the {spec.rows}x{spec.cols} grid")
    return replace(spec, rows=h, cols=w, resolution=spec.resolution * spec.rows / h)


def warp_state(state: dict[str, np.ndarray], spec: GridSpec, src: Pose2D, dst: Pose2D) -> dict[str, np.ndarray]:
    """Bilinear warp of every ``(1, C, h, w)`` state tensor from ``src``'s frame into ``dst``'s, each
    at its own resolution; cells from outside the old grid get 0 (the zero state)."""
    out = {}
    for k, a in state.items():
        s = state_spec(spec, a.shape[-2:])
        out[k] = warp_to_frame(a[0], s, src, dst, BILINEAR, 0.0)[None]
    return out


def _stack(states: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([s[k] for s in states]) for k in states[0]}


def _take_state(state: dict[str, np.ndarray], j: int) -> dict[str, np.ndarray]:
    return {k: v[j:j + 1].copy() for k, v in state.items()}


def _take(out: StepOutput, idx: list[int]) -> StepOutput:
    return StepOutput(out.prob[idx], None if out.compensation is None else out.compensation[idx],
                      {k: v[idx] for k, v in out.state.items()},
                      None if out.motion is None else tuple(out.motion[i] for i in idx))


def _forecast(plan: _Plan, pred: PredictionPhase, i: int) -> Forecast:
    m = plan.stream.model.metadata
    f = plan.frames[-m.tau_i:]
    t0 = f[-1].timestamp
    dt = float(np.median(np.diff([x.timestamp for x in f]))) if len(f) > 1 else m.dt
    raw = pred.probs[i]
    probs = raw if m.calibration is None else m.calibration.apply(raw)
    return Forecast(probs=probs, raw_probs=raw, calibrated=m.calibration is not None,
                    no_evidence=~plan.visible[-m.tau_i:].any(axis=0),
                    t0_pose=f[-1].pose, t0_timestamp=t0,
                    timestamps=t0 + dt * np.arange(1, m.tau_p + 1),
                    spec=plan.stream.spec,
                    compensation=None if pred.compensation is None else pred.compensation[i])


# The batch entry point, importable beside the class: `from ogm_infer.predictor import push_batch`.
push_batch = StreamingPredictor.push_batch
