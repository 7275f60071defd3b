"""The runtime's step loop: init-phase and prediction phase on an exported model, batched.

The timing and the per-step input rule are :mod:`ogm_infer.timing`'s, the same the training-side
rollout (``ogm_models.rollout``) uses; motion features are
:func:`ogm_infer.features.batch_motion_features`, zero at the first step of a sequence, except on
the prediction phase's fed-back steps of a model exported with ``fed_back_features = "advected"``:
there they are constant velocity's change (:mod:`ogm_infer.advection`) from the last observed
pair, the step's input and the one before it. A model with ``compensation_prior =
"constant_velocity"`` adds constant velocity's signed change to its learned compensation on every
step after the first (observed steps: by the flow from the previous input; fed-back steps: from
the last observed pair), but a dropped scan's fill step. The forecast is the output of the last observed
step and of the ``tau_p - 1`` prediction steps after it.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .advection import batch_change, batch_constant_velocity, batch_delta, batch_delta_change
from .exported_model import ExportedModel, StepOutput
from .features import batch_motion_features
from .timing import StepInput, step_input

PrevGrids = np.ndarray | Sequence[np.ndarray | None] | None


def step(model: ExportedModel, x: np.ndarray, prev: PrevGrids,
         state: dict[str, np.ndarray], fill: bool = False) -> StepOutput:
    """One step on input ``x`` ``(N, H, W)`` whose previous inputs were ``prev``. ``fill``: a
    fed-back step standing in for a dropped scan, which gets no compensation prior."""
    m = model.metadata
    x = np.ascontiguousarray(x, dtype=np.float32)
    if m.compensation_prior != "constant_velocity" or fill or prev is None:
        return model.step(x, batch_motion_features(m.features, prev, x, m.farneback), state)
    # Constant velocity's one-frame change of each input by its own last flow (none for a
    # stream without a previous input: the first step of its sequence).
    motion = tuple(batch_constant_velocity(x, prev, m.farneback))
    out = model.step(x, batch_motion_features(m.features, prev, x, m.farneback), state,
                     batch_delta(motion, 0))
    return replace(out, motion=motion)


def observe(model: ExportedModel, grids: np.ndarray, state: dict[str, np.ndarray],
            prev: PrevGrids = None, trace: list[StepOutput] | None = None
            ) -> tuple[StepOutput, np.ndarray]:
    """Observed steps over ``grids`` ``(N, K, H, W)`` from ``state``; ``prev`` is the input before
    the first of them (see :func:`~ogm_infer.features.batch_motion_features`). Returns the last
    step's output (with the new state) and the last input; ``trace`` (parity checks) collects
    every step's output."""
    if grids.shape[1] == 0:
        raise ValueError("observe needs at least one grid")
    out = None
    for j in range(grids.shape[1]):
        x = np.ascontiguousarray(grids[:, j], dtype=np.float32)
        out = step(model, x, prev, state)
        state, prev = out.state, x
        if trace is not None:
            trace.append(out)
    return out, prev


@dataclass
class PredictionPhase:
    """The forecast of a batch: outputs of the last observed step and the prediction steps."""

    probs: np.ndarray                   # (N, tau_p, H, W)
    # Each step's (N, H, W) compensation for Diff models, stacked by :attr:`compensation`.
    compensations: tuple[np.ndarray, ...] | None
    final_state: dict[str, np.ndarray]  # after the last prediction step

    @functools.cached_property
    def compensation(self) -> np.ndarray | None:
        """``(N, tau_p, H, W)`` for Diff models, stacked on its first read: a stream that
        never reads a forecast's compensation never copies it."""
        return None if self.compensations is None else np.stack(self.compensations, axis=1)


def predict(model: ExportedModel, last: StepOutput, last_input: np.ndarray,
            before: PrevGrids = None) -> PredictionPhase:
    """The prediction phase after the last observed step: ``tau_p - 1`` steps whose inputs
    :func:`~ogm_infer.timing.step_input` chooses, starting from ``last`` (its prob is the first
    forecast frame). ``last_input`` was that step's input and ``before`` the input of the step
    before it (as :func:`step`'s ``prev``; read by a model with advected fed-back features or
    a constant-velocity compensation prior). ``last.state`` is not modified."""
    m = model.metadata
    probs, comps = [last.prob], [last.compensation]
    out, prev = last, last_input
    moved = last.motion   # the last observed step's extrapolation, when it made one
    if moved is None and (m.fed_back_features == "advected"
                          or m.compensation_prior == "constant_velocity"):
        moved = batch_constant_velocity(np.asarray(last_input, dtype=np.float32), before,
                                        m.farneback)
    cvs = moved if m.fed_back_features == "advected" else None
    priors = moved if m.compensation_prior == "constant_velocity" else None
    # The prediction phase's steps are all fed back or all blank (timing.step_input).
    fed_back_steps = (range(1, m.tau_p) if step_input(m.tau_i + 1, m.tau_i, m.feedback)
                      is StepInput.FED_BACK else range(0))
    priors_features = None
    if moved is not None and fed_back_steps:
        # Every fed-back step reads the grids before and after it: all of them in one splat.
        for cv in moved:
            cv.extend(fed_back_steps[-1] + 1)
        if cvs is not None and priors is not None:   # both from one subtraction
            priors_features = batch_delta_change(moved, fed_back_steps)
    for k in range(m.tau_i + 1, m.tau_i + m.tau_p):
        fed_back = step_input(k, m.tau_i, m.feedback) is StepInput.FED_BACK
        x = np.ascontiguousarray(out.prob if fed_back else np.zeros_like(out.prob), dtype=np.float32)
        n = k - m.tau_i
        if fed_back and priors_features is not None:
            prior, feats = (a[n - fed_back_steps.start] for a in priors_features)
        else:
            feats = (batch_change(cvs, n) if cvs is not None and fed_back
                     else batch_motion_features(m.features, prev, x, m.farneback))
            prior = batch_delta(priors, n) if priors is not None and fed_back else None
        # The first step checks the inputs; the others' are made alike.
        out = (model.step if k == m.tau_i + 1 else model.run_step)(x, feats, out.state, prior)
        prev = x
        probs.append(out.prob)
        comps.append(out.compensation)
    return PredictionPhase(np.stack(probs, axis=1), None if comps[0] is None else tuple(comps),
                           out.state)


def rollout_exact(model: ExportedModel, grids: np.ndarray, trace: list[StepOutput] | None = None
                  ) -> tuple[PredictionPhase, StepOutput, np.ndarray]:
    """The paper's semantics: init-phase over ``grids`` ``(N, tau_i, H, W)`` from zero state, then
    the prediction phase. Also returns the last observed step and its input; ``trace`` as
    :func:`observe`'s."""
    last, last_input = observe(model, grids, model.zero_state(grids.shape[0]), None, trace)
    before = grids[:, -2] if grids.shape[1] >= 2 else None
    return predict(model, last, last_input, before), last, last_input
