"""The runtime's step loop: init-phase and prediction phase on an exported model, batched.

The same timing as the training-side rollout (``ogm_models.rollout``, docs/ARCHITECTURE.md
"Sequence timing"): step ``k`` takes input ``x_k`` and predicts frame ``k + 1``; observed inputs
for ``k <= tau_i``, then the model's own probability (``feedback == "prediction"``, eq. 8) or a
blank grid (eq. 7); motion features ``motion_features(kind, x_{k-1}, x_k)``, zero at the first
step of a sequence. The forecast is the output of the last observed step and of the ``tau_p - 1``
prediction steps after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .features import motion_features
from .exported_model import ExportedModel, StepOutput


def batch_features(model: ExportedModel, prev, curr: np.ndarray) -> np.ndarray | None:
    """Motion features for a batch, ``(N, H, W)`` inputs -> ``(N, 2, H, W)`` (None without features).

    ``prev`` is ``(N, H, W)``, None at a sequence start, or a list with one previous grid or None
    per sample (streams at different points of their sequence)."""
    kind = model.metadata.features
    if kind == "none":
        return None
    fb = model.metadata.farneback
    prevs = [None] * curr.shape[0] if prev is None else prev
    return np.stack([motion_features(kind, prevs[i], curr[i], fb) for i in range(curr.shape[0])])


def observe(model: ExportedModel, grids: np.ndarray, state: dict[str, np.ndarray],
            prev=None, trace: list[StepOutput] | None = None) -> tuple[StepOutput, np.ndarray]:
    """Observed steps over ``grids`` ``(N, K, H, W)`` from ``state``; ``prev`` is the input before
    the first of them, as for :func:`batch_features`. Returns the last step's output
    (with the new state) and the last input; ``trace`` (parity checks) collects every step's."""
    out = None
    for j in range(grids.shape[1]):
        x = np.ascontiguousarray(grids[:, j], dtype=np.float32)
        out = model.step(x, batch_features(model, prev, x), state)
        state, prev = out.state, x
        if trace is not None:
            trace.append(out)
    if out is None:
        raise ValueError("observe needs at least one grid")
    return out, prev


@dataclass
class Prediction:
    probs: np.ndarray                 # (N, tau_p, H, W)
    compensation: np.ndarray | None   # (N, tau_p, H, W) for Diff models
    final_state: dict[str, np.ndarray]  # after the last prediction step


def predict(model: ExportedModel, last: StepOutput, last_input: np.ndarray) -> Prediction:
    """The prediction phase after the last observed step: ``tau_p - 1`` steps with output feedback,
    starting from ``last`` (its prob is the first forecast frame). ``last.state`` is not modified."""
    m = model.metadata
    probs, comps = [last.prob], [last.compensation]
    out, prev = last, last_input
    for _ in range(m.tau_p - 1):
        x = out.prob if m.feedback == "prediction" else np.zeros_like(out.prob)
        x = np.ascontiguousarray(x, dtype=np.float32)
        out = model.step(x, batch_features(model, prev, x), out.state)
        prev = x
        probs.append(out.prob)
        comps.append(out.compensation)
    comp = None if comps[0] is None else np.stack(comps, axis=1)
    return Prediction(np.stack(probs, axis=1), comp, out.state)


def rollout_exact(model: ExportedModel, grids: np.ndarray) -> tuple[Prediction, StepOutput, np.ndarray]:
    """The paper's semantics: init-phase over ``grids`` ``(N, tau_i, H, W)`` from zero state, then
    the prediction phase. Also returns the last observed step and input (the incremental mode's
    anchor)."""
    last, last_input = observe(model, grids, model.zero_state(grids.shape[0]), None)
    return predict(model, last, last_input), last, last_input
