"""The paper's networks (Table 1) as single time steps with explicit, flat, named state.

Step modules (what ``ogm-export`` exports one-to-one, see docs/ARCHITECTURE.md "Step modules"):

* ED / ED-Di: ``model.net(grid, [features], h_0, c_0, ..., h_3, c_3) -> (logit, new_h_0, ...)``.
  The paper's decoder emits two class logits (free, occupied) for a 2-class softmax;
  ``softmax(l)[1] = sigmoid(l_1 - l_0)``, so the step returns the single logit ``l_1 - l_0``
  and ``prob = sigmoid(logit)`` is exactly the paper's occupied-class probability.
* Diff.1 / Diff.2: ``model.diff_learner(grid, [features], h_0, ..., c_3) -> (compensation, ...)``
  with ``compensation = tanh(decoder)`` in [-1, 1], then
  ``model.classifier(grid + compensation, [h_0, c_0]) -> (logit, [new_h_0, new_c_0])``.
  The classifier input is the *unclamped* sum (range [-1, 2]): clamping to [0, 1] would zero
  the gradient wherever the compensation pushes past a bound, and the classifier learns the
  mapping from the sum to a logit anyway. Diff.1's classifier is two convolutions and has no
  state; Diff.2's is one ConvLSTM at full grid resolution (state ``(N, C, H, W)``) and a 1x1
  convolution to the logit.

``[features]`` is present only when ``config.features != "none"``. Core RNN state is
``(N, core_channels, H / 4, W / 4)``. Modules hold no Python state between calls and have no
data-dependent control flow.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import Tensor, nn

from .config import DOWNSAMPLE, ModelConfig
from .layers import ConvLSTMCell, CoreRNN, Decoder, Encoder, SkipDecoder
from .rollout import RolloutOutput, rollout


class StepModule(nn.Module):
    """A network for one time step; subclasses set ``uses_features`` and ``output_name`` and
    implement ``state_names`` / ``state_shapes``."""

    uses_features: bool = False
    output_name: str = "logit"

    def state_names(self) -> tuple[str, ...]:
        raise NotImplementedError

    def state_shapes(self, rows: int, cols: int) -> tuple[tuple[int, int, int], ...]:
        """``(C, h, w)`` of each state tensor for a ``rows x cols`` grid."""
        raise NotImplementedError

    def init_state(self, batch: int, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float32,
                   grid_shape: tuple[int, int] | None = None) -> tuple[Tensor, ...]:
        """Zero state for ``batch`` sequences on a grid of ``grid_shape`` (default: the config's)."""
        rows, cols = grid_shape if grid_shape is not None else self.grid_shape
        return tuple(torch.zeros((batch, *s), device=device, dtype=dtype)
                     for s in self.state_shapes(rows, cols))

    def input_names(self) -> tuple[str, ...]:
        return ("grid",) + (("features",) if self.uses_features else ()) + self.state_names()

    def output_names(self) -> tuple[str, ...]:
        return (self.output_name,) + tuple(f"new_{n}" for n in self.state_names())


class RecurrentEncoderDecoder(StepModule):
    """Grid encoder (+ motion-feature encoder, stacked on channels) -> Core RNN -> decoder.

    ``head="logit"`` is the ED / ED-Di network (two class logits reduced to one), ``head=
    "compensation"`` the Diff learner (one channel through tanh).
    """

    def __init__(self, config: ModelConfig, head: str) -> None:
        super().__init__()
        if head not in ("logit", "compensation"):
            raise ValueError(f"head must be 'logit' or 'compensation', got {head!r}")
        self.head = head
        self.output_name = head
        self.uses_features = config.uses_features
        self.grid_shape = (config.grid_rows, config.grid_cols)
        self.core_channels = config.core_channels
        self.core_layers = config.core_layers
        k = config.kernel_size
        enc_out = config.encoder_channels[-1]
        self.encoder = Encoder(1, config.encoder_channels, k)
        self.feature_encoder = Encoder(2, config.encoder_channels, k) if self.uses_features else None
        core_in = enc_out * (2 if self.uses_features else 1)
        self.core = CoreRNN(core_in, config.core_channels, config.dilations, k)
        out_channels = 2 if head == "logit" else 1
        self.skip = config.learner_skip and head == "compensation"
        if self.skip:
            self.decoder = SkipDecoder(config.core_channels, config.encoder_channels[0],
                                       1 + (2 if self.uses_features else 0), out_channels)
        else:
            self.decoder = Decoder(config.core_channels, config.encoder_channels[0], out_channels)

    def state_names(self) -> tuple[str, ...]:
        return tuple(f"{p}_{k}" for k in range(self.core_layers) for p in ("h", "c"))

    def state_shapes(self, rows: int, cols: int) -> tuple[tuple[int, int, int], ...]:
        s = (self.core_channels, rows // DOWNSAMPLE, cols // DOWNSAMPLE)
        return (s,) * (2 * self.core_layers)

    def forward(self, grid: Tensor, *inputs: Tensor) -> tuple[Tensor, ...]:
        if self.uses_features:
            features, state = inputs[0], inputs[1:]
            z = torch.cat([self.encoder(grid), self.feature_encoder(features)], dim=1)
        else:
            features, state = None, inputs
            z = self.encoder(grid)
        y, new_state = self.core(z, state)
        if self.skip:
            out = self.decoder(y, grid if features is None else torch.cat([grid, features], dim=1))
        else:
            out = self.decoder(y)
        if self.head == "logit":
            out = out[:, 1:2] - out[:, 0:1]
        else:
            out = torch.tanh(out)
        return (out, *new_state)


class ConvClassifier(StepModule):
    """Diff.1's classifier: conv + ReLU + conv to a logit, no state."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.grid_shape = (config.grid_rows, config.grid_cols)
        c, k = config.classifier_channels, config.classifier_kernel
        self.layers = nn.Sequential(nn.Conv2d(1, c, k, padding=k // 2), nn.ReLU(inplace=True),
                                    nn.Conv2d(c, 1, k, padding=k // 2))

    def state_names(self) -> tuple[str, ...]:
        return ()

    def state_shapes(self, rows: int, cols: int) -> tuple[tuple[int, int, int], ...]:
        return ()

    def forward(self, grid: Tensor) -> tuple[Tensor, ...]:
        return (self.layers(grid),)


class ConvLSTMClassifier(StepModule):
    """Diff.2's classifier: one full-resolution ConvLSTM, then a 1x1 convolution to a logit."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.grid_shape = (config.grid_rows, config.grid_cols)
        self.channels = config.classifier_channels
        self.cell = ConvLSTMCell(1, self.channels, config.classifier_kernel)
        self.out = nn.Conv2d(self.channels, 1, 1)

    def state_names(self) -> tuple[str, ...]:
        return ("h_0", "c_0")

    def state_shapes(self, rows: int, cols: int) -> tuple[tuple[int, int, int], ...]:
        return ((self.channels, rows, cols),) * 2

    def forward(self, grid: Tensor, h_0: Tensor, c_0: Tensor) -> tuple[Tensor, ...]:
        h, c = self.cell(grid, h_0, c_0)
        return (self.out(h), h, c)


class StepResult(NamedTuple):
    logit: Tensor                      # (N, 1, H, W)
    compensation: Tensor | None        # (N, 1, H, W) for Diff models
    state: dict[str, tuple[Tensor, ...]]


class OGMNet(nn.Module):
    """A whole model: its step modules, one-step logic and the sequence runner (``forward``)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def step_modules(self) -> dict[str, StepModule]:
        raise NotImplementedError

    def init_state(self, batch: int, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float32,
                   grid_shape: tuple[int, int] | None = None) -> dict[str, tuple[Tensor, ...]]:
        return {name: m.init_state(batch, device, dtype, grid_shape)
                for name, m in self.step_modules().items()}

    def step(self, grid: Tensor, features: Tensor | None, state: dict[str, tuple[Tensor, ...]],
             prior: Tensor | None = None) -> StepResult:
        """One step; ``prior`` (Diff models, ``ModelConfig.compensation_prior``) is added to the
        learner's compensation, clipped to [-1, 1], before the classifier."""
        raise NotImplementedError

    def forward(self, grids: Tensor, tau_i: int | None = None, **kwargs) -> RolloutOutput:
        """The sequence runner (:func:`ogm_models.rollout.rollout`); ``forward`` so that
        DistributedDataParallel sees the whole rollout as one call."""
        return rollout(self, grids, tau_i, **kwargs)

    @staticmethod
    def _feature_args(features: Tensor | None) -> tuple[Tensor, ...]:
        return () if features is None else (features,)


class EDNet(OGMNet):
    """ED and ED-Di: one step module ``net``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.net = RecurrentEncoderDecoder(config, head="logit")

    def step_modules(self) -> dict[str, StepModule]:
        return {"net": self.net}

    def step(self, grid, features, state, prior=None):
        if prior is not None:
            raise ValueError("an ED model has no compensation to add a prior to")
        logit, *new = self.net(grid, *self._feature_args(features), *state["net"])
        return StepResult(logit, None, {"net": tuple(new)})


class DiffNet(OGMNet):
    """Diff.1 and Diff.2: ``diff_learner`` (compensation) then ``classifier`` (logit)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.diff_learner = RecurrentEncoderDecoder(config, head="compensation")
        self.classifier = ConvClassifier(config) if config.kind == "diff1" else ConvLSTMClassifier(config)
        # Training only (``ogm-train --detach-compensation``): the classifier's loss stops at the
        # compensation, so the learner answers to its own terms (L2, MS-SSIM, difference) alone
        # and cannot become a bias the classifier leans on (docs/TRAINING.md). Forward values,
        # and so the exported graphs, are the same either way.
        self.detach_compensation = False

    def step_modules(self) -> dict[str, StepModule]:
        return {"diff_learner": self.diff_learner, "classifier": self.classifier}

    def step(self, grid, features, state, prior=None):
        comp, *dl_state = self.diff_learner(grid, *self._feature_args(features), *state["diff_learner"])
        if prior is not None:
            # The field the classifier is handed, and what the step reports as its compensation.
            comp = (comp + prior).clamp(-1.0, 1.0)
        seen = comp.detach() if self.detach_compensation else comp
        logit, *cl_state = self.classifier(grid + seen, *state["classifier"])
        return StepResult(logit, comp, {"diff_learner": tuple(dl_state), "classifier": tuple(cl_state)})


def grows_skip(plain: ModelConfig, skip: ModelConfig) -> bool:
    """Whether ``skip`` is ``plain`` (the paper's learner) with ``learner_skip`` added."""
    return (skip.learner_skip and not plain.learner_skip
            and dataclasses.replace(plain, learner_skip=True) == skip)


def load_into_skip_learner(model: OGMNet, plain: OGMNet) -> list[str]:
    """Warm-start ``model`` (``learner_skip``) from ``plain``, the same network with the paper's
    learner: every tensor they share, the learner decoder's first upsampling included, is copied;
    the rest of the decoder stays freshly initialised. Returns the names left fresh."""
    if not grows_skip(plain.config, model.config):
        raise ValueError(f"{plain.config} is not {model.config} without learner_skip")
    own = model.state_dict()
    given = {k.replace("diff_learner.decoder.layers.0.", "diff_learner.decoder.up.0."): v
             for k, v in plain.state_dict().items()}
    shared = {k: v for k, v in given.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(shared, strict=False)
    return sorted(set(own) - set(shared))


def build_model(config: ModelConfig) -> OGMNet:
    """The network of ``config`` (Table 1 row), freshly initialised."""
    return DiffNet(config) if config.is_diff else EDNet(config)
