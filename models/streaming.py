"""The training-side streaming rollout: the runtime's ``streaming`` mode on torch tensors.

A stream (``ogm_datasets.streams``: whole-drive grids rasterised in the rolling frame, and the
:class:`~ogm_infer.rolling.StreamPlan` recomputed from its poses) runs exactly as the runtime's
:class:`~ogm_infer.stream.streaming_mode.StreamingMode` runs it, step for step:

* the answering frame observes every scan: its state, previous input and visibility shift by
  whole cells to the scan's lattice cell (:func:`shift`, zero fill: the same copy as
  :func:`ogm_infer.rolling.shift_cells`, so both sides agree bit for bit), then one step;
* at a re-anchor trigger a new track starts from zero state over the ``tau_i`` history scans in
  the new anchor, observes the scans up to its switch, and then answers;
* a dropped scan (``StreamSample.drops``) is a fed-back step in the frame of the last observed
  one (the runtime's ``g - 1`` fill steps);
* at the branch scans the prediction phase runs from the answering track's last step
  (``tau_p - 1`` steps on its own output, :func:`ogm_infer.timing.step_input`), with the
  runtime's prediction-phase features (``fed_back_features = "advected"``: constant velocity's
  change from the last observed pair, :mod:`ogm_infer.advection`) and its compensation prior
  (``compensation_prior``: on observed steps from the track's previous input, on the branch's
  fed-back steps from the last observed pair, none on a dropped scan's fill step).

Every step's output is scored against the grid of the scan one period later, in that step's
frame (the target's grid shifted from its cell to the step's: exact, both are rasters of one
lattice); branches against the ``tau_p`` scans after theirs. Truncated backpropagation: every
``tbptt`` scans the rollout hands the outputs so far to ``on_chunk`` (the trainer's backward)
and detaches every state, so gradients reach back at most ``tbptt`` scans (plus a branch's own
steps). Streams of a batch run in lockstep: the answering frames' steps and the branches are
batched; re-anchor tracks and fill steps run per stream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ogm_infer.advection import ConstantVelocity, batch_change, batch_constant_velocity, batch_delta
from ogm_infer.features import FarnebackParams, batch_motion_features
from ogm_infer.rolling import Cell, StreamPlan, cell_shift, state_shift
from ogm_infer.timing import StepInput, step_input

from .rollout import RolloutError, SteppedModel

State = dict[str, tuple[Tensor, ...]]


def shift(t: Tensor, rows: int, cols: int) -> Tensor:
    """``out[..., r, c] = t[..., r - rows, c - cols]``, 0 outside (differentiable)."""
    if rows == 0 and cols == 0:
        return t
    h, w = t.shape[-2:]
    if abs(rows) >= h or abs(cols) >= w:
        return torch.zeros_like(t)
    p = F.pad(t, (max(cols, 0), max(-cols, 0), max(rows, 0), max(-rows, 0)))
    r0, c0 = max(-rows, 0), max(-cols, 0)
    return p[..., r0:r0 + h, c0:c0 + w]


def shift_state(state: State, grid_shape: tuple[int, int], rows: int, cols: int) -> State:
    return {name: tuple(shift(t, *state_shift(t.shape[-2:], grid_shape, rows, cols)) for t in ts)
            for name, ts in state.items()}


@dataclass
class StreamSample:
    """One stream as the rollout takes it: ``ogm``/``visible`` ``(R, H, W)`` float tensors of its
    grids, ``index[(anchor, scan)]`` the grid of a scan in an anchor, and the scans it drops."""

    plan: StreamPlan
    index: dict[tuple[int, int], int]
    ogm: Tensor
    visible: Tensor
    drops: frozenset[int] = frozenset()

    @property
    def length(self) -> int:
        return len(self.plan.frames)

    def cell(self, m: int, j: int) -> Cell:
        return self.plan.cells[m][j]


def droppable(plan: StreamPlan, j: int) -> bool:
    """Whether scan ``j`` can be dropped without changing the stream's frames: no re-anchor
    starts, runs or switches from the scan before it to ``tau_i`` scans after it (so the runtime,
    which never sees the scan, keeps the same schedule and re-anchor history)."""
    lo, hi = j - 1, min(len(plan.frames) - 1, j + plan.tau_i)
    if lo < 0 or j >= len(plan.frames) - 1:
        return False
    return all(f.pending is None and not f.switch for f in plan.frames[lo:hi + 1])


@dataclass
class Scored:
    """One output to score: sample ``b``'s logit ``(H, W)`` (and the step's input and
    compensation, Diff models) against grid ``target`` of that sample shifted by ``shift``.
    ``source``: the grid of the scan the step's input stands for (observed or fed back), and its
    shift into the step's frame: its visibility is the input's (the optional difference term)."""

    b: int
    logit: Tensor
    inputs: Tensor
    compensation: Tensor | None
    target: int
    shift: tuple[int, int]
    source: tuple[int, tuple[int, int]] | None = None
    prior: Tensor | None = None   # the compensation prior inside ``compensation``


@dataclass
class Branch:
    """A prediction phase: sample ``b`` at scan ``scan``, ``logits`` ``(tau_p, H, W)`` in the
    frame of anchor ``anchor``'s cell ``cell``, with the targets it has (None past the end) and,
    per step, the grid its input stands for (:class:`Scored`'s ``source``)."""

    b: int
    scan: int
    anchor: int
    cell: Cell
    logits: Tensor
    inputs: Tensor
    compensation: Tensor | None
    targets: list[tuple[int, tuple[int, int]] | None]
    sources: list[tuple[int, tuple[int, int]] | None] = field(default_factory=list)
    prior: Tensor | None = None   # (tau_p, H, W) the compensation prior of each step, or None


@dataclass
class Chunk:
    """What the rollout produced since the last truncation."""

    steps: list[Scored] = field(default_factory=list)
    branches: list[Branch] = field(default_factory=list)


@dataclass
class _Track:
    anchor: int
    cell: Cell
    state: State
    prev: Tensor | None          # (1, H, W) last input
    logit: Tensor | None         # (1, H, W) last output
    comp: Tensor | None
    observed: int
    before: Tensor | None = None  # (1, H, W) the input of the step before the last
    prior: Tensor | None = None   # (1, H, W) the compensation prior of the last step
    # Constant velocity of (prev, before) when the last step computed it (an observed step with
    # the prior): a branch from this track reuses its flow, as the runtime's StepOutput.motion.
    cv: ConstantVelocity | None = None


class _Runner:
    def __init__(self, model: SteppedModel, samples: list[StreamSample], stride: int,
                 farneback: FarnebackParams, chunk: Chunk) -> None:
        self.model, self.samples, self.stride, self.farneback = model, samples, stride, farneback
        self.cfg = model.config
        self.chunk = chunk
        self.grid_shape = tuple(samples[0].ogm.shape[-2:])

    def zero(self, m: int, cell: Cell, like: Tensor) -> _Track:
        return _Track(m, cell, self.model.init_state(1, like.device, like.dtype, self.grid_shape),
                      None, None, None, 0)

    def _features(self, prevs: list[Tensor | None], x: Tensor) -> Tensor | None:
        if not self.cfg.uses_features:
            return None
        # float() first: bf16 (training under autocast) has no numpy dtype.
        prev_np = [None if p is None else p[0].detach().float().cpu().numpy() for p in prevs]
        feats = batch_motion_features(self.cfg.features, prev_np, x.detach().float().cpu().numpy(),
                                      self.farneback)
        return torch.from_numpy(feats).to(x.device, x.dtype)

    def _observed_prior(self, tracks: list[_Track], x: Tensor
                        ) -> tuple[Tensor | None, list[ConstantVelocity] | None]:
        """The compensation prior of an observed step (``ogm_infer.step_loop.step``'s): constant
        velocity's one-frame change of each input by the flow from the track's previous input,
        with the per-track constant velocity it came from."""
        if self.cfg.compensation_prior == "none" or all(t.prev is None for t in tracks):
            return None, None
        befores = [None if t.prev is None else t.prev[0].detach().float().cpu().numpy()
                   for t in tracks]
        moved = batch_constant_velocity(x.detach().float().cpu().numpy(), befores, self.farneback)
        return torch.from_numpy(batch_delta(moved, 0)).to(x.device, x.dtype), moved

    def step(self, tracks: list[_Track], xs: list[Tensor], feats: Tensor | None = None,
             prior: Tensor | None = None, cvs: list[ConstantVelocity] | None = None) -> list[_Track]:
        """One batched step of ``tracks`` on inputs ``xs`` (each ``(1, H, W)``); ``feats``: the
        step's motion features when they are not the inputs' own; ``prior`` ``(N, H, W)``: the
        compensation prior, ``cvs`` the constant velocity of each input it came from."""
        x = torch.cat(xs)
        state = {k: tuple(torch.cat([t.state[k][i] for t in tracks]) for i in range(len(v)))
                 for k, v in tracks[0].state.items()}
        if feats is None:
            feats = self._features([t.prev for t in tracks], x)
        out = self.model.step(x[:, None], feats, state,
                              prior=None if prior is None else prior[:, None])
        new = []
        for b, t in enumerate(tracks):
            st = {k: tuple(s[b:b + 1] for s in v) for k, v in out.state.items()}
            comp = None if out.compensation is None else out.compensation[b:b + 1, 0]
            new.append(_Track(t.anchor, t.cell, st, x[b:b + 1], out.logit[b:b + 1, 0], comp,
                              t.observed, t.prev, None if prior is None else prior[b:b + 1],
                              None if cvs is None else cvs[b]))
        return new

    def move(self, t: _Track, cell: Cell) -> _Track:
        rows, cols = cell_shift(t.cell, cell, self.stride)
        if (rows, cols) == (0, 0):
            return t
        moved = (lambda g: None if g is None else shift(g, rows, cols))
        return _Track(t.anchor, cell, shift_state(t.state, self.grid_shape, rows, cols),
                      moved(t.prev), t.logit, t.comp, t.observed, moved(t.before), t.prior)

    def target(self, b: int, t: _Track, j: int) -> tuple[int, tuple[int, int]] | None:
        """Grid of scan ``j`` in track ``t``'s anchor, and its shift into ``t``'s cell."""
        s = self.samples[b]
        r = s.index.get((t.anchor, j))
        if r is None:
            return None
        return r, cell_shift(s.cell(t.anchor, j), t.cell, self.stride)

    def score(self, b: int, t: _Track, j: int) -> None:
        """Record track ``t``'s last output as the prediction of scan ``j``."""
        tg = self.target(b, t, j)
        if tg is not None:
            self.chunk.steps.append(Scored(b, t.logit[0], t.prev[0], None if t.comp is None
                                           else t.comp[0], *tg, self.target(b, t, j - 1),
                                           None if t.prior is None else t.prior[0]))

    def observe(self, items: list[tuple[int, _Track, int]]) -> list[_Track]:
        """Observe scan ``j`` in each ``(b, track, j)`` (moved to the scan's cell), batched."""
        moved = [self.move(t, self.samples[b].cell(t.anchor, j)) for b, t, j in items]
        xs = [self.samples[b].ogm[self.samples[b].index[(t.anchor, j)]][None]
              for (b, _, j), t in zip(items, moved)]
        prior, cvs = self._observed_prior(moved, torch.cat(xs))
        out = self.step(moved, xs, prior=prior, cvs=cvs)
        for (b, _, j), t in zip(items, out):
            t.observed += 1
            self.score(b, t, j + 1)
        return out

    def fill(self, b: int, t: _Track, j: int) -> _Track:
        """A fed-back step standing in for the dropped scan ``j - 1``; predicts scan ``j``."""
        [t2] = self.step([t], [torch.sigmoid(t.logit)])
        t2.observed = t.observed
        self.score(b, t2, j)
        return t2

    def branch(self, items: list[tuple[int, _Track, int]]) -> None:
        """The prediction phase from each ``(b, track, scan)``, batched."""
        tau_i, tau_p = self.cfg.tau_i, self.cfg.tau_p
        tracks = [t for _, t, _ in items]
        logits, inputs = [torch.cat([t.logit for t in tracks])], [torch.cat([t.prev for t in tracks])]
        comps = [None if tracks[0].comp is None else torch.cat([t.comp for t in tracks])]
        zero = torch.zeros_like(logits[0])
        given = [torch.cat([zero[i:i + 1] if t.prior is None else t.prior for i, t in enumerate(tracks)])]
        cur = tracks
        moved = None
        if all(t.cv is not None for t in tracks):
            moved = [t.cv for t in tracks]
        elif self.cfg.fed_back_features == "advected" or self.cfg.compensation_prior != "none":
            # float() first: bf16 (autocast) has no numpy dtype.
            to_np = (lambda g: None if g is None else g[0].detach().float().cpu().numpy())
            moved = batch_constant_velocity(np.stack([to_np(t.prev) for t in tracks]),
                                            [to_np(t.before) for t in tracks], self.farneback)
        cvs = moved if self.cfg.fed_back_features == "advected" else None
        priors = moved if self.cfg.compensation_prior != "none" else None
        like = tracks[0].prev
        for k in range(tau_i + 1, tau_i + tau_p):
            src = step_input(k, tau_i, self.cfg.feedback)
            xs = [torch.sigmoid(t.logit) if src is StepInput.FED_BACK else torch.zeros_like(t.logit)
                  for t in cur]
            feats = prior = None
            if cvs is not None and src is StepInput.FED_BACK:
                feats = torch.from_numpy(batch_change(cvs, k - tau_i)).to(like.device, like.dtype)
            if priors is not None and src is StepInput.FED_BACK:
                prior = torch.from_numpy(batch_delta(priors, k - tau_i)).to(like.device, like.dtype)
            cur = self.step(cur, xs, feats, prior)
            given.append(zero if prior is None else prior)
            logits.append(torch.cat([t.logit for t in cur]))
            inputs.append(torch.cat([t.prev for t in cur]))
            comps.append(None if cur[0].comp is None else torch.cat([t.comp for t in cur]))
        L = torch.stack(logits, 1)
        X = torch.stack(inputs, 1)
        C = None if comps[0] is None else torch.stack(comps, 1)
        P = torch.stack(given, 1) if self.cfg.compensation_prior != "none" else None
        for i, (b, t, j) in enumerate(items):
            targets = [self.target(b, t, j + k) for k in range(1, tau_p + 1)]
            sources = [self.target(b, t, j + k - 1) for k in range(1, tau_p + 1)]
            self.chunk.branches.append(Branch(b, j, t.anchor, t.cell, L[i], X[i],
                                              None if C is None else C[i], targets, sources,
                                              None if P is None else P[i]))


def _detach(t: _Track) -> _Track:
    d = (lambda x: None if x is None else x.detach())
    return _Track(t.anchor, t.cell, {k: tuple(s.detach() for s in v) for k, v in t.state.items()},
                  d(t.prev), d(t.logit), d(t.comp), t.observed, d(t.before), d(t.prior), t.cv)


def streaming_rollout(model: SteppedModel, samples: list[StreamSample], stride_cells: int,
                      branch_at: Callable[[int], bool], farneback: FarnebackParams = FarnebackParams(),
                      tbptt: int | None = None,
                      on_chunk: Callable[[Chunk], None] | None = None) -> Chunk:
    """Run ``samples`` (streams of equal length) through ``model`` as the runtime's streaming
    mode does. ``branch_at(j)``: run the prediction phase after scan ``j`` (where the answering
    frame has observed ``tau_i`` scans). Every ``tbptt`` scans (and at the end) the outputs go to
    ``on_chunk`` and the states are detached; without ``on_chunk`` everything produced is
    returned (parity checks, evaluation)."""
    if not samples:
        raise RolloutError("streaming_rollout needs at least one stream")
    length = samples[0].length
    if any(s.length != length for s in samples):
        raise RolloutError("streams of one batch must have the same length")
    cfg = model.config
    whole = Chunk()
    chunk = Chunk() if on_chunk is not None else whole
    run = _Runner(model, samples, stride_cells, farneback, chunk)
    like = samples[0].ogm
    fg: list[_Track] = [run.zero(0, s.cell(0, 0), like) for s in samples]
    jobs: list[_Track | None] = [None] * len(samples)

    def flush(final: bool) -> None:
        nonlocal chunk
        if on_chunk is None:
            return
        on_chunk(chunk)
        if not final:
            chunk = Chunk()
            run.chunk = chunk
            fg[:] = [_detach(t) for t in fg]
            jobs[:] = [None if t is None else _detach(t) for t in jobs]

    for j in range(length):
        observe = []
        for b, s in enumerate(samples):
            f = s.plan.frames[j]
            if f.switch:
                fg[b], jobs[b] = jobs[b], None
            if j in s.drops:
                continue
            late = 0   # consecutive dropped scans just before this one: one fill step each
            while j - 1 - late in s.drops:
                late += 1
            for i in range(late):
                fg[b] = run.fill(b, fg[b], j - late + 1 + i)
            observe.append((b, fg[b], j))
        if observe:
            for (b, _, _), t in zip(observe, run.observe(observe)):
                fg[b] = t
        for b, s in enumerate(samples):
            f = s.plan.frames[j]
            if j in s.drops:
                continue
            if f.trigger and s.plan.switch[f.pending] is not None:
                hist = [h for h in s.plan.history(f.pending) if h not in s.drops]
                t = run.zero(f.pending, s.cell(f.pending, hist[0]), like)
                for h in hist:
                    [t] = run.observe([(b, t, h)])
                jobs[b] = t
            elif f.pending is not None and jobs[b] is not None:
                [jobs[b]] = run.observe([(b, jobs[b], j)])
        if branch_at(j):
            items = [(b, fg[b], j) for b, s in enumerate(samples)
                     if j not in s.drops and fg[b].observed >= cfg.tau_i]
            if items:
                run.branch(items)
        if tbptt and (j + 1) % tbptt == 0 and j + 1 < length:
            flush(False)
    flush(True)
    return whole
