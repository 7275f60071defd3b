"""The sequence runner: loops a model's step modules over a segment (docs/ARCHITECTURE.md,
"Sequence timing").

For grids ``(N, T, H, W)`` (frames 1..T) the rollout makes ``T - 1`` steps. Step ``k`` (1-based)
takes input ``x_k`` and outputs the prediction of frame ``k + 1``:

which input is the rule of :func:`ogm_infer.timing.step_input`, shared with the runtime: the
observed grid ``grids[:, k - 1]``, the model's own previous probability ``sigmoid(logit_{k-1})``
(eq. 8), or a blank grid (eq. 7). Observed frames after ``tau_i`` are never read.

Motion features at step ``k`` are ``motion_features(kind, x_{k-1}, x_k)`` from
:mod:`ogm_infer.features` (the runtime's own function), zero at ``k = 1``, computed on numpy from
whatever grids the model was given, observed or fed back (Farneback on ``uint8(255 p)``).

Gradients and the feedback (decision): by default the gradient *does* flow through the
fed-back probability grid into earlier steps, so a prediction is trained also as the input of
the next steps, as it is used at run time. Motion features are computed outside autograd and
enter as constants (OpenCV's Farneback has no gradient; the two-channel difference uses the same
numpy function so that training and the runtime share one implementation). ``detach_feedback=
True`` cuts the gradient at the fed-back grid instead (truncated BPTT through the input path;
the recurrent state still carries gradients across all steps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from ogm_infer.errors import InputError
from ogm_infer.advection import ConstantVelocity, batch_change, batch_constant_velocity, batch_delta
from ogm_infer.features import FarnebackParams, batch_motion_features, motion_features
from ogm_infer.timing import StepInput, step_input

from .config import DOWNSAMPLE, ModelConfig


class RolloutError(InputError):
    """The grids do not fit the model or the timing."""


class StepResultLike(Protocol):
    logit: Tensor
    compensation: Tensor | None
    state: dict[str, tuple[Tensor, ...]]


class SteppedModel(Protocol):
    """What the rollout needs of a network (``ogm_models.nets.OGMNet``): its config, its zero
    state and one step."""

    config: ModelConfig

    def init_state(self, batch: int, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float32,
                   grid_shape: tuple[int, int] | None = None) -> dict[str, tuple[Tensor, ...]]: ...

    def step(self, grid: Tensor, features: Tensor | None, state: dict[str, tuple[Tensor, ...]],
             prior: Tensor | None = None) -> StepResultLike: ...


@dataclass
class RolloutOutput:
    """Per-step outputs, index ``j = k - 1`` holds step ``k``, i.e. the prediction of frame
    ``j + 2``: ``logits``/``probs`` ``(N, T - 1, H, W)`` for frames 2..T; ``compensation``
    likewise for Diff models, else None; ``inputs`` the grid ``x_k`` each step was given;
    ``final_state`` the state after the last step, per step module; ``prior`` the compensation
    prior each step added (``ModelConfig.compensation_prior``; zero where none), else None."""

    logits: Tensor
    probs: Tensor
    compensation: Tensor | None
    inputs: Tensor
    final_state: dict[str, tuple[Tensor, ...]]
    prior: Tensor | None = None


def observed_features(kind: str, grids: np.ndarray, tau_i: int,
                      farneback: FarnebackParams = FarnebackParams()) -> np.ndarray | None:
    """The motion features of the init-phase steps ``1..tau_i`` of one segment's grids
    ``(T, H, W)``: ``(tau_i, 2, H, W)`` float32 (None for ``kind="none"``), exactly what
    :func:`rollout` computes at those steps, so that a data loader can compute them beside the
    training step instead of inside it."""
    if kind == "none":
        return None
    return np.stack([motion_features(kind, grids[k - 1] if k else None, grids[k], farneback)
                     for k in range(tau_i)])


class _ConstantVelocity:
    """The constant-velocity extrapolations of a batch (:class:`ogm_infer.advection.
    ConstantVelocity`: the last observed grid moved by the Farneback flow of the last observed
    pair), as tensors. Built from observed grids only, so it carries no gradient; nothing is
    computed until a step asks."""

    def __init__(self, grids: Tensor, tau_i: int, farneback: FarnebackParams) -> None:
        self._grids, self._tau_i, self._farneback = grids, tau_i, farneback
        self._cvs: list[ConstantVelocity] | None = None

    def _batch(self) -> list[ConstantVelocity]:
        if self._cvs is None:
            g, k = self._grids, self._tau_i
            before = g[:, k - 2].detach().float().cpu().numpy() if k >= 2 else None
            self._cvs = batch_constant_velocity(g[:, k - 1].detach().float().cpu().numpy(), before,
                                                self._farneback)
        return self._cvs

    def _tensor(self, a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(self._grids.device, self._grids.dtype)

    def change(self, n: int) -> Tensor:
        return self._tensor(batch_change(self._batch(), n))

    def delta(self, n: int) -> Tensor:
        return self._tensor(batch_delta(self._batch(), n))

    def observed_delta(self, j: int, x: Tensor, before: Tensor) -> Tensor:
        """Constant velocity's signed one-frame change of observed step ``j``'s input ``x`` by
        the flow from the input ``before`` it (``ModelConfig.compensation_prior``). The last
        observed step's pair is the fed-back steps' one: kept, so its flow is computed once."""
        as_np = (lambda t: t.detach().float().cpu().numpy())
        cvs = batch_constant_velocity(as_np(x), as_np(before), self._farneback)
        if j == self._tau_i - 1:
            self._cvs = cvs
        return self._tensor(batch_delta(cvs, 0))


def rollout(model: SteppedModel, grids: Tensor, tau_i: int | None = None,
            farneback: FarnebackParams = FarnebackParams(),
            detach_feedback: bool = False, features: Tensor | None = None) -> RolloutOutput:
    """Run ``model`` over ``grids`` (``(N, T, H, W)`` float, observed frames 1..T) for ``T - 1``
    steps with ``tau_i`` observed inputs (default: the model config's).

    ``features``: the init-phase steps' motion features ``(N, tau_i, 2, H, W)`` computed ahead
    (:func:`observed_features`); otherwise they are computed here."""
    cfg = model.config
    tau_i = cfg.tau_i if tau_i is None else int(tau_i)
    if grids.ndim != 4:
        raise RolloutError(f"grids must be (N, T, H, W), got shape {tuple(grids.shape)}")
    n, t, h, w = grids.shape
    if not 1 <= tau_i <= t - 1:
        raise RolloutError(f"tau_i must be in 1..T-1 = 1..{t - 1}, got {tau_i}")
    if h % DOWNSAMPLE or w % DOWNSAMPLE:
        raise RolloutError(f"grid sides must be multiples of {DOWNSAMPLE}, got {h}x{w}")
    if not grids.is_floating_point():
        raise RolloutError(f"grids must be floating point, got {grids.dtype}")

    if features is not None and tuple(features.shape) != (n, tau_i, 2, h, w):
        raise RolloutError(f"features must be (N, tau_i, 2, H, W) = {(n, tau_i, 2, h, w)}, got "
                           f"{tuple(features.shape)}")
    state = model.init_state(n, grids.device, grids.dtype, (h, w))
    logits: list[Tensor] = []
    comps: list[Tensor] = []
    inputs: list[Tensor] = []
    priors: list[Tensor] = []
    prev_np: np.ndarray | None = None
    constant_velocity = _ConstantVelocity(grids, tau_i, farneback)
    for j in range(t - 1):  # step k = j + 1
        source = step_input(j + 1, tau_i, cfg.feedback)
        if source is StepInput.OBSERVED:
            x = grids[:, j]
        elif source is StepInput.FED_BACK:
            x = torch.sigmoid(logits[-1][:, 0])
            if detach_feedback:
                x = x.detach()
        else:
            x = torch.zeros_like(grids[:, 0])
        feats = None
        if cfg.uses_features:
            # The next step's features need this input on numpy; bf16 (autocast) has no numpy dtype.
            curr_np = x.detach().float().cpu().numpy()
            if features is not None and source is StepInput.OBSERVED:
                feats = features[:, j].to(grids.device, grids.dtype)
            elif cfg.fed_back_features == "advected" and source is StepInput.FED_BACK:
                # Constant velocity's change from this step's input frame to its target frame.
                feats = constant_velocity.change(j + 1 - tau_i)
            else:
                feats = torch.from_numpy(batch_motion_features(cfg.features, prev_np, curr_np,
                                                               farneback)).to(grids.device, grids.dtype)
            prev_np = curr_np
        prior = None
        if cfg.compensation_prior == "constant_velocity" and j > 0 and source is not StepInput.BLANK:
            prior = (constant_velocity.delta(j + 1 - tau_i) if source is StepInput.FED_BACK
                     else constant_velocity.observed_delta(j, x, inputs[-1]))[:, None]
        out = model.step(x[:, None], feats, state, prior=prior)
        if cfg.compensation_prior != "none":
            priors.append(torch.zeros_like(x) if prior is None else prior[:, 0])
        state = out.state
        inputs.append(x)
        logits.append(out.logit)
        if out.compensation is not None:
            comps.append(out.compensation[:, 0])

    logit_t = torch.cat(logits, dim=1)
    return RolloutOutput(
        logits=logit_t,
        probs=torch.sigmoid(logit_t),
        compensation=torch.stack(comps, dim=1) if comps else None,
        inputs=torch.stack(inputs, dim=1),
        final_state=state,
        prior=torch.stack(priors, dim=1) if priors else None,
    )
