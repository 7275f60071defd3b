"""Exact mode (``"exact"``, the paper's semantics): per scan, the last ``tau_i`` grids warped into
the current frame (:func:`ogm_infer.warp.frames_to_common_frame`, the function ``ogm-prepare``
uses), the init-phase over them from zero state, then ``tau_p - 1`` prediction steps:
``tau_i + tau_p - 1`` steps per forecast. Nothing is carried from scan to scan but the history."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ..formulation import EXACT
from ..step_loop import rollout_exact
from ..warp import frames_to_common_frame
from .forecast import build_forecast
from .mode import Carry, ModeContext, ModeOutcome
from .validation import AcceptedScan


class ExactMode:
    """The paper's protocol per scan: init-phase from zero state, then the prediction phase."""

    name: ClassVar[str] = EXACT
    needs_grids: ClassVar[bool] = True

    def __init__(self, context: ModeContext) -> None:
        self.model = context.model

    def push(self, history: tuple[AcceptedScan, ...], carry: Carry | None,
             want_forecast: bool) -> ModeOutcome:
        m, spec = self.model.metadata, self.model.spec
        if not want_forecast or len(history) < m.tau_i:   # observe-only, or warming up
            return ModeOutcome(None)
        recent = history[-m.tau_i:]
        occ, vis = frames_to_common_frame([s.grid for s in recent], [s.pose for s in recent],
                                          recent[-1].pose, spec)
        pred, _, _ = rollout_exact(self.model, (occ & vis).astype(np.float32)[None])
        comp = None if pred.compensation is None else pred.compensation[0]
        return ModeOutcome(build_forecast(m, spec, recent, pred.probs[0], comp, ~vis.any(axis=0)),
                           steps=m.tau_i + m.tau_p - 1)
