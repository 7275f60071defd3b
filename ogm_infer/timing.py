"""Sequence timing and the per-step input rule, written once for training and the runtime.

A sequence holds frames ``1..T``. Step ``k`` (1-based) takes input ``x_k`` and outputs the
prediction of frame ``k + 1``:

* ``k <= tau_i`` (init-phase): ``x_k`` is the observed grid of frame ``k``;
* ``k > tau_i`` (prediction phase): ``x_k`` is the model's own previous probability (feedback
  ``"prediction"``, the paper's eq. 8; Ext configurations and Diff models), or a blank grid
  (feedback ``"blank"``, eq. 7; ED and ED-Di Base).

Observed frames after ``tau_i`` are never inputs: they are the targets. The torch rollout
(``ogm_models.rollout``) and the runtime's step loop (:mod:`ogm_infer.step_loop`) both ask
:func:`step_input` which input a step takes.
"""

from __future__ import annotations

from enum import Enum

FEEDBACKS = ("prediction", "blank")


class StepInput(Enum):
    OBSERVED = "observed"
    FED_BACK = "fed_back"
    BLANK = "blank"


def step_input(k: int, tau_i: int, feedback: str) -> StepInput:
    """Which input step ``k`` (1-based) takes, for ``tau_i`` observed steps and ``feedback``."""
    if k < 1:
        raise ValueError(f"steps count from 1, got {k}")
    if feedback not in FEEDBACKS:
        raise ValueError(f"feedback must be one of {FEEDBACKS}, got {feedback!r}")
    if k <= tau_i:
        return StepInput.OBSERVED
    return StepInput.FED_BACK if feedback == "prediction" else StepInput.BLANK
