"""The rolling frame: a frame with fixed axes whose origin moves in whole lattice steps.

Written once for the runtime's ``streaming`` mode, the whole-drive dataset builder and the
training-side streaming rollout (the ``rolling`` formulation, :mod:`ogm_infer.formulation`).

* An **anchor** is a sensor pose. Its lattice has the anchor's axes and points
  ``anchor.xy + R(anchor.yaw) (i, j) * step`` with ``step = stride_cells * resolution``; lattice
  cell ``(i, j)`` is the frame ``Pose2D(point, anchor.yaw)``, and the GridSpec is laid out in it
  exactly as in a sensor frame (:mod:`ogm_infer.geometry`). A scan is observed in the lattice
  cell nearest its sensor (:meth:`Anchor.cell_of`), so the sensor sits within half a step of the
  grid's usual sensor point and within the re-anchor threshold of its heading.
* Each scan is rasterised straight into its frame (:meth:`Anchor.placement`,
  :meth:`ogm_infer.scan_to_grid.GridBuilder.build`); no grid is resampled.
* Moving from cell ``a`` to cell ``b`` shifts every grid and every state tensor by whole cells of
  its own resolution (:func:`shift_cells`, :func:`shift_state`): rows by
  ``(b.i - a.i) * stride_cells`` cells of the grid, columns by ``(b.j - a.j) * stride_cells``
  (things ahead come nearer as the frame moves forward). Cells shifted in from outside are 0:
  the zero state, and "free or unknown" for grids.
* :class:`FrameSchedule` decides, scan by scan, which anchor answers and when a re-anchor starts
  (the heading has drifted past ``reanchor_deg`` from the anchor, or, with ``max_age``, the
  anchor has seen that many scans) and when the new anchor takes over (``reanchor_lag`` received
  scans later). The new anchor is the trigger scan's pose; its
  init-phase runs over the last ``tau_i`` scans re-rasterised in it, then steps through the
  scans up to the switch, beside the old frame that keeps answering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .formulation import RollingConfig
from .geometry import GridSpec, Pose2D, wrap_angle
from .scan_to_grid import GridPlacement

Cell = tuple[int, int]
# Lattice coordinates are rounded to this many parts of a step before the nearest cell is taken.
# A pose exactly on a tie between two cells (a synthetic drive moving exactly half a step) must
# fall in the same cell wherever the world origin is, and a UTM-sized origin (5e5, 5.7e6 m)
# moves a position difference by about 1e-10 m of float rounding, enough to flip a tie. 1e-6 of a
# step (a few micrometres) absorbs that and is far below any real pose's precision: the only
# cells that change are those of positions less than half a millionth of a step short of a tie,
# which now round up with it (none on the real sample: its golden and parity tests are as
# before).
TIE_PARTS = 1_000_000


@dataclass(frozen=True)
class Anchor:
    """An anchor pose and its lattice step (metres)."""

    pose: Pose2D
    step: float

    def cell_of(self, pose: Pose2D) -> Cell:
        """The lattice cell nearest ``pose``'s position (ties round up), its lattice coordinates
        rounded to :data:`TIE_PARTS` parts of a step first."""
        c, s = math.cos(self.pose.yaw), math.sin(self.pose.yaw)
        dx, dy = pose.x - self.pose.x, pose.y - self.pose.y
        u, v = (c * dx + s * dy) / self.step, (-s * dx + c * dy) / self.step
        # In integers once quantised: floor((n + parts / 2) / parts) has no rounding of its own.
        half = TIE_PARTS // 2
        return ((round(u * TIE_PARTS) + half) // TIE_PARTS,
                (round(v * TIE_PARTS) + half) // TIE_PARTS)

    def frame_pose(self, cell: Cell) -> Pose2D:
        """The world pose of lattice cell ``cell``'s frame."""
        c, s = math.cos(self.pose.yaw), math.sin(self.pose.yaw)
        u, v = cell[0] * self.step, cell[1] * self.step
        return Pose2D(self.pose.x + c * u - s * v, self.pose.y + s * u + c * v, self.pose.yaw)

    def placement(self, sensor: Pose2D, cell: Cell, stride_cells: int) -> GridPlacement:
        """Where the grid of lattice cell ``cell`` lies for a scan taken at ``sensor``. The scan
        is classified around its own nearest cell, whatever ``cell`` is asked for, so its grids
        at any two cells are exact whole-cell shifts of each other."""
        own = self.cell_of(sensor)
        return GridPlacement(sensor.inverse().compose(self.pose), cell[0] * stride_cells,
                             cell[1] * stride_cells, own[0] * stride_cells, own[1] * stride_cells)

    def drift(self, pose: Pose2D) -> float:
        """Heading of ``pose`` relative to the anchor's, in degrees (absolute)."""
        return abs(math.degrees(float(wrap_angle(pose.yaw - self.pose.yaw))))


def make_anchor(pose: Pose2D, spec: GridSpec, config: RollingConfig) -> Anchor:
    return Anchor(pose, config.stride_cells * spec.resolution)


def cell_shift(src: Cell, dst: Cell, stride_cells: int) -> tuple[int, int]:
    """Rows and columns (grid cells) that content moves by when the frame goes from ``src`` to
    ``dst``."""
    return (dst[0] - src[0]) * stride_cells, (dst[1] - src[1]) * stride_cells


def shift_cells(a: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``out[..., r, c] = a[..., r - rows, c - cols]``, 0 where that lies outside ``a``."""
    if rows == 0 and cols == 0:
        # In a's own memory order: a backend's channels-last state stays channels-last.
        return a.copy(order="K")
    h, w = a.shape[-2:]
    if abs(rows) >= h or abs(cols) >= w:
        return np.zeros_like(a)
    dst_r, src_r = (slice(rows, h), slice(0, h - rows)) if rows >= 0 else \
        (slice(0, h + rows), slice(-rows, h))
    dst_c, src_c = (slice(cols, w), slice(0, w - cols)) if cols >= 0 else \
        (slice(0, w + cols), slice(-cols, w))
    # One pass: copy the kept block, zero only the strips shifted in (the state tensors are
    # megabytes; zero-filling all of it first doubled the memory traffic).
    out = np.empty_like(a)
    out[..., dst_r, dst_c] = a[..., src_r, src_c]
    out[..., slice(0, rows) if rows >= 0 else slice(h + rows, h), :] = 0
    out[..., :, slice(0, cols) if cols >= 0 else slice(w + cols, w)] = 0
    return out


def state_shift(shape: tuple[int, int], grid_shape: tuple[int, int], rows: int,
                cols: int) -> tuple[int, int]:
    """A grid shift of ``rows, cols`` cells in cells of a tensor of spatial ``shape``; refuses a
    shift that is not whole cells there."""
    h, w = shape
    H, W = grid_shape
    if (rows * h) % H or (cols * w) % W:
        raise ValueError(f"a shift of {rows}x{cols} grid cells is not whole cells of a {h}x{w} "
                         f"tensor on a {H}x{W} grid")
    return rows * h // H, cols * w // W


def shift_state(state: dict[str, np.ndarray], grid_shape: tuple[int, int], rows: int,
                cols: int) -> dict[str, np.ndarray]:
    """Every ``(N, C, h, w)`` state tensor shifted by ``rows, cols`` grid cells, each in whole
    cells of its own resolution, zero-filled."""
    return {k: shift_cells(v, *state_shift(v.shape[-2:], grid_shape, rows, cols))
            for k, v in state.items()}


@dataclass(frozen=True)
class ScanFrames:
    """What :class:`FrameSchedule` says about one received scan.

    ``answer`` is the anchor (its :attr:`ScheduledAnchor.index`) that observes the scan and
    forecasts from it. ``trigger``: this scan starts a re-anchor; ``pending`` is the new anchor's
    index while one runs (it observes this scan too, after its init-phase when ``trigger``);
    ``switch``: the pending anchor takes over with this scan (then ``answer`` is it)."""

    answer: int
    pending: int | None = None
    trigger: bool = False
    switch: bool = False


@dataclass(frozen=True)
class ScheduledAnchor:
    """An anchor of a stream: the ``index``-th it made (from 0), started at received scan
    ``started``."""

    index: int
    anchor: Anchor
    started: int


@dataclass(frozen=True)
class FrameSchedule:
    """The rolling frame's re-anchor rule as a state machine over received scans; the runtime
    and the dataset builder step the same one, so they agree on every frame.

    A value: ``schedule.push(pose)`` returns the next schedule and the scan's
    :class:`ScanFrames`. It holds only what a later scan can use, the answering anchor and the
    pending re-anchor's (:attr:`anchors`, at most two), so a stream that runs for days holds no
    more than one that has just started; :func:`plan_stream` collects the whole history."""

    spec: GridSpec
    config: RollingConfig
    count: int = 0                          # scans received
    active: ScheduledAnchor | None = None
    pending: ScheduledAnchor | None = None

    @property
    def anchors(self) -> tuple[ScheduledAnchor, ...]:
        """The anchors a later scan can use: the answering one, then the pending one."""
        return tuple(a for a in (self.active, self.pending) if a is not None)

    @property
    def switches_next(self) -> bool:
        """Whether the next scan makes the pending anchor the answering one."""
        return self.pending is not None and self.count - self.pending.started >= self.config.reanchor_lag

    def _new(self, index: int, pose: Pose2D) -> ScheduledAnchor:
        return ScheduledAnchor(index, make_anchor(pose, self.spec, self.config), self.count)

    def push(self, pose: Pose2D) -> tuple["FrameSchedule", ScanFrames]:
        active, pending = self.active, self.pending
        if active is None:
            active = self._new(0, pose)
            out = ScanFrames(active.index)
        elif self.switches_next:
            active, pending = pending, None
            out = ScanFrames(active.index, switch=True)
        else:
            out = ScanFrames(active.index, None if pending is None else pending.index)
        age = self.count - active.started   # scans the answering anchor has seen
        if pending is None and (
                active.anchor.drift(pose) > self.config.reanchor_deg
                or (self.config.max_age is not None and age >= self.config.max_age)):
            pending = self._new(active.index + 1, pose)
            out = ScanFrames(out.answer, pending.index, trigger=True, switch=out.switch)
        return replace(self, count=self.count + 1, active=active, pending=pending), out


@dataclass(frozen=True)
class StreamPlan:
    """A whole stream's frames, decided in advance from its poses (the dataset builder and the
    training rollout; the runtime steps the same :class:`FrameSchedule` scan by scan).

    ``frames[j]`` is scan ``j``'s :class:`ScanFrames`; anchor ``m`` started at scan
    ``started[m]`` and answers from ``switch[m]`` (None: the stream ended before its switch, so
    nothing it computes is ever used); ``cells[m][j]`` is the lattice cell of scan ``j`` in
    anchor ``m`` for every scan that anchor needs: its init-phase history (the ``tau_i`` scans up
    to its trigger), the scans it observes, and ``tau_p`` scans past its last answer (targets)."""

    frames: tuple[ScanFrames, ...]
    anchors: tuple[Anchor, ...]
    started: tuple[int, ...]
    switch: tuple[int | None, ...]
    cells: tuple[dict[int, Cell], ...]
    tau_i: int

    def history(self, m: int) -> range:
        """The scans anchor ``m``'s init-phase runs over (anchor 0 has none: it starts from zero
        state at the stream's first scan)."""
        if m == 0:
            return range(0)
        return range(max(0, self.started[m] - self.tau_i + 1), self.started[m] + 1)

    def rasters(self) -> list[tuple[int, int]]:
        """Every ``(anchor, scan)`` grid the stream needs, in order."""
        return [(m, j) for m, cells in enumerate(self.cells) for j in sorted(cells)]


def plan_stream(poses: list[Pose2D], spec: GridSpec, config: RollingConfig, tau_i: int,
                tau_p: int) -> StreamPlan:
    """The :class:`StreamPlan` of a stream of consecutive scans at ``poses``, from its start."""
    schedule = FrameSchedule(spec, config)
    made: list[ScheduledAnchor] = []
    frames = []
    for p in poses:
        schedule, f = schedule.push(p)
        frames.append(f)
        for a in schedule.anchors:
            if a.index == len(made):
                made.append(a)
    anchors, started = tuple(a.anchor for a in made), tuple(a.started for a in made)
    n, count = len(poses), len(made)
    switch: list[int | None] = [0] + [None] * (count - 1)
    for j, f in enumerate(frames):
        if f.switch:
            switch[f.answer] = j
    cells: list[dict[int, Cell]] = []
    for m, anchor in enumerate(anchors):
        if switch[m] is None:
            cells.append({})
            continue
        first = 0 if m == 0 else max(0, started[m] - tau_i + 1)
        nxt = next((switch[k] for k in range(m + 1, count) if switch[k] is not None), None)
        last = n - 1 if nxt is None else min(n - 1, nxt - 1 + tau_p)
        cells.append({j: anchor.cell_of(poses[j]) for j in range(first, last + 1)})
    return StreamPlan(tuple(frames), anchors, started, tuple(switch), tuple(cells), tau_i)
