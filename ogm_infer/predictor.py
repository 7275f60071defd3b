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

Until ``tau_i`` scans have been seen the stream is warming up: a :class:`PushResult` without a
forecast. ``push(..., forecast=False)`` only observes a scan (its grid enters the history; in
incremental mode the state steps through it) and skips the prediction phase: what a server does
with the scans a client sent faster than the model runs. Bad input raises a typed
:class:`~ogm_infer.errors.StreamError` and leaves the stream as it was; a gap longer than
``max_gap_s`` between scans restarts the stream (``PushResult.reset``).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from .backends import SessionConfig
from .config_dict import DictConfig
from .errors import ConfigError, InputError, InvalidScan, StreamError
from .exported_model import ExportedModel, StepOutput
from .features import FarnebackParams
from .geometry import GridSpec, Pose2D, to_ros_occupancy, wrap_angle
from .scan_to_grid import GridBuilder, GridFrame, PreprocessConfig, SensorSetup, validate_scan
from .step_loop import PredictionPhase, observe, predict, rollout_exact
from .warp import BILINEAR, frames_to_common_frame, warp_to_frame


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

    mode: str = "exact"
    max_gap_s: float = 0.5            # a longer gap between scans restarts the stream
    max_speed_mps: float = 70.0       # translation allowed per scan: max_speed * gap + slack
    max_yaw_rate: float = 3.0         # rad/s; rotation allowed: max_yaw_rate * gap + slack
    jump_slack_m: float = 0.5
    jump_slack_rad: float = 0.1
    reanchor_every: int = 0           # incremental: every N-th scan runs the exact init-phase (0 = never)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {tuple(MODES)}, got {self.mode!r}")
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
    """

    probs: np.ndarray                 # (tau_p, H, W) float32
    raw_probs: np.ndarray             # (tau_p, H, W) float32, the model's output
    calibrated: bool
    no_evidence: np.ndarray           # (H, W) bool
    t0_pose: Pose2D
    t0_timestamp: float
    timestamps: np.ndarray            # (tau_p,) float64
    spec: GridSpec
    compensation: np.ndarray | None   # (tau_p, H, W) for Diff models

    def ros_occupancy(self) -> np.ndarray:
        """``(tau_p, W, H)`` int8 in ``nav_msgs/OccupancyGrid`` layout, -1 without evidence."""
        return to_ros_occupancy(self.probs, self.no_evidence, self.spec)


@dataclass
class PushResult:
    forecast: Forecast | None         # None while warming up, or when not asked for
    frames_seen: int                  # scans accepted since the stream (re)started
    reset: bool = False               # this scan restarted the stream
    reason: str | None = None         # why it restarted
    forecast_requested: bool = True   # False: an observe-only push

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
    grid: GridFrame
    pose: Pose2D
    timestamp: float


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
    carry: _Carry | None                    # the mode's carried state, None at a (re)start
    x: np.ndarray | None = None             # (tau_i or fewer, H, W) inputs in the current frame
    visible: np.ndarray | None = None       # (same, H, W) visibility in the current frame
    result: PushResult | None = None

    def ready(self, tau_i: int) -> bool:
        return len(self.frames) >= tau_i

    def warp_history(self, spec: GridSpec) -> None:
        f = self.frames
        occ, vis = frames_to_common_frame([x.grid for x in f], [x.pose for x in f], f[-1].pose, spec)
        self.x = (occ & vis).astype(np.float32)
        self.visible = vis

    def finish(self, forecast: Forecast | None) -> None:
        self.result = PushResult(forecast, self.frames_seen, self.reset, self.reason,
                                 self.want_forecast)


class Mode(Protocol):
    """How a stream turns its history into steps: runs a batch of plans of one model, filling
    each plan's ``result`` (and ``carry``)."""

    name: ClassVar[str]

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None: ...


class ExactMode:
    """The paper's protocol per scan: init-phase from zero state, then the prediction phase."""

    name: ClassVar[str] = "exact"

    def __init__(self, config: StreamConfig) -> None:
        self.config = config

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None:
        tau_i = model.metadata.tau_i
        todo = [p for p in plans if p.want_forecast and p.ready(tau_i)]
        for p in plans:
            if p not in todo:   # warming up, or observe-only: nothing to run
                p.finish(None)
        if not todo:
            return
        for p in todo:
            p.warp_history(model.spec)
        pred, _, _ = rollout_exact(model, np.stack([p.x[-tau_i:] for p in todo]))
        for j, p in enumerate(todo):
            p.finish(_forecast(p, pred, j))


class IncrementalMode:
    """Carried, egomotion-warped state: one observed step per scan plus the prediction phase."""

    name: ClassVar[str] = "incremental"

    def __init__(self, config: StreamConfig) -> None:
        self.config = config

    def _anchors(self, p: _Plan, tau_i: int) -> bool:
        every = self.config.reanchor_every
        due = p.carry is None or bool(every and p.carry.since_anchor + 1 >= every)
        return p.ready(tau_i) and due

    def run(self, model: ExportedModel, plans: list[_Plan]) -> None:
        tau_i = model.metadata.tau_i
        for p in plans:
            p.warp_history(model.spec)
        anchored = [p for p in plans if self._anchors(p, tau_i)]
        stepped = [p for p in plans if p not in anchored]
        if anchored:
            pred, last, _ = rollout_exact(model, np.stack([p.x[-tau_i:] for p in anchored]))
            for j, p in enumerate(anchored):
                p.carry = _Carry(_take_state(last.state, j), 0)
                p.finish(_forecast(p, pred, j) if p.want_forecast else None)
        if stepped:
            self._step(model, stepped, tau_i)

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
        pred = predict(model, _take(last, ready), xs[ready]) if ready else None
        for j, p in enumerate(plans):
            since = (0 if p.carry is None else p.carry.since_anchor) + 1
            p.carry = _Carry(_take_state(last.state, j), since)
            p.finish(_forecast(p, pred, ready.index(j)) if j in ready else None)


MODES: dict[str, type[ExactMode] | type[IncrementalMode]] = {
    ExactMode.name: ExactMode, IncrementalMode.name: IncrementalMode}


class StreamingPredictor:
    """One stream over an :class:`ExportedModel` (see the module docstring)."""

    def __init__(self, model: ExportedModel, config: StreamConfig = StreamConfig(),
                 preprocess: PreprocessConfig | None = None, spec: GridSpec | None = None,
                 farneback: FarnebackParams | None = None,
                 sensor: SensorSetup | None = None) -> None:
        model.check_config(spec, preprocess, farneback)
        self.model = model
        self.config = config
        self.mode: Mode = MODES[config.mode](config)
        self.sensor = sensor
        self.preprocess = model.preprocess_for(sensor)
        self._builder = GridBuilder(model.spec, self.preprocess)
        self._lock = threading.Lock()
        self._frames: tuple[_Frame, ...] = ()
        self._frames_seen = 0
        self._carry: _Carry | None = None

    @classmethod
    def from_export_dir(cls, path: str | None = None, mode: str = "exact", threads: int = 1,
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
        """Another stream over the same loaded model (and its inference sessions)."""
        return StreamingPredictor(self.model, config or self.config, sensor=self.sensor)

    # --- properties ----------------------------------------------------------------------------
    @property
    def spec(self) -> GridSpec:
        return self.model.spec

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
        grid = self._grid(data)
        if reset:
            frames = ()
        # Incremental mode needs the previous grid even when tau_i is 1.
        frames = (frames + (_Frame(grid, pose, ts),))[-max(2, self.model.metadata.tau_i):]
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

    def _grid(self, data: np.ndarray | GridFrame) -> GridFrame:
        if isinstance(data, GridFrame):
            if data.occupied.shape != self.spec.shape:
                raise InvalidGrid(f"grid shape {data.occupied.shape} does not match the model's "
                                  f"grid spec {self.spec.shape}")
            return GridFrame(data.occupied.copy(), data.visible.copy())
        points = validate_scan(data)
        if len(points) == 0:
            raise InvalidScan("a scan must hold at least one point, got an empty array")
        return self._builder(points)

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
        by_mode: dict[type, list[_Plan]] = {}
        for p in plans.values():
            by_mode.setdefault(type(p.stream.mode), []).append(p)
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
                      {k: v[idx] for k, v in out.state.items()})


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
